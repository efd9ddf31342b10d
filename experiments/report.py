"""A sweep's summary.json and report.md: every experiment's tables beside the paper's numbers,
the claims' verdicts (`claim_verdicts`), the simulated world, the encoder and the stage times.
"""

from __future__ import annotations

import os

import numpy as np

from experiments import paper_numbers as paper
from experiments.store import read_json, read_npz, stage_records, write_json, write_text
from latent.regions import METHOD_NAMES


def _fmt(x, f=".5f"):
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, f)


def _stars_vs(s: dict, ref: str, m: str) -> str:
    a = s.get("anova")
    if not a or m == ref:
        return ""
    for p in a["pairwise"]:
        if {p["a"], p["b"]} == {ref, m}:
            return p["stars"]
    return ""


def _table(s: dict, paper_ref: dict | None) -> list[str]:
    lines = ["| method | ours: mean | std | n | vs LatentIM | paper: mean | paper: std |",
             "|---|---:|---:|---:|---|---:|---:|"]
    for row in s["table"]:
        m = row["method"]
        ref = (paper_ref or {}).get(m)
        pm, psd = (ref if isinstance(ref, tuple) else (ref, None)) if ref is not None else (
            None, None)
        lines.append(f"| {METHOD_NAMES[m]} | {_fmt(row['mean'])} | {_fmt(row['std'], '.6f')} | "
                     f"{row['n']} | {_stars_vs(s, 'latent', m)} | {_fmt(pm)} | "
                     f"{_fmt(psd, '.6f')} |")
    a = s.get("anova")
    if a:
        lines.append("")
        lines.append(f"One-way ANOVA F({a['df_between']}, {a['df_within']}) = {a['F']:.2f}, "
                     f"p = {a['p']:.2g} ({a['stars']}); post-hoc: {a['post_hoc']} (Levene p = "
                     f"{a['levene_p']:.2g}).")
    return lines


def _best(s: dict) -> str:
    return min(s["table"], key=lambda r: r["mean"])["method"]


def _ranking(s: dict) -> list[str]:
    """A variant's methods from lowest to highest final MSE."""
    return [r["method"] for r in sorted(s["table"], key=lambda r: r["mean"])]


def _ranked_names(s: dict) -> str:
    return ", ".join(METHOD_NAMES[m] for m in _ranking(s))


def _region_mean_note(base: dict | None, best: str) -> str:
    """The best method's region-mean reference beside the other methods' (for its verdict)."""
    if not base or best not in base:
        return ""
    b = base[best]["mean"]
    return (f" {METHOD_NAMES[best]}'s regions alone (each test point answered with its region's "
            f"mean outcome, no model) give {b:.4f}; the other methods' regions alone: "
            + ", ".join(f"{METHOD_NAMES[m]} {r['mean']:.4f}" for m, r in base.items()
                        if m != best) + " (table below).")


