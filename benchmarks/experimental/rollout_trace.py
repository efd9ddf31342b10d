"""Tracing and lowering the vmapped MJX rollout of each object type, with the rollout's
initial carry a function of the interaction's plan (`mjx_sim.rollout._per_interaction`, the
engine as it is) and without it (vmap then batches the tick loop's body again for each carry
it finds batched on the way), alternating, and optionally the two programs' results compared
bit for bit.

  python benchmarks/experimental/rollout_trace.py --out results/bench/rollout_trace.json
      [--batch 8] [--reps 2] [--check-results]

Every rep traces both variants of every type; the first rep pays for JAX's own first-use
costs, so compare the later ones.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time

_BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(_BENCH), _BENCH]  # the repository and bench_report

from mjx_sim import xla_flags  # noqa: E402

xla_flags.set_cpu_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import write_json  # noqa: E402

from mjx_sim import dataset, rollout  # noqa: E402

# two sizes of each type, one for the cup (its yaw varies, its model does not)
VALUES = {"cup": [0.0], "cylinder": [0.03, 0.06], "sphere": [0.04, 0.07]}
VARIANTS = {"per-interaction carry": rollout._per_interaction,
            "carry as built": lambda tree, plan: tree}


def plans(batch: int):
    configs = dataset.StageConfigs()
    planner = rollout.row_planner(configs.scene, configs.action)
    out = {}
    for object_type, values in VALUES.items():
        values = np.asarray(values, np.float32)
        variant = np.arange(batch) % len(values)
        plan = rollout.plan_batch(planner, configs.scene.objects, object_type, values, variant,
                                  np.zeros((batch, 3), np.float32),
                                  np.linspace(0.26, 0.31, batch), np.linspace(0, 6, batch),
                                  np.arange(batch) % 2)
        out[object_type] = (dataset.object_models(configs, object_type, values), plan)
    return configs, out


def digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()[:12]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--check-results", action="store_true",
                        help="compile and run both variants, compare their results' sha256")
    args = parser.parse_args(argv)
    if args.batch < 1 or args.reps < 1:
        parser.error("--batch and --reps must be at least 1")
    configs, setups = plans(args.batch)
    rows = []
    for rep in range(args.reps):
        for name, carry in VARIANTS.items():
            rollout._per_interaction = carry
            for object_type, (models, plan) in setups.items():
                fn = jax.jit(jax.vmap(rollout.make_mjx_rollout(models, configs.scene,
                                                               configs.action)))
                t0 = time.perf_counter()
                lowered = fn.trace(plan).lower()
                row = {"rep": rep, "variant": name, "object": object_type,
                       "trace_lower_s": round(time.perf_counter() - t0, 3),
                       "stablehlo_lines": lowered.as_text().count("\n")}
                if args.check_results and rep == 0:
                    row["result_sha256"] = digest(lowered.compile()(plan))
                rows.append(row)
                print(row, flush=True)
    rollout._per_interaction = VARIANTS["per-interaction carry"]
    write_json({"suite": "rollout-trace", "device": jax.devices()[0].device_kind,
               "date": time.strftime("%Y-%m-%d"), "batch": args.batch, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
