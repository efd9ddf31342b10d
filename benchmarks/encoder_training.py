"""Training throughput of the object encoder (CAE) and the triplet VAE.

CAE: minibatch training steps/s (batch 32) at the paper's width (512 ... 8 channels, 128x128)
and at a narrow width. VAE: the jitted, vmapped fit of R runs on 700-point bootstraps, reported
as minibatch steps/s summed over runs. Compile time is reported apart. Prints a table, writes
JSON.

  python benchmarks/encoder_training.py --out results/bench/encoders.json [--skip-paper-cae]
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
    return {"channels": list(cfg.channels), "image_size": cfg.image_size,
            "batch": cfg.batch_size, "params": int(n_params), "compile_s": first - per_step,
            "steps_per_s": 1.0 / per_step}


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench/encoders.json")
    parser.add_argument("--cae-steps", type=int, default=5)
    parser.add_argument("--vae-runs", type=int, default=40)
    parser.add_argument("--vae-epochs", type=int, default=200)
    parser.add_argument("--skip-paper-cae", action="store_true")
    add_precision_arg(parser)
    args = parser.parse_args(argv)
    precision = apply_precision(args)
    device = jax.devices()[0].device_kind
    report = {"device": device, "matmul_precision": precision, "cae": [], "vae": None}
    configs = [dataclasses.replace(cae.CAEConfig(), channels=(32, 32, 16, 16, 8, 8, 8))]
    if not args.skip_paper_cae:
        configs.append(cae.CAEConfig())
    print(f"device {device}")
    for cfg in configs:
        row = time_cae(cfg, args.cae_steps)
        report["cae"].append(row)
        print(f"  CAE {row['params']:>9,d} params, batch {row['batch']}: "
              f"{row['steps_per_s']:8.2f} steps/s (compile {row['compile_s']:.1f} s)")
    row = time_vae(args.vae_runs, args.vae_epochs)
    report["vae"] = row
    print(f"  VAE x{row['runs']} runs vmapped, {row['epochs']} epochs: "
          f"{row['steps_per_s']:10.0f} steps/s summed over runs, {row['run_s']:.2f} s "
          f"(compile {row['compile_s']:.1f} s)")
    write_json(report, args.out)


if __name__ == "__main__":
    main()
