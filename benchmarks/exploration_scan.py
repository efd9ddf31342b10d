"""Exploration-scan throughput: many runs of the IM loop as one vmapped, jitted scan.

Synthetic pool of the paper's shapes (46,656 interactions, 13 inputs, 5 outputs, 5 regions,
20% test). Beside the vmapped scan, a sequential reference of the same algorithm runs one run at
a time with one jitted call per exploration step from a Python loop (as the original Keras code
did), and the ratio per run is reported. Both evaluate the weighted MSE as run_many does: each
step only on the updated region's test rows (`evaluation_rows(..., regions=, n_regions=)`;
`--evaluation gathered`: every test row of the run, the earlier form, for a side-by-side).
Compile time is reported apart; FLOP/s is estimated from the minibatch updates and test
evaluations the runs actually performed.

  python benchmarks/exploration_scan.py --runs 200 --steps 400 --reference-runs 2 \
      --out results/bench/scan.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import (  # noqa: E402
    add_precision_arg,
    apply_precision,
    datasheet_peak_tflops,
    peak_device_bytes,
    write_json,
)

from im.config import ExplorationConfig  # noqa: E402
from im.exploration import (  # noqa: E402
    eval_set,
    evaluation_rows,
    evaluation_width,
    make_explorer,
    minibatch_updates,
    region_test_counts,
    run_many,
)
from im.synthetic import synthetic_pool  # noqa: E402
from mjx_sim import xla_flags  # noqa: E402


def estimated_work(cfg, rec, rows):
    """(FLOPs, sequential minibatch updates, training-loop iterations, each run's updates [runs])
    of the work done.

    FLOPs: 6 P per sample per minibatch update (forward + backward), 2 P per evaluated row per
    step (rows: [n_regions, M_r], the updated region's padded slice, or [M], all test rows; the
    padding is computed too, but for cfg.eval_block's blocks only up to the largest region's
    rows), with P the multiply-adds of one model. The update counts are
    `im.exploration.minibatch_updates`' of the recorded region choices; run r's is what the
    sequential reference does for key r."""
    p = 13 * cfg.hidden + cfg.hidden * 5
    per_run, sequential, iterations = minibatch_updates(cfg, rec.region)
    updates = int(per_run.sum())
    runs, steps = np.shape(rec.region)
    m_r = int(np.shape(rows)[-1])  # rows evaluated per step
    block = cfg.eval_block
    if block is not None and np.ndim(rows) == 2 and m_r > block:
        # in blocks, only as many as a region fills: at most the largest region's, rounded up
        most = int((np.asarray(rows) >= 0).sum(axis=-1).max())
        m_r = min(m_r, -(-most // block) * block)
    flop = 6.0 * p * cfg.batch_size * updates + 2.0 * p * m_r * runs * steps
    return flop, sequential, iterations, per_run


def time_sweep_path(explorer, keys, pool, scorings: int, repeats: int, rec) -> dict:
    """The runs again through `run_many` as `experiments.pipeline.explore_parts` calls it:
    each run its own labels and test mask ([R, N]), its test rows padded to the runs' test
    count, `scorings` other labellings of its test rows scored every step (random labels: the
    cost does not depend on their values), the results gathered to the host. Returns its
    compile and run seconds and whether its records (regions chosen, MSE) equal the bare
    scan's."""
    inputs, targets, labels, tests = pool
    n_runs, n = keys.shape[0], np.shape(labels)[0]
    labels_r = np.tile(np.asarray(labels)[None], (n_runs, 1))
    tests_r = np.tile(np.asarray(tests)[None], (n_runs, 1))
    also = (np.random.default_rng(0).integers(0, explorer.cfg.n_regions, (n_runs, scorings, n))
            if scorings else None)
    kw = dict(eval_width=evaluation_width(tests_r), also_regions=also)
    t0 = time.perf_counter()
    run_many(explorer, keys, inputs, targets, labels_r, tests_r, compile_only=True, **kw)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, got, initial = run_many(explorer, keys, inputs, targets, labels_r, tests_r, **kw)
        got = jax.tree.map(np.asarray, (got, initial))[0]  # on the host, as the sweep takes it
        times.append(time.perf_counter() - t0)
    same = bool(np.array_equal(np.asarray(got.region), np.asarray(rec.region))
                and np.allclose(np.asarray(got.mse), np.asarray(rec.mse), rtol=1e-4,
                                equal_nan=True))
    return {"scorings": scorings, "compile_s": compile_s, "run_s": times[0],
            "repeat_run_s": times, "same_records": same}


def main(argv=None):
    xla_flags.set_cpu_flags()  # the sweep's CPU flags: time what it runs
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--pool", type=int, default=46656)
    parser.add_argument("--max-batches", type=int, default=None)
    parser.add_argument("--reference-runs", type=int, default=1)
    parser.add_argument("--peak-tflops", type=float, default=None,
                        help="device peak (dense fp32/tf32) for the utilisation estimate "
                        "(default: bench_report's datasheet figure for the device and "
                        "precision, where it has one)")
    parser.add_argument("--minibatches-per-iteration", type=int, default=1,
                        help="minibatch updates per training-loop iteration in the scan (the "
                        "sequential reference keeps 1)")
    parser.add_argument("--train-kernel", choices=("xla", "fused"), default="xla",
                        help="the scan's training loop: XLA's or the fused Pallas kernel "
                        "(im/fused_training.py); the sequential reference keeps XLA's")
    parser.add_argument("--fused-hidden-chunk", type=int, default=None,
                        help="with --train-kernel fused: ExplorationConfig.fused_hidden_chunk")
    parser.add_argument("--fused-moments-in-memory", action="store_true",
                        help="with --train-kernel fused: Adam's moments in GPU memory")
    parser.add_argument("--fused-num-warps", type=int,
                        default=ExplorationConfig().fused_num_warps,
                        help="with --train-kernel fused: ExplorationConfig.fused_num_warps")
    parser.add_argument("--evaluation", choices=("region", "region-tight", "gathered"),
                        default="region",
                        help="test rows evaluated per step: the updated region's padded to the "
                        "run's test count (as the sweep does), the same padded only to the "
                        "largest region's count (a width that follows the labels), or all of "
                        "the run's (the earlier form), for a side-by-side")
    parser.add_argument("--eval-block", type=int, default=ExplorationConfig().eval_block,
                        help="ExplorationConfig.eval_block: the region's test rows evaluated in "
                        "blocks of this many (0: the whole padded width in one pass)")
    parser.add_argument("--repeats", type=int, default=2,
                        help="executions of the compiled scan: the first is the reported time, "
                        "the rest give the best time and check that results are bit-identical")
    parser.add_argument("--sweep-path", type=int, default=None, metavar="E",
                        help="also time the same runs through run_many as the sweep calls it "
                             "(each run its own copy of the labels and test rows, padded to "
                             "the runs' test count, results gathered to the host) with E other "
                             "scorings (random labellings of the test rows; the paper preset's "
                             "frozen-region batches carry 1)")
    parser.add_argument("--out", default="results/bench/scan.json")
    add_precision_arg(parser)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if args.sweep_path is not None and args.sweep_path < 0:
        parser.error("--sweep-path must be >= 0")
    precision = apply_precision(args)
    cfg = dataclasses.replace(ExplorationConfig(), steps=args.steps,
                              max_batches_per_epoch=args.max_batches,
                              minibatches_per_iteration=args.minibatches_per_iteration,
                              train_kernel=args.train_kernel,
                              fused_hidden_chunk=args.fused_hidden_chunk,
                              fused_moments_in_memory=args.fused_moments_in_memory,
                              fused_num_warps=args.fused_num_warps,
                              eval_block=args.eval_block or None)
    pool = synthetic_pool(args.pool, cfg.n_regions)
    # as run_many does: each step evaluates the updated region's test rows only, padded to
    # the run's test count (the sweep's width, `pipeline.explore_parts`); the synthetic pool's
    # labels are shared by all runs, so one [n_regions, M_r] array serves all.
    # "gathered": every test row of the run each step ([M]), the form before
    tests = np.asarray(pool[3])[None]
    by_region = ({} if args.evaluation == "gathered" else
                 dict(regions=np.asarray(pool[2])[None], n_regions=cfg.n_regions,
                      width=evaluation_width(tests) if args.evaluation == "region" else None))
    rows = jnp.asarray(evaluation_rows(tests, **by_region)[0])
    explorer = make_explorer(cfg, 13, 5)
    run = jax.jit(jax.vmap(lambda k, *a: explorer.run(k, *a, None, rows),
                           in_axes=(0, None, None, None, None)))
    keys = jax.random.split(jax.random.key(0), args.runs)
    t0 = time.perf_counter()
    compiled = run.lower(keys, *pool).compile()
    compile_s = time.perf_counter() - t0
    run_times, outputs = [], []
    for _ in range(args.repeats):  # later repeats: steady-state time and a determinism check
        t0 = time.perf_counter()
        _, rec, initial = jax.block_until_ready(compiled(keys, *pool))
        run_times.append(time.perf_counter() - t0)
        outputs.append(jax.tree.map(np.asarray, (rec, initial)))
    run_s = run_times[0]
    bit_identical = all(
        all(np.array_equal(a, b, equal_nan=True) for a, b in zip(
            jax.tree.leaves(outputs[0]), jax.tree.leaves(o), strict=True))
        for o in outputs[1:]) if args.repeats > 1 else None
    scan_peak = peak_device_bytes()
    sweep_path = (None if args.sweep_path is None else
                  time_sweep_path(explorer, keys, pool, args.sweep_path, args.repeats, rec))
    flops, sequential, iterations, run_updates = estimated_work(cfg, rec, rows)
    longest = int(run_updates.max())
    # the reference: the straightforward algorithm (one update per loop iteration), evaluating
    # the same test rows by region, so that both sides do the same work
    explorer = make_explorer(dataclasses.replace(cfg, minibatches_per_iteration=1,
                                                 train_kernel="xla"), 13, 5)
    ev = eval_set(*pool, rows)  # RegionTestRows or EvalSet: init and step take either
    init = jax.jit(lambda k, *a: explorer.init(k, *a, None, ev))
    step = jax.jit(lambda s, *a: explorer.step(s, *a, ev))
    n_test = region_test_counts(pool[2], pool[3], cfg.n_regions)
    ref_per_run = None
    if args.reference_runs > 0:
        jax.block_until_ready(step(init(keys[0], *pool), *pool, n_test))  # compile apart
        t0 = time.perf_counter()
        for r in range(args.reference_runs):
            s = init(keys[r], *pool)
            for _ in range(cfg.steps):
                s, _ = step(s, *pool, n_test)
            jax.block_until_ready(s)
        ref_per_run = (time.perf_counter() - t0) / args.reference_runs
    per_run = run_s / args.runs
    # the reference runs keys[:reference_runs], so it makes the choices recorded for those runs
    # (to float rounding); with the updates counted, its ratio to the scan splits into three
    # factors: runs x (its updates / the scan's lock-step updates) x (its time per update /
    # the scan's)
    ref_updates = (float(run_updates[:args.reference_runs].mean())
                   if args.reference_runs > 0 else None)
    us_scan = run_s / max(sequential, 1) * 1e6
    us_ref = ref_per_run / ref_updates * 1e6 if ref_per_run else None
    factors = ({"runs": args.runs, "updates": ref_updates / max(sequential, 1),
                "time_per_update": us_ref / us_scan} if us_ref else None)
    device = jax.devices()[0].device_kind
    peak = (args.peak_tflops if args.peak_tflops is not None
            else datasheet_peak_tflops(device, precision))
    achieved = flops / run_s / 1e12
    report = {"device": device, "matmul_precision": precision,
              "runs": args.runs, "steps": args.steps, "evaluation": args.evaluation,
              "eval_block": cfg.eval_block,
              "evaluated_rows_per_step": int(rows.shape[-1]),
              "pool": args.pool, "max_batches_per_epoch": args.max_batches,
              "compile_s": compile_s, "run_s": run_s, "per_run_s": per_run,
              "repeat_run_s": run_times, "repeats_bit_identical": bit_identical,
              "reference_per_run_s": ref_per_run,
              "speedup_per_run": ref_per_run / per_run if ref_per_run else None,
              "estimated_flop": flops, "sequential_updates": sequential,
              "us_per_sequential_update": us_scan,
              "mean_run_updates": float(run_updates.mean()),
              "reference_run_updates": ref_updates, "us_per_reference_update": us_ref,
              "speedup_factors": factors,
              "minibatches_per_iteration": cfg.minibatches_per_iteration,
              "train_kernel": cfg.train_kernel, "fused_hidden_chunk": cfg.fused_hidden_chunk,
              "fused_moments_in_memory": cfg.fused_moments_in_memory,
              "fused_num_warps": cfg.fused_num_warps,
              "loop_iterations": iterations,
              "longest_run_updates": longest,
              "lockstep_factor": sequential / max(longest, 1),
              "achieved_tflops": achieved, "peak_tflops": peak,
              "peak_source": (None if peak is None else "argument"
                              if args.peak_tflops is not None else "datasheet"),
              "fraction_of_peak": achieved / peak if peak else None,
              "scan_peak_device_bytes": scan_peak,
              "sweep_path": sweep_path,
              "initial_mse": float(jnp.mean(initial)),
              "final_mse": float(jnp.mean(rec.mse[:, -1]))}
    print(f"device {report['device']}: {args.runs} runs x {args.steps} steps in {run_s:.2f} s "
          f"(compile {compile_s:.1f} s, {per_run:.4f} s per run); "
          + (f"sequential reference {ref_per_run:.2f} s per run: "
             f"x{report['speedup_per_run']:.1f}; " if ref_per_run else "")
          + f"~{achieved:.3f} TFLOP/s achieved"
          + (f" ({100 * achieved / peak:.1f}% of {peak:g})" if peak else "")
          + f"; {sequential} sequential "
          f"minibatch updates, {report['us_per_sequential_update']:.1f} us each, in "
          f"{iterations} loop iterations (the longest run alone: {longest} updates, so "
          f"lock-step x{report['lockstep_factor']:.2f})"
          + (f"; the ratio as {args.runs} runs x {factors['updates']:.3f} (the reference's "
             f"{ref_updates:.0f} updates / the scan's) x {factors['time_per_update']:.3f} "
             f"(its {us_ref:.1f} us per update / the scan's)" if factors else "")
          + (f"; peak device memory {scan_peak / 2**30:.2f} GiB" if scan_peak else "")
          + (f"; through run_many with {sweep_path['scorings']} other scorings "
             f"{sweep_path['run_s']:.2f} s (compile {sweep_path['compile_s']:.1f} s, same "
             f"records: {sweep_path['same_records']})" if sweep_path else "")
          + (f"; {args.repeats} executions {', '.join(f'{t:.2f}' for t in run_times)} s, "
             f"bit-identical: {bit_identical}" if args.repeats > 1 else ""))
    write_json(report, args.out)


if __name__ == "__main__":
    main()
