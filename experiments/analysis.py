"""From a sweep's raw results to statistics and figures.

`analyse` runs the paper's tests on one experiment; `figures` draws it (`experiments.report`
writes the summary and the report from the statistics). Runs whose MSE went NaN/inf are left
out of every statistic (the explore stage reports them by run id and seed).
"""

from __future__ import annotations

import numpy as np

from experiments import figures as fig_mod
from experiments import statistics as st
from latent.regions import METHOD_NAMES

ANALYSIS_VERSION = 5  # 2: the region-mean reference; 3: the routed agreement; 4: paired
# adaptive-regions differences; 5: the adaptive window against the fixed ones
STATS = st.StatsConfig()
THREE = ("latent", "outcome", "random")


def finals(res: dict) -> dict:
    """{method: final weighted MSE of its finite runs}."""
    return {m: r["mse"][np.isfinite(r["mse"]).all(axis=1), -1] for m, r in res.items()}


def align_to_categories(labels, annotations, n_regions: int):
    """Per run, the one-to-one match of regions to the paper's five gripper x lifted categories
    that covers the most interactions (Hungarian on the region x category counts): [R, K]
    category index per region, -1 where K > 5 leaves a region unmatched."""
    from scipy.optimize import linear_sum_assignment

    from latent.report import CATEGORIES

    cat = annotations.category
    out = np.full((len(labels), n_regions), -1, np.int64)
    for r, lab in enumerate(np.asarray(labels)):
        table = np.zeros((n_regions, len(CATEGORIES)), np.int64)
        np.add.at(table, (lab.astype(np.int64), cat), 1)
        rows, cols = linear_sum_assignment(-table)
        out[r, rows] = cols
    return out


def aligned_lp(lp, mapping, n_categories: int):
    """LP [R, T, K] of regions -> [R, T, C] of categories (NaN where no region matched)."""
    out = np.full(lp.shape[:2] + (n_categories,), np.nan)
    for r in range(lp.shape[0]):
        for k, c in enumerate(mapping[r]):
            if c >= 0:
                out[r, :, c] = lp[r, :, k]
    return out


def latent_lp_by_category(variant, res: dict, sweep, annotations):
    """LatentIM's LP [R, T, 5] with each run's regions matched to the five categories."""
    from latent.report import CATEGORIES

    mapping = align_to_categories(sweep.regions(variant.regions, "latent", variant.n_runs),
                                  annotations, variant.regions.n_regions)
    return aligned_lp(res["latent"]["lp"], mapping, len(CATEGORIES))


def region_mean_mse(labels, tests, targets) -> np.ndarray:
    """Per run, the weighted MSE (eqs. 3-4) of a predictor that ignores the input and answers
    each test point with the mean target of its region's explorable (non-test) rows; a region
    without such rows gets the mean of all of them. labels [R, N] int, tests [R, N] bool,
    targets [N, D] -> [R].

    How much of a method's error its regions alone remove: a method whose regions are cut by
    the target itself (OutcomeIM) gets a low value here without learning anything."""
    labels, tests = np.asarray(labels, np.int64), np.asarray(tests, bool)
    y = np.asarray(targets, np.float64)
    if labels.shape != tests.shape or labels.ndim != 2 or labels.shape[1] != len(y):
        raise ValueError(f"labels {labels.shape} and tests {tests.shape} must both be [R, N] "
                         f"with N = {len(y)} target rows")
    k = int(labels.max()) + 1
    out = np.empty(len(labels))
    for r, (lab, test) in enumerate(zip(labels, tests, strict=True)):
        train = ~test
        counts = np.bincount(lab[train], minlength=k)[:, None]
        sums = np.zeros((k, y.shape[1]))
        np.add.at(sums, lab[train], y[train])
        means = np.where(counts > 0, sums / np.maximum(counts, 1), y[train].mean(axis=0))
        out[r] = ((y[test] - means[lab[test]]) ** 2).mean()
    return out


