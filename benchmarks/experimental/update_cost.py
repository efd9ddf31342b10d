"""Cost of one minibatch update of the local models, by number of vmapped runs: where the
exploration scan's time per lock-step update goes.

The scan spends nearly all its time in `local_models.train`'s minibatch loop. This times that
loop alone (`train` under jit(vmap) over runs, paper sizes: 13 -> 512 -> 5, batch 32, the region
holding `--count` interactions, `--epochs` passes), for several run counts and variants, so that
a growth of the time per update with the number of runs can be told apart from a fixed cost per
loop iteration:

- adam: the sweep's setting;
- sgd: no optimiser state, so about a third of the per-run state read and written per update;
- unroll4: 4 minibatch updates per loop iteration (`minibatches_per_iteration`);
- ragged: every run a different count (uniform in [count/2, count]): under vmap the loop runs
  for the longest, the others pass through masked, as in the scan;
- shared: one count for all runs, passed unbatched, so the loop's trip count is not batched and
  vmap adds no per-run select of the carry to each iteration (the others batch the count, as the
  scan does: the difference is that select's cost);
- fused, fused_ragged: `train_kernel="fused"` (im/fused_training.py: the whole call as one
  Pallas kernel, a program per run), counts as adam's and ragged's; fused_w4, fused_w16: 4 or 16
  warps per program instead of 8; fused_mem: Adam's moments in GPU memory instead of on chip;
  fused_c64m: that, with the hidden layer in chunks of 64 units; fused_c64m_w4: that at 4 warps
  (two programs fit an SM's registers, so 200 runs fit 132 SMs in one wave, where 8 warps take
  two); fused_c128: chunks of 128.
  Their trained parameters are compared with the XLA loop's on the same inputs (max_abs_diff).
- adam_f32: the XLA loop at full float32 matmuls whatever `--matmul-precision` says, compared
  with the XLA loop at that precision: with TF32 (`default`), how far TF32's rounding alone moves
  the trained parameters, the yardstick for the fused variants' max_abs_diff.

Reported per variant and run count: us per update (one loop step of the vmapped loop), us per
update and run, the trained region's state (parameters, plus Adam's two moments) summed over
runs, and the bandwidth that state's traffic implies if an update reads and writes it once.

  python benchmarks/experimental/update_cost.py --runs 200 1 25 --out results/bench/update_cost.json
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time

_BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(_BENCH), _BENCH]  # the repository and bench_report

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_report import (  # noqa: E402
    add_precision_arg,
    apply_precision,
    training_inputs,
    write_json,
)

from im import local_models  # noqa: E402
from im.config import ExplorationConfig  # noqa: E402
from im.synthetic import synthetic_pool  # noqa: E402

VARIANTS = {  # name -> (ExplorationConfig changes, counts: "same", "ragged" or "shared")
    "adam": ({}, "same"),
    "sgd": ({"optimizer": "sgd"}, "same"),
    "unroll4": ({"minibatches_per_iteration": 4}, "same"),
    "ragged": ({}, "ragged"),
    "shared": ({}, "shared"),
    "fused": ({"train_kernel": "fused"}, "same"),
    "fused_ragged": ({"train_kernel": "fused"}, "ragged"),
    "fused_w4": ({"train_kernel": "fused", "fused_num_warps": 4}, "same"),
    "fused_w16": ({"train_kernel": "fused", "fused_num_warps": 16}, "same"),
    "fused_mem": ({"train_kernel": "fused", "fused_moments_in_memory": True}, "same"),
    "fused_c64m": ({"train_kernel": "fused", "fused_moments_in_memory": True,
                    "fused_hidden_chunk": 64}, "same"),
    "fused_c64m_w4": ({"train_kernel": "fused", "fused_moments_in_memory": True,
                       "fused_hidden_chunk": 64, "fused_num_warps": 4}, "same"),
    "fused_c128": ({"train_kernel": "fused", "fused_hidden_chunk": 128}, "same"),
    "adam_f32": ({}, "same"),
}
FULL_FLOAT32 = {"adam_f32"}  # traced under jax.default_matmul_precision("highest")


def time_variant(name, runs, count, epochs, pool, repeats):
    """(compile s, best run s, updates per call, state bytes, max |difference| from the XLA
    loop's parameters or None) of one variant at `runs` runs."""
    changes, counts_kind = VARIANTS[name]
    cfg = dataclasses.replace(ExplorationConfig(), **changes)
    init, _, _, train = local_models.make_local_models(cfg, 13, 5)
    x, y = pool
    cap = cfg.buffer_size
    if count > cap:
        raise ValueError(f"--count {count} exceeds a region's buffer ({cap})")
    buffers, counts, keys = training_inputs(runs, count, x.shape[0], cap, counts_kind)
    params, opt = jax.vmap(init)(keys)
    shared = counts_kind == "shared"
    fn = jax.jit(jax.vmap(lambda p, o, b, c, k: train(p, o, 0, x, y, b, c, k, epochs),
                          in_axes=(0, 0, 0, None if shared else 0, 0)))
    args = (params, opt, buffers, jnp.asarray(counts[0] if shared else counts), keys)
    full_float32 = name in FULL_FLOAT32
    with (jax.default_matmul_precision("highest") if full_float32
          else contextlib.nullcontext()):  # the precision is read when the function is traced
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        trained = jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    diff = None
    if cfg.train_kernel != "xla" or full_float32:
        # the same training by the XLA loop at the process's precision, for the difference
        _, _, _, xla_train = local_models.make_local_models(
            dataclasses.replace(cfg, train_kernel="xla"), 13, 5)
        xla = jax.jit(jax.vmap(lambda p, o, b, c, k: xla_train(p, o, 0, x, y, b, c, k, epochs),
                               in_axes=(0, 0, 0, None if shared else 0, 0)))(*args)
        diff = max(float(jnp.max(jnp.abs(a - b)))
                   for a, b in zip(jax.tree.leaves(trained[0]), jax.tree.leaves(xla[0]),
                                   strict=True))
    batches = -(-int(counts.max()) // cfg.batch_size)  # the vmapped loop runs the longest
    region = jax.tree.map(lambda a: a[0, 0], (params, opt))  # one run's trained region
    state_bytes = runs * sum(a.nbytes for a in jax.tree.leaves(region))
    return compile_s, best, batches * epochs, state_bytes, diff


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[200, 1, 25])
    parser.add_argument("--variants", nargs="+", choices=tuple(VARIANTS),
                        default=list(VARIANTS))
    parser.add_argument("--count", type=int, default=3200,
                        help="interactions in the trained region (the paper run's mean over "
                        "steps is about 1700; the end of a run about 3000)")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--pool", type=int, default=46656)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="results/bench/update_cost.json")
    add_precision_arg(parser)
    args = parser.parse_args(argv)
    if min(args.runs) < 1 or args.count < 1 or args.epochs < 1 or args.repeats < 1:
        parser.error("--runs, --count, --epochs and --repeats must be at least 1")
    precision = apply_precision(args)
    # the scan benchmark's pool, so that both time the same data
    x, y = synthetic_pool(args.pool, ExplorationConfig().n_regions)[:2]
    rows = []

    def save(rows):  # rewritten after every row, so that a call cut short keeps what it measured
        write_json({"device": jax.devices()[0].device_kind, "matmul_precision": precision,
                    "count": args.count, "epochs": args.epochs, "rows": rows}, args.out)

    print(f"device {jax.devices()[0].device_kind}, matmul precision {precision}, region of "
          f"{args.count} interactions, {args.epochs} epochs")
    print(f"{'variant':>8} {'runs':>5} {'compile s':>9} {'updates':>7} {'us/update':>9} "
          f"{'us/upd/run':>10} {'state MB':>8} {'GB/s':>6} {'max diff':>8}")
    for runs in args.runs:  # run counts outer: a cut-short call still has every variant
        for name in args.variants:
            try:
                compile_s, run_s, updates, state, diff = time_variant(
                    name, runs, args.count, args.epochs, (x, y), args.repeats)
            except Exception as err:  # noqa: BLE001  (a variant that fails to compile on this
                # device is reported, and the others still run)
                rows.append({"variant": name, "runs": runs, "error": f"{type(err).__name__}: "
                             f"{str(err)[:2000]}"})
                print(f"{name:>8} {runs:>5} failed: {type(err).__name__}: {str(err)[:300]}")
                save(rows)
                continue
            us = run_s / updates * 1e6
            # state read and written once per update, in the time one update takes
            gbps = 2 * state / (us * 1e-6) / 1e9
            rows.append({"variant": name, "runs": runs, "compile_s": compile_s, "run_s": run_s,
                         "updates": updates, "us_per_update": us,
                         "us_per_update_per_run": us / runs, "state_bytes": state,
                         "state_gb_per_s": gbps, "max_abs_diff": diff})
            print(f"{name:>8} {runs:>5} {compile_s:>9.2f} {updates:>7} {us:>9.1f} "
                  f"{us / runs:>10.2f} {state / 1e6:>8.2f} {gbps:>6.1f} "
                  f"{'' if diff is None else f'{diff:.1e}':>8}")
            save(rows)


if __name__ == "__main__":
    main()