def claim_verdicts(stats: dict) -> list[dict]:
    """The paper's claims that `stats` (experiment name -> `analyse` output) can test, each as
    {"key": a key of paper_numbers.CLAIMS, "claim", "holds": bool, "detail"}, in report order;
    the routed comparison (ours, no claim of the paper) comes as key "routed", holds None."""
    out = []

    def say(claim, holds, detail):
        key = next(k for k, c in paper.CLAIMS.items() if c == claim)
        out.append({"key": key, "claim": claim, "holds": bool(holds), "detail": detail})

    if "main" in stats:
        s = stats["main"]["variants"]["main"]
        best = _best(s)
        say(paper.CLAIMS["main_order"], best == "latent",
            f"Lowest final MSE: {METHOD_NAMES[best]}; ranking {_ranked_names(s)}"
            + " (paper: LatentIM, ObjectIM, OutcomeIM, ActionIM, RandomIM)."
            + _region_mean_note(stats["main"].get("region_mean"), best))
        ps = stats["main"].get("per_step")
        if ps:
            t = ps["significant_from"].get("latent-outcome")
            s_lat = {r["method"]: r["mean"] for r in s["table"]}
            lower = s_lat.get("latent", np.inf) < s_lat.get("outcome", -np.inf)
            say(paper.CLAIMS["main_significance"], t is not None and t <= 50 and lower,
                ("LatentIM vs OutcomeIM not different at p < 0.001 at the last step"
                 if t is None else f"LatentIM vs OutcomeIM significant (p < 0.001) from step "
                 f"{t + 1} to the end") + "; LatentIM "
                f"{'lower' if lower else 'higher'} at the end.")
        if "routed" in stats:
            r = stats["routed"]["variants"]["main"]
            out.append({"key": "routed", "claim": "Ours, not a claim of the paper: the main "
                        "comparison with test points routed by their inputs", "holds": None,
                        "detail": f"(`latent.routing`): lowest final MSE: "
                        f"{METHOD_NAMES[_best(r)]}; ranking {_ranked_names(r)} (own regions "
                        f"above: {_ranked_names(s)})."})
        order = stats["main"].get("order")
        if order:
            k = order["kruskal"]
            top = order["ranking"][0]["region"]
            say(paper.CLAIMS["exploration_order"], k["p"] < 0.01 and top.startswith("l_"),
                f"Kruskal-Wallis H({k['df']}) = {k['H']:.1f}, p = {k['p']:.2g}; highest mean LP "
                f"over the window: " + ", ".join(r["region"] for r in order["ranking"])
                + " (paper: l_pinch, l_power, n_pinch, n_close, n_power).")
    if "epsilon" in stats:
        bests = {v["label"]: _best(v) for v in stats["epsilon"]["variants"].values()}
        say(paper.CLAIMS["epsilon"], all(b == "latent" for b in bests.values()),
            "Lowest per epsilon: " + ", ".join(f"{k}: {METHOD_NAMES[b]}"
                                               for k, b in bests.items()) + ".")
    if "regions" in stats:
        bests = {int(v["value"]): _best(v) for v in stats["regions"]["variants"].values()}
        holds = all(b == "latent" for n, b in bests.items() if n >= 5) and all(
            b == "outcome" for n, b in bests.items() if n <= 3)
        say(paper.CLAIMS["regions"], holds, "Lowest per region count: " + ", ".join(
            f"{n}: {METHOD_NAMES[b]}" for n, b in sorted(bests.items())) + ".")
    if "inverse" in stats:
        s = stats["inverse"]["variants"]["inverse"]
        top2 = _ranking(s)[:2]
        say(paper.CLAIMS["inverse"], set(top2) == {"latent", "action"},
            f"Two lowest: {', '.join(METHOD_NAMES[m] for m in top2)}.")
    if "components" in stats and "main" in stats:
        var = stats["components"]["variants"]
        main = {r["method"]: r["mean"] for r in stats["main"]["variants"]["main"]["table"]}
        alt_best = {k: _best(var[k]) for k in ("pca", "ae", "kmeans") if k in var}
        worse = ("linear" in var and all(
            r["mean"] > main.get(r["method"], np.inf) for r in var["linear"]["table"]))
        say(paper.CLAIMS["components"], all(b == "latent" for b in alt_best.values()) and worse,
            "Lowest per row: " + ", ".join(f"{k}: {METHOD_NAMES[b]}" for k, b in
                                           alt_best.items())
            + f"; linear worse than ReLU for every method: {'yes' if worse else 'no'}.")
    return out


def _verdicts(stats: dict) -> list[str]:
    """The paper's claims as report lines, each with whether our numbers support it."""
    lines = []
    for v in claim_verdicts(stats):
        if v["holds"] is None:
            lines.append(f"- **{v['claim']}** {v['detail']}")
        else:
            lines.append(f"- **{v['claim']}**: {'holds' if v['holds'] else 'does not hold'} "
                         f"here. {v['detail']}")
    return lines


