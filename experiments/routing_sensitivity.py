"""How much the routed comparison's choice of k (`RoutingConfig.neighbours`) matters, without
rerunning any exploration: for each k, each method's share of test rows routed to their own
region and the routed region-mean reference (`analysis.region_mean_mse` on the routed labels:
no model, each test point answered with the mean outcome of the region it is routed to).

Reads a finished sweep directory (dataset, CAE codes and the main comparison's regions; nothing
is recomputed or written there) and writes a JSON and prints a table:

  python -m experiments.routing_sensitivity results/gpu/paper --neighbours 1 5 15 50 \
      --out DIR/statistics/routing_sensitivity.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from experiments import configs as cfg_mod
from experiments.analysis import region_mean_mse, routing_agreement
from experiments.store import write_json


def routing_sensitivity(sweep, neighbours, experiment: str = "routed", progress=None) -> dict:
    """{"neighbours": [...], "methods": {method: {"agreement": [...], "region_mean": [...],
    "region_mean_own": float}}}: per k, the mean over runs of the share of test rows routed to
    their own region and of the routed region-mean MSE; region_mean_own: the same reference on
    the rows' own regions (the paper's scoring). The runs and regions are the routed
    experiment's (main's)."""
    from latent.routing import RoutingConfig

    variant = sweep.preset.experiment(experiment).variants[0]
    if variant.routing is None:
        raise ValueError(f"experiment {experiment!r} does not route its test rows")
    tests = sweep.tests(variant.n_runs)
    targets = sweep.pool().scaled[2]  # as analysis' region-mean reference
    out = {"neighbours": [int(k) for k in neighbours], "runs": int(variant.n_runs),
           "methods": {}}
    for m in variant.methods:
        own = sweep.regions(variant.regions, m, variant.n_runs)
        row = {"agreement": [], "region_mean": [],
               "region_mean_own": float(region_mean_mse(own, tests, targets).mean())}
        for k in neighbours:
            # the sweep's own routing of the variant, at k neighbours
            routed = sweep.evaluation_labels(
                dataclasses.replace(variant, routing=RoutingConfig(int(k))), m)
            row["agreement"].append(float(routing_agreement(own, routed, tests).mean()))
            row["region_mean"].append(float(region_mean_mse(routed, tests, targets).mean()))
            if progress:
                progress(f"{m} k={k}: agreement {row['agreement'][-1]:.3f}, routed region "
                         f"mean {row['region_mean'][-1]:.4f}")
        out["methods"][m] = row
    return out


def format_table(res: dict) -> str:
    ks = res["neighbours"]
    head = "| method | own regions | " + " | ".join(f"k={k}" for k in ks) + " |"
    lines = ["routed region-mean MSE (share of test rows routed to their own region)", "",
             head, "|---|---:|" + "---:|" * len(ks)]
    for m, row in res["methods"].items():
        cells = [f"{v:.4f} ({a:.1%})" for v, a in zip(row["region_mean"], row["agreement"],
                                                       strict=True)]
        lines.append(f"| {m} | {row['region_mean_own']:.4f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from experiments.store import SweepError
    from experiments.sweep import Sweep

    p = argparse.ArgumentParser(prog="python -m experiments.routing_sensitivity",
                                description=__doc__.splitlines()[0])
    p.add_argument("dir", help="a finished sweep directory (its regions are read, not redone)")
    p.add_argument("--preset", default="paper")
    p.add_argument("--neighbours", type=int, nargs="+", default=[1, 5, 15, 50])
    p.add_argument("--runs", type=int, default=None, help="only the first RUNS runs")
    p.add_argument("--out", default=None, help="JSON to write")
    args = p.parse_args(argv)
    if min(args.neighbours) < 1:
        print(f"error: --neighbours must be >= 1, got {args.neighbours}", file=sys.stderr)
        return 2
    try:
        preset = cfg_mod.get_preset(args.preset)
    except KeyError as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        if args.runs is not None:
            preset = cfg_mod.with_runs(preset, args.runs)
        # reuse_only: a directory without the preset's regions is refused, not filled
        res = routing_sensitivity(Sweep(preset, args.dir, progress=False, log=None,
                                        reuse_only=True), args.neighbours, progress=print)
    except (SweepError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res["seconds"] = time.perf_counter() - t0
    print(format_table(res))
    if args.out:
        write_json(args.out, res)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
