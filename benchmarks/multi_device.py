"""Multi-device throughput on one host: the exploration scan sharded over 1 and over 2 devices.

The device count is fixed when jax starts, so every measurement runs in its own subprocess with
`XLA_FLAGS=--xla_force_host_platform_device_count=N` (N = 1 included; with `--platform gpu`,
`CUDA_VISIBLE_DEVICES=0,...,N-1` instead: 1 GPU against all of one host), doing the same work
(`im.exploration.run_many`, synthetic pool of the paper's shapes). Compile time is reported apart
from run time (first call minus the best later call). Each device count runs under two threading
variants, side by side: XLA's default CPU threading, and single-threaded XLA ops
(`--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`), where only the devices
give parallelism. Results of N devices are checked against 1 device (region choices, MSE).
Optionally (--mjx-batch) MJX rollouts of random sphere interactions are sharded the same way.

  python benchmarks/multi_device.py --out results/bench/multi_device.json
      [--devices 1 2] [--runs 16 --steps 100 --pool 4096 --hidden 512] [--mjx-batch 128]
      [--rounds 2]   (interleaved repeats of every measurement; the table shows medians)
On a shared 2-core machine single calls vary a lot: use --rounds and read the per-round times
(`run_s_rounds` in the JSON). Scaling efficiency = speed-up / (N / the fewest devices measured).

  python benchmarks/multi_device.py --platform gpu --devices 1 8 --variants default \
      --runs 200 --steps 400 --pool 46656 --mjx-batch 15552   (a host with 8 GPUs; not yet run)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path[:0] = [ROOT, HERE]

from bench_report import write_json  # noqa: E402

VARIANTS = {
    "default": "",
    "single-thread": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
}
FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"  # as everywhere MJX runs on CPU


def timed_calls(call, repeats: int):
    """(first call s incl. compile, best later call s, output, cores busy during later calls)."""
    t0 = time.perf_counter()
    out = call()
    first = time.perf_counter() - t0
    best, cpu0, wall0 = float("inf"), time.process_time(), time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = call()
        best = min(best, time.perf_counter() - t0)
    cores = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    return first, best, out, cores


def worker(args) -> dict:
    """One measurement, in a process whose device count was set before jax started."""
    import jax

    devices = jax.devices()
    assert len(devices) == args.worker_devices, (len(devices), args.worker_devices)
    out = {"devices": len(devices), "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "device_kind": devices[0].device_kind}
    if args.runs:
        out |= scan_worker(args)
    if args.mjx_batch:
        out["mjx"] = mjx_worker(args.mjx_batch, args.repeats)
    return out


def scan_worker(args) -> dict:
    import jax
    import jax.numpy as jnp

    from im.config import ExplorationConfig
    from im.exploration import make_explorer, run_many
    from im.synthetic import synthetic_pool

    cfg = dataclasses.replace(ExplorationConfig(), steps=args.steps, hidden=args.hidden)
    x, y, region, test = synthetic_pool(args.pool, cfg.n_regions)
    rng = np.random.default_rng(1)
    tests = jnp.asarray(rng.uniform(size=(args.runs, args.pool)) < 0.2)  # a split per run
    regions = jnp.broadcast_to(region, (args.runs, args.pool))
    keys = jax.random.split(jax.random.key(0), args.runs)
    explorer = make_explorer(cfg, x.shape[1], y.shape[1])

    first, best, (_, rec, initial), cores = timed_calls(
        lambda: jax.block_until_ready(run_many(explorer, keys, x, y, regions, tests)),
        args.repeats)
    return {"compile_s": first - best, "run_s": best, "cores_busy": cores,
            "runs_per_s": args.runs / best,
            "steps_per_s": args.runs * args.steps / best, "mse": np.asarray(rec.mse).tolist(),
            "region": np.asarray(rec.region).tolist(),
            "initial_mse": np.asarray(initial).tolist()}


def mjx_worker(batch: int, repeats: int) -> dict:
    import jax
    from sim_throughput import make_plans

    from mjx_sim import dataset, rollout

    configs = dataset.StageConfigs()
    steps = configs.action.n_ticks * int(round(configs.action.control_dt
                                               / configs.scene.timestep))
    models, plan = make_plans(configs, "sphere", batch)
    t0 = time.perf_counter()
    engine = rollout.make_mjx_engine(models, configs.scene, configs.action)
    build = time.perf_counter() - t0
    first, best, res, cores = timed_calls(lambda: jax.block_until_ready(engine(plan)), repeats)
    return {"batch": batch, "build_s": build, "compile_s": first - best, "run_s": best,
            "cores_busy": cores,
            "env_steps_per_s": batch * steps / best,
            "object_qpos": np.asarray(res.object_qpos).tolist(),
            "touched": np.asarray(res.touched).tolist(), "devices": len(jax.devices())}


def device_env(platform: str, n_devices: int, variant: str) -> dict:
    """The subprocess's environment: N host devices, or the first N GPUs."""
    if platform == "gpu":
        return dict(os.environ, JAX_PLATFORMS="cuda",
                    CUDA_VISIBLE_DEVICES=",".join(str(i) for i in range(n_devices)))
    flags = f"--xla_force_host_platform_device_count={n_devices} {FUSION_FLAG} "
    return dict(os.environ, XLA_FLAGS=(flags + VARIANTS[variant]).strip(), JAX_PLATFORMS="cpu")