def _code_neighbour_line(nb: dict) -> str:
    """One sentence on how the CAE's codes keep the objects apart
    (`latent.report.code_neighbours`)."""
    by = nb["by_type"]
    if not by:
        return "Codes: fewer than two objects of any type."
    types = ", ".join(f"{t} {v['nearest_adjacent']:.0%}" for t, v in by.items())
    own = ", ".join(f"{t} {v['nearest_of_own_type']:.0%}" for t, v in by.items())
    return (f"Codes: each object's nearest code among its type's is that of an adjacent grid "
            f"value (the cup's yaw around the circle) for {types} of the objects; the nearest "
            f"code of all is of the object's own type for {own}; the closest two objects' "
            f"codes are {nb['min_distance']:.3f} apart, the median pair "
            f"{nb['median_distance']:.3f}.")


def physics_section(root: str, checksum: str | None = None) -> tuple[dict | None, list[str]]:
    """The physics study's table under the sweep directory `root` (`physics_table.read_table`)
    and the report's section on it; (None, []) without one. checksum: the sweep's own dataset
    checksum, which says whether the study's row of the sweep's physics is this sweep's."""
    from experiments import physics_table

    study = physics_table.read_table(root)
    if not study:
        return None, []
    base = next((r for r in study["rows"] if r["physics"] == study.get("base_physics")), None)
    if study["folder"] != "physics":
        own = (f"{study.get('runs_per_method')} runs per method, fewer than this sweep's: "
               f"every row, this sweep's physics too, from {study['folder']}/")
    elif base is not None and checksum and base.get("dataset_checksum") != checksum:
        own = (f"its {base['physics']} row is a sweep of its own on grid "
               f"`{physics_table.grid(base)}`, not this sweep's "
               f"`{checksum[:12]}`")
    else:
        own = "this sweep's own row from here"
    png = os.path.join(study["folder"], physics_table.FIGURE)
    figure = (["", f"![Final MSE per physics variant]({png})"]
              if os.path.exists(os.path.join(root, png)) else [])
    return study, (["", "## Does the conclusion depend on the simulator?", "",
                    f"The main comparison ({', '.join(physics_table.EXPERIMENTS)}) under each "
                    f"physics variant (`python -m experiments.physics_study`; per variant a "
                    f"sweep in {study['folder']}/<variant>/; {own}):", ""]
                   + physics_table.markdown(study) + figure)


