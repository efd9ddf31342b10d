"""Training throughput of the object encoder (CAE) and the triplet VAE.

CAE: minibatch training steps/s (batch 32) at the paper's width (512 ... 8 channels, 128x128)
and at a narrow width, in each compute dtype (`CAEConfig.dtype`: float32, and bfloat16 mixed
precision), with the FLOP/s that XLA's cost analysis of a step implies. --fit DATASET: the whole
`fit_cae` of a preset's CAE on the dataset's distinct images in each dtype, side by side: its
seconds (the first epoch, which compiles, apart) and the reconstruction BCE it ends at. VAE: the
jitted, vmapped fit of R runs on 700-point bootstraps, reported as minibatch steps/s summed over
runs. Compile time is reported apart. Prints a table, writes JSON.

  python benchmarks/encoder_training.py --out results/bench/encoders.json [--skip-paper-cae]
      [--dtypes float32,bfloat16] [--fit DATASET --fit-preset paper]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import add_precision_arg, apply_precision, write_json  # noqa: E402

from latent import cae  # noqa: E402
from latent.triplet import TripletConfig, make_triplet_encoder  # noqa: E402
from mjx_sim import xla_flags  # noqa: E402


def _step_flops(trainer, state, images) -> float | None:
    """FLOPs of one training step by XLA's cost analysis of the lowered step (None where the
    backend gives none): no second compile."""
    try:
        cost = jax.jit(lambda s, x: trainer.train_step(s, x, validate=False)).lower(
            state, images).cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return float(cost["flops"]) if cost and cost.get("flops") else None
    except Exception:  # noqa: BLE001  (a backend without cost analysis: no FLOP/s reported)
        return None


def time_cae(cfg: cae.CAEConfig, steps: int):
    trainer = cae.make_cae_trainer(cfg)
    rng = np.random.default_rng(0)
    images = rng.uniform(0.6, 0.75, (cfg.batch_size, cfg.image_size, cfg.image_size))
    images = images.astype(np.float32)
    state = trainer.init(jax.random.key(0), images)
    t0 = time.perf_counter()
    state, loss = trainer.train_step(state, images)
    jax.block_until_ready(loss)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, loss = trainer.train_step(state, images)
    jax.block_until_ready(loss)
    per_step = (time.perf_counter() - t0) / steps
    n_params = sum(x.size for x in jax.tree.leaves(state.params))
    flops = _step_flops(trainer, state, images)
    return {"channels": list(cfg.channels), "image_size": cfg.image_size, "dtype": cfg.dtype,
            "batch": cfg.batch_size, "params": int(n_params), "compile_s": first - per_step,
            "steps_per_s": 1.0 / per_step, "step_flops": flops,
            "tflops_per_s": flops / per_step / 1e12 if flops else None}


def fit_rows(path: str, preset_name: str, dtypes, epochs: int | None = None) -> list[dict]:
    """`fit_cae` of the preset's CAE on the distinct images of the dataset at `path` (as the
    sweep's CAE stage: downsampled to the preset's cae_image_size), once per dtype, the same
    images, seed and epochs: fit seconds (the first epoch, which compiles, apart) and the
    final reconstruction error."""
    from experiments import configs
    from mjx_sim import dataset as ds

    preset = configs.get_preset(preset_name)
    images = cae.downsample(ds.load(path).images, preset.cae_image_size)
    rows = []
    for dtype in dtypes:
        cfg = dataclasses.replace(preset.cae, dtype=dtype,
                                  **({} if epochs is None else {"epochs": epochs}))
        t0 = time.perf_counter()
        _, history = cae.fit_cae(images, cfg, progress=False)
        fit_s = time.perf_counter() - t0
        epoch_s = history["epoch_s"]
        steady = float(np.median(epoch_s[1:])) if len(epoch_s) > 1 else float(epoch_s[0])
        final = history["final"]
        rows.append({"preset": preset_name, "dtype": dtype, "images": len(images),
                     "image_size": cfg.image_size, "channels": list(cfg.channels),
                     "epochs": cfg.epochs, "fit_s": fit_s,
                     "first_epoch_s": float(epoch_s[0]), "epoch_s": steady,
                     "compile_s": float(epoch_s[0]) - steady, "bce": final["bce"],
                     "bce_floor": final["bce_floor"], "object_rmse_m": final["object_rmse_m"]})
        r = rows[-1]
        print(f"  fit_cae ({preset_name}, {dtype}): {r['fit_s']:.1f} s for {cfg.epochs} epochs "
              f"(first {r['first_epoch_s']:.1f} s), BCE {r['bce']:.4f} (floor "
              f"{r['bce_floor']:.4f}), object RMSE {1000 * r['object_rmse_m']:.1f} mm")
    return rows


def time_vae(runs: int, epochs: int, bootstrap: int = 700):
    cfg = TripletConfig(epochs=epochs)
    enc = make_triplet_encoder(cfg)
    x = np.random.default_rng(0).uniform(0, 1, (runs, bootstrap, 18)).astype(np.float32)
    fit = jax.jit(jax.vmap(enc.fit))
    keys = jax.random.split(jax.random.key(0), runs)
    t0 = time.perf_counter()
    compiled = fit.lower(keys, x).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(keys, x))
    run_s = time.perf_counter() - t0
    steps = runs * epochs * -(-bootstrap // cfg.batch_size)
    return {"runs": runs, "epochs": epochs, "bootstrap": bootstrap, "compile_s": compile_s,
            "run_s": run_s, "steps_per_s": steps / run_s}


def main(argv=None):
    xla_flags.set_cpu_flags()  # the sweep's CPU flags: time what it runs
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench/encoders.json")
    parser.add_argument("--cae-steps", type=int, default=5)
    parser.add_argument("--vae-runs", type=int, default=40)
    parser.add_argument("--vae-epochs", type=int, default=200)
    parser.add_argument("--skip-paper-cae", action="store_true")
    parser.add_argument("--dtypes", default=",".join(cae.DTYPES),
                        help=f"CAE compute dtypes, comma-separated (of {', '.join(cae.DTYPES)})")
    parser.add_argument("--fit", metavar="DATASET",
                        help="also run fit_cae on this dataset's images in each dtype")
    parser.add_argument("--fit-preset", default="paper", help="whose CAE --fit trains")
    parser.add_argument("--fit-epochs", type=int, help="epochs of --fit (default: the preset's)")
    add_precision_arg(parser)
    args = parser.parse_args(argv)
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    bad = [d for d in dtypes if d not in cae.DTYPES]
    if bad or not dtypes:
        parser.error(f"--dtypes: each of {', '.join(cae.DTYPES)}, got {args.dtypes!r}")
    if args.fit and not os.path.isfile(args.fit):
        parser.error(f"--fit: no such dataset file {args.fit}")
    precision = apply_precision(args)
    device = jax.devices()[0].device_kind
    report = {"device": device, "matmul_precision": precision, "cae": [], "vae": None}
    widths = [dataclasses.replace(cae.CAEConfig(), channels=(32, 32, 16, 16, 8, 8, 8))]
    if not args.skip_paper_cae:
        widths.append(cae.CAEConfig())
    print(f"device {device}")
    for width in widths:
        for dtype in dtypes:
            row = time_cae(dataclasses.replace(width, dtype=dtype), args.cae_steps)
            report["cae"].append(row)
            flops = f", {row['tflops_per_s']:.3g} TFLOP/s" if row["tflops_per_s"] else ""
            print(f"  CAE {row['params']:>9,d} params, batch {row['batch']}, {dtype}: "
                  f"{row['steps_per_s']:8.2f} steps/s{flops} (compile {row['compile_s']:.1f} s)")
    if args.fit:
        report["fit"] = fit_rows(args.fit, args.fit_preset, dtypes, args.fit_epochs)
    row = time_vae(args.vae_runs, args.vae_epochs)
    report["vae"] = row
    print(f"  VAE x{row['runs']} runs vmapped, {row['epochs']} epochs: "
          f"{row['steps_per_s']:10.0f} steps/s summed over runs, {row['run_s']:.2f} s "
          f"(compile {row['compile_s']:.1f} s)")
    write_json(report, args.out)


if __name__ == "__main__":
    main()
