"""The per-step tests (`experiments.statistics.per_step_tests`): post-hoc p-values from the
vectorised studentized range (`experiments.studentized_range`) against the per-value
references they replace, scipy's `studentized_range.sf` (Tukey) and pingouin's
`pairwise_gameshowell` (Games-Howell), on curves shaped as the paper's main comparison.

Curves: 5 methods x 40 runs x 400 steps of a decaying MSE with per-method noise, one method's
1.3 times wider, so that Levene's test sends about a third of the steps to Games-Howell. The
references run on the first --reference-steps steps (scipy's integral costs 10-20 ms a value),
and their seconds are scaled to all steps; the p-values of those steps are compared.

    python benchmarks/statistics_speed.py --out results/bench/statistics.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
from bench_report import write_json  # noqa: E402

METHODS = ("latent", "object", "action", "outcome", "random")


def paper_shaped_curves(runs: int, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    base = np.linspace(0.03, 0.012, steps)
    return {m: base * (1 + 0.01 * i) + rng.normal(0, 0.0005 * (1.3 if m == "outcome" else 1),
                                                   (runs, steps))
            for i, m in enumerate(METHODS)}


def reference_pvalues(curves: dict[str, np.ndarray], result: dict) -> np.ndarray:
    """[steps, pairs] p-values from scipy's studentized_range.sf on each step's Tukey
    statistics (one triangle, as the statistics computed them before) and from pingouin on
    Games-Howell steps, each step's post-hoc test as `result` chose it."""
    import pandas as pd
    import pingouin
    from scipy import stats as sps

    names = list(curves)
    rows = []
    for t, res in zip(result["steps"], result["results"], strict=True):
        cols = [curves[n][:, t] for n in names]
        if res["post_hoc"] == "tukey":
            n = np.array([len(c) for c in cols])
            df = n.sum() - len(cols)
            mse = sum(((c - c.mean()) ** 2).sum() for c in cols) / df
            q = [abs(cols[i].mean() - cols[j].mean()) / np.sqrt(mse / 2 * (1 / n[i] + 1 / n[j]))
                 for i in range(len(names)) for j in range(i + 1, len(names))]
            rows.append(sps.studentized_range.sf(q, len(cols), df))
        else:
            data = pd.DataFrame({"y": np.concatenate(cols), "g": pd.Categorical(
                np.repeat(names, [len(c) for c in cols]), categories=names)})
            table = pingouin.pairwise_gameshowell(data=data, dv="y", between="g")
            by_pair = {(a, b): p for a, b, p in zip(table["A"], table["B"], table["pval"],
                                                   strict=True)}
            rows.append([by_pair.get((names[i], names[j]), by_pair.get((names[j], names[i])))
                         for i in range(len(names)) for j in range(i + 1, len(names))])
    return np.array(rows, float)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40, help="runs per method")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--reference-steps", type=int, default=40,
                        help="steps the per-value references run on (scaled to --steps)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="results/bench/statistics.json")
    args = parser.parse_args(argv)
    if min(args.runs, args.steps, args.reference_steps, args.repeats) < 1 or \
            args.runs < 2 or args.reference_steps > args.steps:
        parser.error("--runs >= 2, --steps, --repeats >= 1, 1 <= --reference-steps <= --steps")
    from experiments import statistics as st

    curves = paper_shaped_curves(args.runs, args.steps)
    st.per_step_tests(curves, steps=[0])  # the studentized range's interpolant, built once
    best = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        result = st.per_step_tests(curves)
        best = min(best, time.perf_counter() - t0)
    sub = {"steps": result["steps"][:args.reference_steps],
           "results": result["results"][:args.reference_steps]}
    t0 = time.perf_counter()
    ref = reference_pvalues(curves, sub)
    reference_s = (time.perf_counter() - t0) * args.steps / args.reference_steps
    ours = np.array([[p["p"] for p in r["pairwise"]] for r in sub["results"]])
    diff = np.abs(ours - ref)
    moderate = ref > 1e-6
    games_howell = sum(r["post_hoc"] == "games-howell" for r in result["results"])
    report = {"methods": len(curves), "runs": args.runs, "steps": args.steps,
              "games_howell_steps": int(games_howell), "vectorised_s": best,
              "reference_s": reference_s, "reference_steps": args.reference_steps,
              "speedup": reference_s / best, "max_abs_p_difference": float(diff.max()),
              "max_rel_p_difference_above_1e-6":
                  float((diff[moderate] / ref[moderate]).max(initial=0.0)),
              "same_stars": bool(all(st.stars(a) == st.stars(b)
                                     for a, b in zip(ours.ravel(), ref.ravel(), strict=True)))}
    write_json(report, args.out)
    print(f"per-step tests, {len(curves)} methods x {args.runs} runs x {args.steps} steps "
          f"({games_howell} Games-Howell): vectorised {best:.2f} s, per-value references "
          f"{reference_s:.1f} s ({report['speedup']:.0f}x); largest p difference "
          f"{report['max_abs_p_difference']:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