def report(sweep, stats: dict) -> dict:
    """summary.json (per experiment, variant and method: final MSE mean, std, n) and report.md."""
    data = sweep.dataset()
    # the grid's array checksum: the same command gives other bits on another host
    # (docs/reliability.md), so results name the grid they come from
    summary = {"preset": sweep.preset.name, "seed": sweep.preset.seed,
               "dataset": {"checksum": data.metadata["checksum"], "interactions": len(data),
                           "engine": data.metadata.get("engine"),
                           "physics": data.metadata.get("physics")},
               "experiments": {}}
    for name, s in stats.items():
        summary["experiments"][name] = {
            vname: {r["method"]: {"mean": r["mean"], "std": r["std"], "n": r["n"]}
                    for r in v["table"]} for vname, v in s["variants"].items()}
    timing = sweep.timing_record()
    summary["timings"] = timing

    # a resumed sweep's stages may have run elsewhere (GPU explore, CPU statistics): name all
    devices = sorted({r.get("device") for r in stage_records(sweep.dir.root).values()
                      if r.get("device")} | {timing["device"]})
    lines = [f"# Sweep report: preset `{sweep.preset.name}`, seed {sweep.preset.seed}", "",
             f"Devices: {', '.join(devices)} (per output: Stage times). Final weighted MSE "
             f"(eqs. 3-4) on each run's held-out test split, after "
             f"{sweep.preset.explore.steps} exploration steps, on {len(data):,} simulated "
             f"interactions (dataset sha256 `{data.metadata['checksum'][:12]}`). Stars: "
             f"post-hoc p against "
             f"LatentIM (*** < 0.001, ** < 0.01, * < 0.05, ns). Paper numbers are from its "
             f"Appendix tables; its MSE is on a different simulation and scaling, so compare "
             f"orderings and significance, not absolute values.", "",
             "## What the paper claims, and whether it holds here", ""]
    if sweep.preset.overrides:
        summary["overrides"] = list(sweep.preset.overrides)
        lines[4:4] = ["Preset fields set on the command line (`--set`): " + ", ".join(
            f"`{o}`" for o in sweep.preset.overrides) + ".", ""]
    lines += _verdicts(stats) or ["- (no experiment with a claim was run)"]
    world_path = sweep.dir.path("dataset", "fidelity.json")
    if os.path.exists(world_path):
        from mjx_sim import fidelity

        world = read_json(world_path)
        summary["fidelity"] = {"physics": world.get("physics"),
                               "held": world.get("lifted_cups_and_cylinders_held"),
                               "floor": (world.get("learnability_floor") or {}).get("mse"),
                               "chaos": (world.get("chaos") or {}).get("chaos_index")}
        lines += ["", "## Simulated world", ""] + fidelity.markdown(world) + [
            "", "![orientation](figures/world_orientation.png) "
            "![contact speed](figures/world_contact.png)"]
    recon_path = sweep.dir.path("cae", "reconstruction.json")
    if os.path.exists(recon_path):
        r = read_json(recon_path)
        summary["cae"] = r
        lines += ["", "## Object encoder (CAE)", "",
                  f"{r['n_images']} depth images, each encoded to {sweep.preset.cae.code_dim} "
                  f"numbers; after training: binary cross-entropy {r['bce']:.4f} (its floor, the "
                  f"targets' own entropy, {r['bce_floor']:.4f}), depth RMSE over the objects' "
                  f"pixels {r['object_rmse_m'] * 1e3:.1f} mm, largest pixel error "
                  f"{r['max_abs_m'] * 1e3:.0f} mm."]
        codes_path = sweep.dir.path("cae", "codes.npz")
        if os.path.exists(codes_path):
            from latent.report import code_neighbours, image_objects

            nb = code_neighbours(read_npz(codes_path)["codes"], *image_objects(data))
            summary["cae"] = dict(r, code_neighbours=nb)
            lines += ["", _code_neighbour_line(nb)]
        if os.path.exists(sweep.dir.path("figures", "cae_reconstruction.png")):
            lines += ["", "![CAE reconstructions](figures/cae_reconstruction.png)"]
    study, physics_lines = physics_section(sweep.dir.root, data.metadata["checksum"])
    if study:
        summary["physics_study"] = study["rows"]
        lines += physics_lines
    declared = {e.name: e for e in sweep.preset.experiments}
    for name, s in stats.items():
        lines += ["", f"## {s['title']} ({s['paper']})", ""]
        for vname, v in s["variants"].items():
            ref = declared[name].paper_row(vname, v["value"])
            lines += [f"### {v['label']}", ""] + _table(v, ref) + [""]
            dv = {m: n for m, n in v["diverged"].items() if n}
            if dv:
                lines.append(f"Diverged runs left out: {dv}.")
        lines += _region_mean_lines(s)
        lines += _per_step_and_region_lines(s)
        lines += _window_lines(name, s)
        lines += _adaptation_lines(name, s)
        lines += _live_lines(name, s)
    lines += ["", "## Stage times", "", "Where and how long each output was computed (from "
              "the stage records; a resumed sweep keeps the original times; variants run as one "
              "batch share its time evenly, a variant scored from another's runs takes none):", "",
              "| output | seconds | device | finished |", "|---|---:|---|---|"]
    records = stage_records(sweep.dir.root)
    for name, r in records.items():
        shared = (f" (one batch with {', '.join(r['batched_with'])})"
                  if r.get("batched_with") else
                  f" (the runs of {r['scored_from_runs_of'].removeprefix('experiments/')}, "
                  f"scored its way)" if r.get("scored_from_runs_of") else "")
        lines.append(f"| {name}{shared} | {r.get('seconds', float('nan')):.1f} | "
                     f"{r.get('device', '?')} | {r.get('finished', '?')} |")
    by_stage: dict = {}
    for name, r in records.items():
        stage = name.split("/")[0].split("-")[0]
        by_stage[stage] = by_stage.get(stage, 0.0) + r.get("seconds", 0.0)
    summary["compute_seconds_by_stage"] = by_stage
    write_json(sweep.dir.path("summary.json"), summary)
    lines += ["", "Total per stage: " + ", ".join(f"{k} {v:.1f} s" for k, v in by_stage.items())
              + ".", "", f"This invocation ({timing['device']}), by stage (compile: JAX's "
              "tracing, lowering and XLA compile, summed over threads; programs: XLA compiles, "
              "compilation-cache hits included; peak: the process's device memory so far):",
              "",
              "| stage | seconds | of them compiling | programs compiled | slowest to compile "
              "(s) | peak device memory |", "|---|---:|---:|---:|---|---:|"]
    for k, t in timing["stages"].items():
        peak = t.get("peak_device_bytes")
        slowest = ", ".join(f"{name} {s:.1f}" for name, s in t.get("slowest_programs", [])[:3])
        lines.append(f"| {k}{' (reused)' if t['reused'] else ''} | {t['seconds']:.1f} | "
                     f"{t.get('compile_seconds', 0.0):.1f} | {t.get('programs', '-')} | "
                     f"{slowest or '-'} | {'-' if peak is None else f'{peak / 2**30:.2f} GiB'} |")
    ds_t = timing.get("dataset_stage_timings_s")
    if ds_t:
        lines += ["", "Dataset generation (when simulated): " + ", ".join(
            f"{k} {v:.1f} s" for k, v in ds_t.items())]
    write_text(sweep.dir.path("report.md"), "\n".join(lines) + "\n")
    return summary