def routing_agreement(own, routed, tests) -> np.ndarray:
    """Per run, the share of its test rows whose routed label is their own region's.
    own, routed [R, N] int labels, tests [R, N] bool -> [R]."""
    return np.array([(r[t] == o[t]).mean() for o, r, t in zip(own, routed, tests, strict=True)])


def _over_runs(x: np.ndarray) -> dict:
    """{mean, std (ddof=1; 0 for one run)} of a per-run value."""
    return {"mean": float(x.mean()), "std": float(x.std(ddof=1)) if len(x) > 1 else 0.0}


def _region_means(variant, sweep) -> dict:
    """{method: mean, std, n of `region_mean_mse`} on the labels the variant was scored with."""
    tests = sweep.tests(variant.n_runs)
    targets = sweep.pool().scaled[2]  # the forward models' targets: min-max scaled outcomes
    out = {}
    for m in variant.methods:
        base = region_mean_mse(sweep.evaluation_labels(variant, m), tests, targets)
        out[m] = {**_over_runs(base), "n": len(base)}
    return out


def _routing_agreement(variant, sweep) -> dict:
    """{method: mean, std over runs} of the share of test rows routed to their own region."""
    tests = sweep.tests(variant.n_runs)
    return {m: _over_runs(routing_agreement(sweep.regions(variant.regions, m, variant.n_runs),
                                           sweep.evaluation_labels(variant, m), tests))
            for m in variant.methods}


