"""Live exploration's simulator: candidates of any size on MJX (one program per object type,
`mjx_sim.sizing`) against the dataset's engine (one stacked model per grid size), and the
interactions per second inside the live loop.

  python benchmarks/live_throughput.py --out results/bench/live.json
      [--types cup cylinder sphere] [--batch 1024]  candidates per object type and call
      [--agreement 512]   grid interactions run on both MJX engines (0: skip)
      [--c-interactions 256]  the same grid interactions in C MuJoCo (a parity yardstick)
      [--sweep-timings DIR/timings.json ...]  sweeps' live phases: interactions/s in the loop
      [--loops-only]      only those, into the engines' rows already in --out

For each type: the sized engine's steady-state interactions/s on continuous candidates, the
grid engine's on as many grid interactions (the dataset stage's engine), their ratio; on grid
sizes both engines run the same plans, and the fraction with the same lifted flag and the
median outcome difference say whether the sized model behaves as the compiled ones.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import write_json  # noqa: E402

from experiments.live import PHASES  # noqa: E402
from experiments.store import read_json  # noqa: E402
from mjx_sim import candidates, dataset, rollout, scene, sizing, xla_flags  # noqa: E402


def _plans(configs, object_type, values, value_index, rng):
    n = len(value_index)
    planner = rollout.row_planner(configs.scene, configs.action)
    noise = np.c_[rng.normal(0, configs.dataset.noise_xy, (n, 2)),
                  rng.normal(0, configs.dataset.noise_yaw, n)].astype(np.float32)
    args = rollout.plan_inputs(configs.scene.objects, object_type, values, value_index, noise,
                               rng.uniform(*configs.action.r_path_range, n),
                               rng.uniform(0, 2 * np.pi, n), rng.integers(0, 3, n))
    return planner(*args)


def _timed(engine, plan, repeats):
    t0 = time.perf_counter()
    run = engine.lower(plan).compile()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(plan))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best, jax.tree.map(np.asarray, out)


def _engines(configs, object_type):
    """(grid values, the dataset's engine over them, the sized engine)."""
    values = scene.object_size_values(configs.scene.objects, object_type,
                                      configs.dataset.n_object_values)
    models = dataset.object_models(configs, object_type, values)
    grid = rollout.make_mjx_engine(models, configs.scene, configs.action,
                                   rollout_cfg=configs.rollout)
    return values, grid, candidates._mjx_engine(configs, object_type)


def measure_type(args, configs, object_type, rng) -> dict:
    values, grid, sized = _engines(configs, object_type)
    n = args.batch
    lo, hi = candidates.value_range(configs.scene.objects, object_type)
    # continuous candidates for the sized engine (the cup: any yaw), grid ones for the other
    free = rng.uniform(lo, hi, n)
    plan_free = _plans(configs, object_type, free, np.arange(n), rng)
    plan_grid = _plans(configs, object_type, values, rng.integers(0, len(values), n), rng)
    c_sized, t_sized, _ = _timed(sized, plan_free, args.repeats)
    c_grid, t_grid, _ = _timed(grid, plan_grid, args.repeats)
    row = {"type": object_type, "batch": n, "sized_compile_s": c_sized,
           "sized_per_s": n / t_sized, "grid_compile_s": c_grid, "grid_per_s": n / t_grid,
           "sized_over_grid": t_grid / t_sized}
    print(f"  {object_type}: sized {n / t_sized:9.0f} interactions/s (compile {c_sized:.1f} s),"
          f" grid {n / t_grid:9.0f}/s (compile {c_grid:.1f} s), ratio {t_grid / t_sized:.2f}")
    if args.agreement:
        m = args.agreement
        idx = rng.integers(0, len(values), m)
        plan = _plans(configs, object_type, values, idx, rng)
        # the sized engine takes the radius, the grid engine the variant: the same objects
        _, _, res_s = _timed(sized, plan, 1)
        _, _, res_g = _timed(grid, plan, 1)
        o_s, l_s, v_s = rollout.outcomes(rollout.Result(**res_s.__dict__), configs.rollout)
        o_g, l_g, v_g = rollout.outcomes(rollout.Result(**res_g.__dict__), configs.rollout)
        both = v_s & v_g
        row["agreement"] = {
            "interactions": m, "same_valid": float(np.mean(v_s == v_g)),
            "same_lifted": float(np.mean(l_s[both] == l_g[both])),
            "lifted_sized": float(l_s[both].mean()), "lifted_grid": float(l_g[both].mean()),
            "median_outcome_diff": float(np.median(np.abs(o_s[both] - o_g[both]).max(axis=1))),
        }
        if args.c_interactions:
            k = min(args.c_interactions, m)
            models = dataset.object_models(configs, object_type, values)
            c_engine = rollout.make_c_engine(models, configs.scene, configs.action,
                                             rollout_cfg=configs.rollout)
            sub = jax.tree.map(lambda a: np.asarray(a)[:k], plan)
            o_c, l_c, v_c = rollout.outcomes(c_engine(sub), configs.rollout)
            c_engine.close()
            ok = v_c & v_g[:k]
            row["agreement"]["c_vs_grid_same_lifted"] = float(np.mean(l_c[ok] == l_g[:k][ok]))
            row["agreement"]["c_interactions"] = k
        a = row["agreement"]
        print(f"    same plans on both MJX engines: lifted agree {a['same_lifted']:.3f} "
              f"(lifted {a['lifted_sized']:.3f} sized, {a['lifted_grid']:.3f} grid), median "
              f"|d outcome| {a['median_outcome_diff']:.4f}"
              + (f"; C vs grid MJX {a['c_vs_grid_same_lifted']:.3f}"
                 if "c_vs_grid_same_lifted" in a else ""))
    return row


def loop_rate(path: str) -> dict | None:
    """Interactions per second inside the live loop, from a sweep's timings.json: of its
    simulate phase and of the whole loop (the host loop), or of the compiled scan's run (its
    compile apart; the scan has no separate simulate phase). A sweep stopped mid-loop has no
    finished loop's record; its loop's record so far (`live_progress`) is read instead, marked
    partial with the steps it had done."""
    timings = read_json(path)
    live, partial = timings.get("live_s"), None
    if not live:
        live = timings.get("live_progress")
        if not live or not live.get("steps_timed"):
            return None
        partial = {"steps_done": live["steps_done"], "steps": live["steps"]}
    if live.get("loop") == "scan":
        run = live.get("scan_run", 0.0)
        rates = {"simulated_per_simulate_s": None,
                 "simulated_per_loop_s": live["simulated"] / run if run else None}
    else:
        sim = live["simulate"]
        total = sum(live[p] for p in PHASES)
        rates = {"simulated_per_simulate_s": live["simulated"] / sim if sim else None,
                 "simulated_per_loop_s": live["simulated"] / total if total else None}
    # the rate set against the dataset's engine standalone (the goal's yardstick): the host
    # loop's simulate phase, the scan's whole run (it has no separate simulate phase)
    of = "simulate" if rates["simulated_per_simulate_s"] is not None else "loop"
    return {**live, **rates, "rate_of": of, "rate_per_s": rates[f"simulated_per_{of}_s"],
            "partial": partial}


def measure_engines(args) -> dict:
    """The report's engine rows, one per --types, written to --out as each comes."""
    configs = dataset.StageConfigs()
    device = jax.devices()[0]
    report = {"device": device.device_kind, "platform": device.platform,
              "cpu_count": os.cpu_count(), "sized_types": list(sizing.SIZED_TYPES), "rows": []}
    print(f"device {device.device_kind}, {os.cpu_count()} CPU cores")
    rng = np.random.default_rng(args.seed)
    for object_type in args.types:
        report["rows"].append(measure_type(args, configs, object_type, rng))
        write_json(report, args.out)
    return report


def main(argv=None):
    xla_flags.set_cpu_flags()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench/live.json")
    parser.add_argument("--types", nargs="+", default=list(scene.OBJECT_TYPES),
                        choices=scene.OBJECT_TYPES)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--agreement", type=int, default=512)
    parser.add_argument("--c-interactions", type=int, default=256)
    parser.add_argument("--sweep-timings", nargs="+", default=[])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--loops-only", action="store_true",
                        help="measure no engine: the --sweep-timings loops' rates, set against "
                             "the engines' rows of the report already at --out")
    args = parser.parse_args(argv)
    if args.batch < 1:
        parser.error("--batch must be >= 1")
    if args.loops_only:
        if not os.path.isfile(args.out):
            parser.error(f"--loops-only: no report at {args.out} to add the loops to")
        report = read_json(args.out)
    else:
        report = measure_engines(args)
    report["loops"] = [lp for lp in map(loop_rate, args.sweep_timings) if lp]
    grid = [r["grid_per_s"] for r in report["rows"] if r.get("grid_per_s")]
    for lp in report["loops"]:
        rate = lp["rate_per_s"]
        lp["over_grid"] = rate / float(np.mean(grid)) if grid and rate else None
        simulating = ("" if lp["simulated_per_simulate_s"] is None
                      else f"{lp['simulated_per_simulate_s']:.0f}/s simulating, ")
        stopped = ("" if not lp.get("partial") else
                   f" (stopped after step {lp['partial']['steps_done']}/{lp['partial']['steps']})")
        print(f"  in the live loop ({lp['engine']}, {lp.get('loop', 'host')} loop): "
              f"{lp['simulated']} interactions, {simulating}"
              f"{lp['simulated_per_loop_s']:.0f}/s of the whole loop{stopped}")
    write_json(report, args.out)


if __name__ == "__main__":
    main()