def _adaptation_lines(name: str, s: dict) -> list[str]:
    lines = []
    for vname, by_method in s.get("adaptation", {}).items():
        label = s["variants"][vname]["label"]
        lines += [f"With {label} (mean ± std over runs): regions at the end, splits per run, "
                  f"the share of seen interactions the refits relabelled (mean over refits): "
                  + "; ".join(
                      f"{METHOD_NAMES.get(m, m)} {a['final_regions']['mean']:.1f} ± "
                      f"{a['final_regions']['std']:.1f} regions, {a['splits']['mean']:.1f} "
                      f"splits, {100 * np.mean(a['relabelled'] or [0.0]):.1f}% relabelled"
                      for m, a in by_method.items()) + ".", "",
                  "Final MSE against the frozen regions' same runs (paired: mean difference, "
                  "runs where adapting was better, Wilcoxon signed-rank p): " + "; ".join(
                      f"{METHOD_NAMES.get(m, m)} {a['paired']['mean_diff']:+.5f}, "
                      f"{a['paired']['better']}/{a['paired']['n']}, p = "
                      + (f"{a['paired']['wilcoxon_p']:.2g}" if a['paired']['wilcoxon_p']
                         is not None else "-")
                      for m, a in by_method.items() if a.get("paired")) + ".", "",
                  f"![adaptive regions](figures/{name}_{vname}.png)", ""]
    return lines


def _live_lines(name: str, s: dict) -> list[str]:
    lines = []
    for vname, by_method in s.get("live", {}).items():
        label = s["variants"][vname]["label"]
        lines += [f"{label[0].upper() + label[1:]}: candidates kept per step (of kappa; share "
                  f"of steps short of it), proposal rounds, kept candidates filed under the "
                  f"region they were routed to, final MSE own / routed (mean ± std over runs):",
                  "", "| method | kept | short steps | rounds | filed as routed | simulated | "
                  "final own | final routed |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {METHOD_NAMES.get(m, m)} | {a['kept_mean']:.2f} | "
                  f"{100 * a['short_steps']:.0f}% | {a['rounds_mean']:.2f} | "
                  f"{100 * a['filed_as_routed']:.0f}% | {a['simulated']['mean']:.0f} | "
                  f"{a['final_own']['mean']:.5f} ± {a['final_own']['std']:.5f} | "
                  f"{a['final_routed']['mean']:.5f} ± {a['final_routed']['std']:.5f} |"
                  for m, a in by_method.items()]
        lines += ["", f"![live against pool](figures/{name}_mse.png)", ""]
    return lines