def measure(args, n_devices: int, variant: str) -> dict:
    env = device_env(args.platform, n_devices, variant)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "out.json")
        cmd = [sys.executable, os.path.abspath(__file__), "--worker-out", path,
               "--worker-devices", str(n_devices), "--runs", str(args.runs),
               "--steps", str(args.steps), "--pool", str(args.pool), "--hidden",
               str(args.hidden), "--repeats", str(args.repeats), "--mjx-batch",
               str(args.mjx_batch)]
        t0 = time.perf_counter()
        try:
            p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                               timeout=args.timeout)
        except subprocess.TimeoutExpired:  # e.g. the XLA:CPU LAPACK deadlock, see main's help
            return {"devices": n_devices, "variant": variant, "error": "timeout"}
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            print(p.stdout[-2000:], p.stderr[-4000:], file=sys.stderr)
            return {"devices": n_devices, "variant": variant, "error": p.stderr[-2000:]}
        with open(path) as f:
            out = json.load(f)
    out.update(variant=variant, process_wall_s=wall)
    return out


def agreement(ref: dict, other: dict) -> dict:
    out = {}
    if "mse" in ref and "mse" in other:
        mse_a, mse_b = np.asarray(ref["mse"]), np.asarray(other["mse"])
        out = {"region_choices_equal": float(np.mean(np.asarray(ref["region"])
                                                     == np.asarray(other["region"]))),
               "mse_max_rel_diff": float(np.max(np.abs(mse_a - mse_b) / np.abs(mse_a)))}
    if "mjx" in ref and "mjx" in other:
        qa, qb = np.asarray(ref["mjx"]["object_qpos"]), np.asarray(other["mjx"]["object_qpos"])
        dev = np.abs(qa[:, :3] - qb[:, :3]).max(axis=1)
        out.update(mjx_touched_equal=float(np.mean(np.asarray(ref["mjx"]["touched"])
                                                   == np.asarray(other["mjx"]["touched"]))),
                   mjx_position_max_diff_m=float(dev.max()),
                   mjx_rows_within_1mm=float(np.mean(dev < 1e-3)))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--platform", choices=("cpu", "gpu"), default="cpu",
                        help="cpu: N host devices per subprocess; gpu: the host's first N GPUs")
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=None,
                        help="XLA threading variants (default: all on cpu, default on gpu)")
    parser.add_argument("--runs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--pool", type=int, default=4096)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after the first")
    parser.add_argument("--rounds", type=int, default=1,
                        help="measure every device count this many times, interleaved; the "
                        "table shows medians")
    parser.add_argument("--mjx-batch", type=int, default=0,
                        help="also time MJX rollouts of this many sphere interactions (keep it "
                        "< 256 per device on a 2-core CPU: jaxlib 0.10.2's batched LAPACK "
                        "Cholesky can deadlock XLA's CPU thread pool there)")
    parser.add_argument("--timeout", type=float, default=900,
                        help="seconds per measurement subprocess")
    parser.add_argument("--out", default="results/bench/multi_device.json")
    parser.add_argument("--worker-out", help=argparse.SUPPRESS)
    parser.add_argument("--worker-devices", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.variants is None:
        args.variants = list(VARIANTS) if args.platform == "cpu" else ["default"]
    if args.platform == "gpu" and any(VARIANTS[v] for v in args.variants):
        parser.error("only the default variant on GPUs (the others set XLA:CPU threading)")
    if args.worker_out:
        out = worker(args)
        with open(args.worker_out, "w") as f:
            json.dump(out, f)
        return

    rows = []
    for rnd in range(args.rounds):  # rounds interleave the device counts (a shared machine)
        for variant in args.variants:
            for n in args.devices:
                row = measure(args, n, variant) | {"round": rnd}
                rows.append(row)
                if "error" in row:
                    print(f"{variant:13s} {n} devices: FAILED ({row['error'][:200]})")
                elif "run_s" in row:
                    print(f"{variant:13s} {n} devices: run {row['run_s']:7.2f} s  compile "
                          f"{row['compile_s']:6.1f} s  {row['steps_per_s']:7.1f} run-steps/s")

    def med(rs, *key):
        """(median over rounds, all rounds) of r[key[0]][key[1]]..."""
        vals = []
        for r in rs:
            for k in key:
                r = r[k]
            vals.append(float(r))
        return float(np.median(vals)), vals

    table = []
    for variant in args.variants:
        ok = {n: [r for r in rows if r["variant"] == variant and r["devices"] == n
                  and "error" not in r] for n in args.devices}
        ok = {n: rs for n, rs in ok.items() if rs}
        base = ok.get(min(args.devices))
        for n, rs in sorted(ok.items()):
            entry = {"variant": variant, "devices": n, "rounds": len(rs)}
            if "run_s" in rs[0]:
                run_s, all_s = med(rs, "run_s")
                entry |= {"run_s": run_s, "run_s_rounds": all_s,
                          "compile_s": med(rs, "compile_s")[0],
                          "cores_busy": med(rs, "cores_busy")[0],
                          "steps_per_s": args.runs * args.steps / run_s,
                          "speedup": med(base, "run_s")[0] / run_s if base else None}
                if entry["speedup"] is not None:
                    entry["efficiency"] = entry["speedup"] / (n / min(ok))
            if base and n != min(args.devices):
                entry |= agreement(base[0], rs[0])
            if "mjx" in rs[0]:
                run_s, all_s = med(rs, "mjx", "run_s")
                entry |= {"mjx_run_s": run_s, "mjx_run_s_rounds": all_s,
                          "mjx_compile_s": med(rs, "mjx", "compile_s")[0],
                          "mjx_cores_busy": med(rs, "mjx", "cores_busy")[0],
                          "mjx_env_steps_per_s": med(rs, "mjx", "env_steps_per_s")[0],
                          "mjx_speedup": (med(base, "mjx", "run_s")[0] / run_s) if base else None}
                if entry["mjx_speedup"] is not None:
                    entry["mjx_efficiency"] = entry["mjx_speedup"] / (n / min(ok))
            table.append(entry)
    scan = [e for e in table if "run_s" in e]
    if scan:
        print(f"\nexploration scan: {args.runs} runs x {args.steps} steps, pool {args.pool}, "
              f"hidden {args.hidden}; {os.cpu_count()} CPU cores; median of {args.rounds} "
              f"round(s)")
        print(f"{'variant':13s} {'devices':>7s} {'run s':>8s} {'compile s':>9s} "
              f"{'cores busy':>10s} {'speed-up':>8s} {'efficiency':>10s} {'vs first row':>12s} "
              f"{'same regions':>12s} {'max rel dMSE':>12s}")
    for e in scan:
        same = e.get("region_choices_equal")
        rel = e.get("mse_max_rel_diff")
        print(f"{e['variant']:13s} {e['devices']:7d} {e['run_s']:8.2f} {e['compile_s']:9.1f} "
              f"{e['cores_busy']:10.2f} {e['speedup']:8.2f} {e['efficiency']:10.2f} "
              f"{scan[0]['run_s'] / e['run_s']:12.2f} "
              f"{'' if same is None else f'{same:.3f}':>12s} "
              f"{'' if rel is None else f'{rel:.1e}':>12s}")
    if any("mjx_run_s" in e for e in table):
        print(f"\nMJX rollouts: {args.mjx_batch} sphere interactions; median of {args.rounds} "
              f"round(s)")
        for e in table:
            if "mjx_run_s" in e:
                extra = ""
                if "mjx_rows_within_1mm" in e:
                    extra = (f"  rows within 1 mm of 1 device: {e['mjx_rows_within_1mm']:.2f}, "
                             f"max {e['mjx_position_max_diff_m']:.3g} m")
                print(f"{e['variant']:13s} {e['devices']:7d} run {e['mjx_run_s']:7.2f} s  "
                      f"compile {e['mjx_compile_s']:5.1f} s  "
                      f"{e['mjx_cores_busy']:4.2f} cores busy  "
                      f"{e['mjx_env_steps_per_s'] / 1e3:7.1f} k env-steps/s  "
                      f"x{e['mjx_speedup']:.2f} (efficiency {e['mjx_efficiency']:.2f}){extra}")
    report = {"platform": args.platform, "cpu_count": os.cpu_count(), "runs": args.runs,
              "steps": args.steps,
              "pool": args.pool, "hidden": args.hidden, "mjx_batch": args.mjx_batch,
              "table": table,
              "raw": [{k: v for k, v in r.items() if k not in ("mse", "region", "initial_mse")}
                      | ({"mjx": {k: v for k, v in r["mjx"].items()
                                  if k not in ("object_qpos", "touched")}} if "mjx" in r else {})
                      for r in rows]}
    write_json(report, args.out)


if __name__ == "__main__":
    main()