def _windows(experiment, results: dict) -> dict:
    """Per adaptive variant and method: the window's mean over runs at each step, and its
    mean over the last quarter of the steps (where it settled)."""
    out = {}
    for v in experiment.variants:
        res = results[v.name]
        if not all("theta" in r for r in res.values()):
            continue
        out[v.name] = {}
        for m, r in res.items():
            theta = np.asarray(r["theta"], np.float64)  # [runs, steps]
            late = theta[:, -max(theta.shape[1] // 4, 1):]
            out[v.name][m] = {"mean_by_step": theta.mean(axis=0).tolist(),
                              "late_mean": float(late.mean()), "late_std": float(
                                  late.mean(axis=1).std(ddof=1)) if len(late) > 1 else 0.0,
                              "min": int(theta.min()), "max": int(theta.max()),
                              "against_fixed": _against_fixed(experiment, results, v, m)}
    return out


def _against_fixed(experiment, results: dict, adaptive, method: str) -> dict:
    """{fixed variant: final MSE difference (adaptive - fixed) of the method's means and Welch's
    t-test p} against every variant without an adaptive window (independent runs)."""
    from scipy import stats as sp_stats

    final = np.asarray(results[adaptive.name][method]["mse"], np.float64)[:, -1]
    out = {}
    for v in experiment.variants:
        r = results[v.name].get(method)
        if v is adaptive or r is None or "theta" in r:
            continue
        other = np.asarray(r["mse"], np.float64)[:, -1]
        p = (float(sp_stats.ttest_ind(final, other, equal_var=False).pvalue)
             if len(final) > 1 and len(other) > 1 else float("nan"))
        out[v.name] = {"diff": float(final.mean() - other.mean()), "p": p}
    return out


def _adaptation(experiment, results: dict) -> dict:
    """Per adaptive-regions variant and method: the number of regions holding data at each step
    (mean over runs), splits per run, the share of seen interactions each refit relabelled and
    the final sizes of the regions (largest first, mean over runs)."""
    from scipy import stats as sp_stats

    base = results[experiment.variants[0].name]  # the frozen regions, same runs' key stream
    out = {}
    for v in experiment.variants:
        res = results[v.name]
        if not all("sizes" in r for r in res.values()):
            continue
        out[v.name] = {}
        for m, r in res.items():
            paired = {}
            if m in base and np.shape(base[m]["mse"]) == np.shape(r["mse"]):
                d = np.asarray(r["mse"], np.float64)[:, -1] - np.asarray(base[m]["mse"],
                                                                         np.float64)[:, -1]
                ok = np.isfinite(d)
                p = (float(sp_stats.wilcoxon(d[ok]).pvalue) if ok.sum() >= 2
                     and np.any(d[ok] != 0) else None)
                paired = {"mean_diff": float(d[ok].mean()), "better": int((d[ok] < 0).sum()),
                          "n": int(ok.sum()), "wilcoxon_p": p}
            sizes = np.asarray(r["sizes"])  # [runs, steps, K]
            n_regions = (sizes > 0).sum(axis=-1)
            splits = (np.asarray(r["split"]) >= 0).sum(axis=1)
            refit_steps = np.flatnonzero(np.asarray(r["relabelled"]).any(axis=0)
                                         | (np.asarray(r["split"]) >= 0).any(axis=0))
            final = -np.sort(-sizes[:, -1], axis=-1)
            out[v.name][m] = {
                "regions_by_step": n_regions.mean(axis=0).tolist(),
                "final_regions": _over_runs(n_regions[:, -1].astype(np.float64)),
                "splits": _over_runs(splits.astype(np.float64)),
                "refit_steps": refit_steps.tolist(),
                "relabelled": np.asarray(r["relabelled"])[:, refit_steps].mean(axis=0).tolist(),
                "final_sizes": final.mean(axis=0).tolist(), "paired": paired}
    return out


def _live(experiment, results: dict) -> dict:
    """Per live variant and method: candidates kept per step (mean; share of steps short of
    kappa), proposal rounds used, the share of kept candidates filed under the region they were
    routed to, interactions simulated, and the final MSE both ways (own region, routed)."""
    out = {}
    for v in experiment.variants:
        if v.live is None:
            continue
        out[v.name] = {}
        for m, r in results[v.name].items():
            kept = np.asarray(r["kept"], np.float64)
            out[v.name][m] = {
                "kept_mean": float(kept.mean()),
                "short_steps": float((kept < v.explore.k).mean()),
                "rounds_mean": float(np.asarray(r["rounds"]).mean()),
                "filed_as_routed": float(np.asarray(r["filed_as_routed"]).sum()
                                         / max(kept.sum(), 1.0)),
                "simulated": _over_runs(np.asarray(r["simulated"])[:, -1].astype(np.float64)),
                "final_own": _over_runs(np.asarray(r["mse"])[:, -1].astype(np.float64)),
                "final_routed": _over_runs(np.asarray(r["final_routed_mse"], np.float64))}
    return out


def _variant_stats(res: dict) -> dict:
    f = finals(res)
    table = st.summary_table(f)
    out = {"table": table, "diverged": {m: int(len(r["mse"]) - len(f[m]))
                                        for m, r in res.items()}}
    if len(f) >= 2 and all(len(v) >= 2 for v in f.values()):
        out["anova"] = st.compare_groups(f, STATS)
    return out


def analyse(experiment, results: dict, sweep) -> dict:
    """Per variant: the final-MSE table and ANOVA + post-hoc; for the main comparison also the
    per-step tests (Fig. 4b), the regions' reading and the exploration order (Section V-C)."""
    from latent.report import CATEGORIES, Annotations, stability

    stats = {"experiment": experiment.name, "title": experiment.title, "paper": experiment.paper,
             "variants": {}}
    for v in experiment.variants:
        s = _variant_stats(results[v.name])
        s.update(label=v.label, value=v.value, n_runs=v.n_runs, methods=list(v.methods))
        stats["variants"][v.name] = s
    v = experiment.variants[0]  # the further analyses are of the first variant
    res = results[v.name]
    if "region_mean" in experiment.analyses:
        stats["region_mean"] = _region_means(v, sweep)
    if "routing" in experiment.analyses:
        stats["routing_agreement"] = _routing_agreement(v, sweep)
    if "window" in experiment.analyses:
        stats["window"] = _windows(experiment, results)
    if "adaptation" in experiment.analyses:
        stats["adaptation"] = _adaptation(experiment, results)
    if "live" in experiment.analyses:
        stats["live"] = _live(experiment, results)
    three = {m: res[m]["mse"] for m in THREE if m in res}
    if ("per_step" in experiment.analyses and all(len(x) >= 2 for x in three.values())
            and len(three) >= 2):
        steps = st.per_step_tests(three, STATS)
        stats["per_step"] = {
            "steps": steps["steps"],
            "post_hoc": [r["post_hoc"] for r in steps["results"]],
            "anova_p": [r["p"] for r in steps["results"]],
            "pairs": {f"{a}-{b}": [next(p["p"] for p in r["pairwise"] if (p["a"], p["b"]) ==
                                        (a, b)) for r in steps["results"]]
                      for a, b in _pairs(list(three))},
            "significant_from": {f"{a}-{b}": st.first_step_significant_after(steps, a, b)
                                 for a, b in _pairs(list(three))},
        }
    if "regions" not in experiment.analyses:
        return stats
    annotations = Annotations.from_dataset(sweep.dataset(), sweep.pool().rows)
    stats["regions"] = {}
    for m in v.methods:
        labels = sweep.regions(v.regions, m, v.n_runs)
        s = stability(labels, annotations, v.regions.n_regions, METHOD_NAMES[m])
        s["first_run"] = s.pop("reports")[0]
        stats["regions"][m] = s
    lp = latent_lp_by_category(v, res, sweep, annotations)
    present = [c for c in range(len(CATEGORIES)) if np.isfinite(lp[:, 0, c]).all()]
    stats["order"] = None
    if len(present) >= 2:
        names = [paper_region_name(CATEGORIES[c]) for c in present]
        stats["order"] = st.exploration_order(lp[:, :, present], STATS, region_names=names)
        stats["order"]["categories_in_every_run"] = names
    return stats


def paper_region_name(category: str) -> str:
    from latent.report import CATEGORY_NAMES

    return CATEGORY_NAMES[category]


def _pairs(names):
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def _mean_std(s: dict) -> dict:
    return {r["method"]: (r["mean"], r["std"] or 0.0) for r in s["table"]}


def figures(experiment, results: dict, stats: dict, sweep) -> list:
    """Every figure of one experiment under DIR/figures/."""
    out = sweep.dir.path("figures")
    made = []
    name = experiment.name
    if experiment.figure == "curves":
        res = results[experiment.variants[0].name]
        made += fig_mod.mse_curves({m: r["mse"] for m, r in res.items()},
                                   f"{out}/{name}_mse", title=experiment.figure_title)
    if "regions" in experiment.analyses:
        made += _region_figures(experiment, results, stats, sweep, out)
    if experiment.figure == "sweep":
        variants = experiment.variants
        values = [v.value for v in variants]
        per = {v.name: _mean_std(stats["variants"][v.name]) for v in variants}
        methods = list(variants[0].methods)
        ours = {m: ([per[v.name][m][0] for v in variants], [per[v.name][m][1] for v in variants])
                for m in methods}
        theirs = {m: [_paper_mean((experiment.paper_row(v.name, v.value) or {}).get(m))
                      for v in variants] for m in methods}
        made += fig_mod.sweep_lines(values, ours, f"{out}/{name}", xlabel=experiment.axis,
                                    title=experiment.title, paper=theirs)
    if experiment.figure == "bars":
        rows = [(v.label, _mean_std(stats["variants"][v.name])) for v in experiment.variants]
        made += fig_mod.grouped_bars(rows, f"{out}/{name}", experiment.title)
    if "window" in experiment.analyses:
        for vname in stats.get("window", {}):
            v = next(u for u in experiment.variants if u.name == vname)
            made += fig_mod.window_curves(
                {m: r["theta"] for m, r in results[vname].items()}, f"{out}/{name}_{vname}",
                title=f"Learning-progress window, {v.label}",
                bounds=(v.explore.theta_min, v.explore.theta_max))
    if "adaptation" in experiment.analyses:
        for vname in stats.get("adaptation", {}):
            v = next(u for u in experiment.variants if u.name == vname)
            made += fig_mod.adaptation_curves(
                {m: {f: r[f] for f in ("sizes", "relabelled", "split")}
                 for m, r in results[vname].items()}, f"{out}/{name}_{vname}",
                title=f"Adaptive regions, {v.label}", refit_period=v.explore.refit_period)
    if "live" in experiment.analyses:
        curves = {v.label: {m: (r["n_used"], r["mse"]) for m, r in results[v.name].items()}
                  for v in experiment.variants}
        lv = next(v for v in experiment.variants if v.live is not None)
        made += fig_mod.live_curves(curves, {m: (r["filed_as_routed"], r["kept"])
                                             for m, r in results[lv.name].items()},
                                    f"{out}/{name}_mse", title=experiment.title)
    return made


def _paper_mean(x):
    if x is None:
        return np.nan
    return x[0] if isinstance(x, tuple) else x


def _region_figures(experiment, results, stats, sweep, out) -> list:
    """The regions' and learning progress's figures of the first variant (analysis "regions")."""
    from latent import regions as region_mod
    from latent.report import CATEGORIES, Annotations, plot_latent
    from mjx_sim import pictures

    v = experiment.variants[0]
    res = results[v.name]
    made = []
    ps = stats.get("per_step")
    if ps:
        sig = {f"{METHOD_NAMES[a]} vs {METHOD_NAMES[b]}": np.array(p) < 0.001
               for (a, b), p in zip(_pairs([m for m in THREE if m in res]),
                                    ps["pairs"].values(), strict=True)}
        made += fig_mod.mse_curves({m: res[m]["mse"] for m in THREE if m in res},
                                   f"{out}/main_mse_three", significance=sig,
                                   title="Weighted MSE with per-step post-hoc significance")
    annotations = Annotations.from_dataset(sweep.dataset(), sweep.pool().rows)
    names = {}
    for m in THREE:
        if m in res and m != "random":
            mapping = align_to_categories(sweep.regions(v.regions, m, 1), annotations,
                                          v.regions.n_regions)[0]
            names[m] = [f"R{k + 1} ({paper_region_name(CATEGORIES[c])})" if c >= 0 else
                        f"R{k + 1}" for k, c in enumerate(mapping)]
    made += fig_mod.lp_single_runs({m: res[m]["lp"][0] for m in THREE if m in res},
                                   f"{out}/lp_single_run", STATS.smooth_window, names)
    lp = latent_lp_by_category(v, res, sweep, annotations)
    order = stats.get("order") or {}
    made += fig_mod.lp_mean(lp, [paper_region_name(c) for c in CATEGORIES], f"{out}/lp_mean",
                            STATS.smooth_window, [p["t"] for p in order.get("points", [])])
    for m in ("latent", "outcome"):
        if m in stats.get("regions", {}):
            made += fig_mod.region_composition(stats["regions"][m]["first_run"],
                                               f"{out}/regions_{m}",
                                               f"{METHOD_NAMES[m]} regions, run 0")
    # the latent space of LatentIM's run 0: the regions stage's fit where this process made it,
    # else run 0's encoder refitted alone (same key, same fit up to XLA's rounding of a batch
    # of one)
    from experiments import pipeline

    pool = sweep.pool()
    fitted = sweep.fitted_regions(v.regions, "latent", 1)
    labels, fit = fitted if fitted is not None else pipeline.region_labels(
        pipeline.RunKeys(sweep.preset.seed), [0], "latent", pool, v.regions)
    z = region_mod.embed_points(region_mod.unstack(fit, 0), pool.codes, pool.actions,
                                pool.outcomes, v.regions)
    if z is not None and z.shape[1] == 3:
        made.append(plot_latent(z, labels[0], f"{out}/latent_regions.png",
                                names=[f"R{k + 1}" for k in range(v.regions.n_regions)],
                                title="LatentIM run 0: latent space by region"))
        made.append(plot_latent(z, annotations.category, f"{out}/latent_categories.png",
                                names=list(CATEGORIES),
                                title="LatentIM run 0: latent space by gripper x lifted"))
    made.append(pictures.depth_contact_sheet(sweep.dataset(), f"{out}/depth_images.png"))
    return made