def _window_lines(name: str, s: dict) -> list[str]:
    lines = []
    for vname, by_method in s.get("window", {}).items():
        label = s["variants"][vname]["label"]
        lines += [f"The {label} window over the last quarter of the steps (mean over runs, "
                  f"std between runs; range over all steps): " + "; ".join(
                      f"{METHOD_NAMES.get(m, m)} {w['late_mean']:.1f} ± {w['late_std']:.1f} "
                      f"({w['min']}-{w['max']})" for m, w in by_method.items()) + ".", ""]
        against = {m: w.get("against_fixed") for m, w in by_method.items()
                   if w.get("against_fixed")}
        if against:
            lines += [f"Final MSE, {label} minus each fixed window (Welch's t-test p): "
                      + "; ".join(f"{METHOD_NAMES.get(m, m)} " + ", ".join(
                    f"{s['variants'][f]['label']} {c['diff']:+.5f} (p = {c['p']:.2g})"
                    for f, c in by_fixed.items()) for m, by_fixed in against.items()) + ".", ""]
        lines += [f"![window](figures/{name}_{vname}.png)", ""]
    return lines


def _region_mean_lines(s: dict) -> list[str]:
    base = s.get("region_mean")
    if not base:
        return []
    agree = s.get("routing_agreement")
    head = (["Test rows routed to their own region: " + ", ".join(
        f"{METHOD_NAMES[m]} {a['mean']:.1%}" for m, a in agree.items()) + " (mean over runs).",
        ""] if agree else [])
    variant = next(iter(s["variants"].values()))
    trained = {r["method"]: r["mean"] for r in variant["table"]}
    lines = head + [
        "What the regions alone explain: the weighted MSE of answering each test point with the "
        "mean outcome of the explorable rows of the region it is scored in (no forward model, "
        "no exploration), beside the final MSE of the trained models:", "",
        "| method | region means | trained models (final) |", "|---|---:|---:|"]
    for m, b in base.items():
        lines.append(f"| {METHOD_NAMES[m]} | {b['mean']:.4f} +- {b['std']:.4f} | "
                     f"{_fmt(trained.get(m, np.nan), '.4f')} |")
    return lines + [""]


def _per_step_and_region_lines(s: dict) -> list[str]:
    """The per-step tests', the regions' and the exploration order's lines, where computed."""
    lines = []
    ps = s.get("per_step")
    if ps:
        lines += ["Per-step post-hoc (Fig. 4b): first step from which each pair stays "
                  "significant at p < 0.001: " + ", ".join(
                      f"{k}: {'never' if t is None else t + 1}"
                      for k, t in ps["significant_from"].items()) + ".", ""]
    for r in s.get("regions", {}).values():
        lines.append(f"- Regions of {r['method']}: the paper's five categories in "
                     f"{r['paper_match']}/{r['runs']} runs; category purity "
                     f"{r['purity']['mean']:.3f} +- {r['purity']['std']:.3f}; ARI between runs "
                     f"{r['ari']['mean']:.3f}.")
    if "order" not in s:  # not an experiment with the "regions" analysis
        return lines
    order = s["order"]
    if order:
        k = order["kruskal"]
        lines += ["", f"Exploration order (LatentIM, regions matched to categories; runs where "
                      f"every category has a region): Kruskal-Wallis over t in "
                      f"{order['window']}: H({k['df']}) = {k['H']:.2f}, p = {k['p']:.2g}. "
                      f"Mean LP ranking: " + ", ".join(
                          f"{r['region']} {r['mean_lp']:.2e}" for r in order["ranking"]) + "."]
    else:
        lines += ["", "Exploration order: fewer than two categories had a LatentIM region in "
                      "every run; no test."]
    return lines
