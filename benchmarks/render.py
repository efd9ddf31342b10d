"""Markdown tables from benchmark run directories, written between markers in a doc.

A doc holds, for each suite it shows,

    <!-- benchmarks: SUITE -->
    (generated: everything up to the closing marker is replaced)
    <!-- /benchmarks: SUITE -->

and each table has one row per measurement of every run directory that holds the suite's JSON,
newest first, with its device and date.
"""

from __future__ import annotations

import glob
import json
import os
import re

from benchmarks.bench_report import datasheet_peak_tflops
from benchmarks.suites import ROOT
from mjx_sim import files

DEFAULT_GLOB = os.path.join("results", "paper", "bench", "*", "run.json")
# the newest paper-suite measurement of each device, one file (`paper_suite`)
PAPER_SUITE_JSON = os.path.join("results", "paper", "bench", "paper_suite.json")
_MARK = re.compile(r"(<!-- benchmarks: ([\w-]+) -->\n)(.*?)(<!-- /benchmarks: \2 -->)", re.S)


def c_tick(entries) -> list[str]:
    """Per object type: CPU milliseconds an interaction of the engine's loop, of the plainly
    written law and of the physics alone, and the two loops' Python a control tick."""
    rows = []
    for run, data in entries:
        for r in data.get("rows", []):
            rows.append(_where(run) + [
                data.get("physics", ""), r["object"], f"{r['interactions']}", f"{r['reps']}",
                f"{r['mean_ticks']:.0f}", f"{r['physics_ms']:.2f}", f"{r['engine_ms']:.2f}",
                f"{r['plain_ms']:.2f}", f"{r['engine_python_us_per_tick']:.1f}",
                f"{r['plain_python_us_per_tick']:.1f}", "yes" if r["same_results"] else "no"])
    return _table(["device", "date", "physics", "object", "interactions", "reps", "ticks",
                   "physics ms", "engine ms", "numpy loop ms", "engine Python us a tick",
                   "numpy loop Python us a tick", "same results"], rows)


class RenderError(ValueError):
    """A run directory or doc that cannot be read: one line."""


# suites whose commands write one JSON per variant, named PREFIX + variant
_VARIANT_PREFIXES = {"scan_variants_": "scan-variants", "scan_sizes_": "scan-sizes",
                     "scan_eval_": "scan-eval", "scan_path_": "scan-path",
                     "sim_graphs_": "sim-graphs",
                     "solver_profile_": "solver-profile"}


def _variant_prefix(stem: str) -> str | None:
    return next((p for p in _VARIANT_PREFIXES if stem.startswith(p)), None)


def suite_of(filename: str) -> str | None:
    stem = os.path.splitext(os.path.basename(filename))[0]
    if prefix := _variant_prefix(stem):
        return _VARIANT_PREFIXES[prefix]
    return {"multi_device": "multi-device", "update_cost": "update-cost",
            "determinism_det": "determinism-det", "rollout_trace": "rollout-trace",
            "sim_batch": "sim-batch", "c_tick": "c-tick"}.get(stem, stem)


def _num(x, fmt: str, none: str = "") -> str:
    return none if x is None else format(x, fmt)


def _numeric(text: str) -> bool:
    try:
        float(text.strip("*x ").replace(",", ""))
        return True
    except ValueError:
        return text in ("", "-")


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table; columns of numbers right-aligned."""
    right = [all(_numeric(r[i]) for r in rows) for i in range(len(head))]
    out = ["| " + " | ".join(head) + " |",
           "|" + "|".join("---:" if r else "---" for r in right) + "|"]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def device_label(run: dict, device: str | None = None) -> str:
    """The device a run measured on; a CPU's with its model and core count, which set CPU
    times (runs recorded before the model was probed name the CPU alone)."""
    device = device or run["device"]
    if run.get("platform") == "cpu" and run.get("cpu_model"):
        return f"{device} ({run['cpu_model']}, {run.get('cpu_count')} cores)"
    return device


def _where(run: dict) -> list[str]:
    return [device_label(run), run["date"]]


def sim(entries) -> list[str]:
    rows = []
    for run, data in entries:
        for r in data.get("rows", []):
            mjx = r["engine"] == "mjx"
            # a variant's C rows (its yardstick) are the same engine in every variant
            if r.get("dataset") or (run.get("variant") and not mjx):
                continue
            rows.append(_where(run) + [
                r.get("physics", run.get("physics", "?")), r["object"],
                # a row without the fields: MJX's own colliders (repeated contacts) and
                # its own dense Hessian
                (f"MJX ({r.get('contacts', 'repeats')}, {r.get('hessian', 'mjx')} Hessian)"
                 if mjx
                 else f"C, {r.get('threads', '?')} {r.get('workers', 'threads')}")
                + (f", graphs {run['variant']}" if run.get("variant") else ""),
                f"{r['batch']:,}",
                f"{r['interactions_per_s']:,.0f}", f"{r['env_steps_per_s'] / 1e6:.3f}",
                _num(r.get("compile_s"), ".1f"), _num(r.get("speedup_vs_c"), ".1f")])
    return _table(["device", "date", "physics", "object", "engine", "batch", "interactions/s",
                   "M env-steps/s", "compile s", "x vs C"], rows)


def dataset(entries) -> list[str]:
    rows = []
    for run, data in entries:
        ds = data.get("dataset") or {}
        if "n" in ds:  # one physics variant
            ds = {run.get("physics", "?"): ds}
        for physics, d in ds.items():
            t = d["timings_s"]
            rows.append(_where(run) + [
                physics, f"{d['n']:,}", f"{t['compile']:.1f}", f"{t['models']:.1f}",
                f"{t['plan']:.1f}", f"{t['render']:.1f}", f"{t['simulate']:.1f}",
                f"**{d['steady_state_s']:.1f}**", f"{d['wall_s']:.1f}",
                _num(d.get("c_engine_estimate_s"), ",.0f")])
    return _table(["device", "date", "physics", "interactions", "compile s", "models s",
                   "plan s", "render s", "simulate s", "steady state s", "wall s",
                   "C on every core s (est.)"], rows)


def scan(entries) -> list[str]:
    rows = []
    # each run's rows by runs a call (scan-sizes), in the order given otherwise
    first = {}
    for i, (run, _) in enumerate(entries):
        first.setdefault(run.get("dir"), i)
    entries = sorted(entries, key=lambda e: (first[e[0].get("dir")], e[1].get("runs") or 0))
    for run, data in entries:
        kernel = data.get("train_kernel", "xla")
        if data.get("fused_hidden_chunk"):
            kernel += f", chunks {data['fused_hidden_chunk']}"
        if (data.get("minibatches_per_iteration") or 1) > 1:
            kernel += f", {data['minibatches_per_iteration']} per iteration"
        if run.get("variant"):
            kernel += f" ({run['variant']})"
        peak = data.get("scan_peak_device_bytes")
        precision = data.get("matmul_precision") or "default"
        achieved = data.get("achieved_tflops")
        # the datasheet's dense peak at the run's precision where the run did not record one
        peak_tflops = data.get("peak_tflops") or datasheet_peak_tflops(data.get("device") or
                                                                       run["device"], precision)
        rows.append(_where(run) + [
            f"{data['runs']} x {data['steps']}", precision,
            kernel, f"{data['compile_s']:.1f}", f"{data['run_s']:.2f}",
            f"{data['per_run_s']:.4f}", _num(data.get("reference_per_run_s"), ".2f"),
            f"**{data['speedup_per_run']:.0f}x**" if data.get("speedup_per_run") else "",
            f"{data['us_per_sequential_update']:.1f}", _num(data.get("lockstep_factor"), ".2f"),
            _num(achieved, ".2f"),
            _num(achieved and peak_tflops and 100 * achieved / peak_tflops, ".1f"),
            _num(peak and peak / 2**30, ".2f"), f"{data['final_mse']:.5f}"])
        path = data.get("sweep_path")
        if path:  # the same runs through run_many, as the sweep calls it
            rows.append(_where(run) + [
                f"{data['runs']} x {data['steps']}", precision,
                f"{kernel}, through run_many, {path['scorings']} other scorings"
                + ("" if path["same_records"] else " (records differ)"),
                f"{path['compile_s']:.1f}", f"{path['run_s']:.2f}",
                f"{path['run_s'] / data['runs']:.4f}", "", "", "", "", "", "", "", ""])
    return _table(["device", "date", "runs x steps", "matmul precision", "training loop",
                   "compile s", "run s", "s per run", "reference s per run", "speed-up per run",
                   "us per update", "lock-step", "TFLOP/s", "% of peak", "peak GiB",
                   "final MSE"], rows)


def _dtype_label(dtype: str, precision: str) -> str:
    """float32 runs at the matmul precision (JAX's "default" allows TF32 on a GPU); bfloat16
    whatever it is."""
    return dtype + (f" (matmul {precision})" if dtype == "float32" else "")


def encoders(entries) -> list[str]:
    rows = []
    for run, data in entries:
        precision = data.get("matmul_precision") or "default"
        for r in data.get("cae", []):
            flops = f", {r['tflops_per_s']:.3g} TFLOP/s" if r.get("tflops_per_s") else ""
            dtype = _dtype_label(r.get("dtype", "float32"), precision)
            rows.append(_where(run) + [
                f"CAE, {r['params']:,} params, {r['image_size']}x{r['image_size']}, {dtype}",
                f"batch {r['batch']}", f"{r['steps_per_s']:.2f} steps/s{flops}",
                f"{r['compile_s']:.1f}"])
        for r in data.get("fit", []):
            rows.append(_where(run) + [
                f"CAE fit ({r['preset']} preset), {_dtype_label(r['dtype'], precision)}",
                f"{r['images']} images, {r['epochs']} epochs",
                f"{r['fit_s'] - r['compile_s']:.1f} s (BCE {r['bce']:.4f}, floor "
                f"{r['bce_floor']:.4f})", f"{r['compile_s']:.1f}"])
        v = data.get("vae")
        if v:
            rows.append(_where(run) + [
                f"VAE, {v['runs']} runs vmapped, {v['epochs']} epochs",
                f"{v['bootstrap']} points", f"{v['run_s']:.2f} s ({v['steps_per_s']:,.0f} "
                "steps/s over runs)", f"{v['compile_s']:.1f}"])
    return _table(["device", "date", "model", "data", "speed", "compile s"], rows)


def paper(entries) -> list[str]:
    stages = ("dataset", "fidelity", "cae", "regions", "explore", "statistics", "figures", "report")
    rows = []
    for run, data in entries:
        for kind in ("cold", "warm"):
            if f"{kind}_s" not in data:
                continue
            s = data.get(f"{kind}_stages_s", {})
            commit = (run.get("commit") or "?")[:7] + ("+" if run.get("commit_dirty") else "")
            wall = f"**{data[f'{kind}_s']:.0f}**"
            invocations = data.get(f"{kind}_invocations", 1)
            if invocations > 1:
                wall += f" ({invocations} invocations)"
            # MJX_SIM_EXPORTED=1 on a GPU: the engines loaded as exported programs, not traced
            cache = kind + (", exported engines" if run.get("mjx_sim_exported") == "1" else "")
            cache += "".join(f", {o}" for o in run.get("overrides") or ())  # --set
            speed = data.get(f"{kind}_host_probe")  # benchmarks.host_probe, before the sweep
            speed = (f"{speed['python_s']:.3f} / {speed['compile_s']:.2f}" if speed else "-")
            rows.append(_where(run) + [commit, data.get("preset") or "?", cache]
                        + [_num(s.get(k), ".1f", "-") for k in stages] + [wall, speed])
    return _table(["device", "date", "commit", "preset", "compilation cache",
                   *(f"{k} s" for k in stages), "wall s", "host probe s (Python / compile)"],
                  rows)


def _compile_and_run(seconds: float, compile_s: float | None,
                     compile_wall_s: float | None) -> dict:
    out = {"compile_s": compile_s}
    if compile_wall_s is not None:
        return out | {"compile_wall_s": compile_wall_s, "run_s": seconds - compile_wall_s}
    return out | {"run_s": seconds - (compile_s or 0.0)
                  if (compile_s or 0.0) <= seconds else None}


def paper_suite(runs: list[dict]) -> dict:
    """The newest paper-suite measurement of each device: {"devices": [{device, date, commit,
    preset, run_dir, cold_s, warm_s, stages: {"cold"|"warm": {stage: {compile_s, run_s}}}}]},
    newest first; of the preset as it is (runs with --set overrides, or with MJX_SIM_EXPORTED
    set, are left out) and with both sweeps (cold-only runs are left out). compile_s sums
    every program's compile seconds (programs compiled at once in several threads each
    count); run_s is a stage's wall seconds less those during which
    something compiled (compile_wall_s, recorded since 2026-12-24), or, for older runs, less
    compile_s where that is smaller (else None: the split is not known)."""
    out, seen = [], set()
    for run in runs:  # newest first
        for labelled, data in run["data"].get("paper", []):
            device = device_label(run, data.get("device") or run.get("device"))
            if (device in seen or "cold_s" not in data or "warm_s" not in data
                    or labelled.get("overrides") or run.get("mjx_sim_exported")):
                continue
            seen.add(device)
            stages = {}
            for kind in ("cold", "warm"):
                total = data.get(f"{kind}_stages_s")
                if total is None:
                    continue
                compile_s = data.get(f"{kind}_compile_s") or {}
                wall = data.get(f"{kind}_compile_wall_s") or {}
                stages[kind] = {k: _compile_and_run(v, compile_s.get(k), wall.get(k))
                                for k, v in total.items()}
            out.append({"device": device, "date": run["date"], "commit": run.get("commit"),
                        "preset": data.get("preset"),
                        "run_dir": os.path.relpath(run["dir"], ROOT),
                        "cold_s": data.get("cold_s"), "warm_s": data.get("warm_s"),
                        "stages": stages})
    return {"devices": out}


def determinism(entries) -> list[str]:
    rows = []
    for run, data in entries:
        differ = data.get("differ", {})
        rel = max((d.get("max_rel") or 0.0 for d in differ.values()), default=0.0)
        rows.append(_where(run) + [
            run.get("preset", "?"), f"{data['arrays']}",
            "yes" if data["identical"] else "no", f"{len(differ)}",
            _num(rel if differ else None, ".1e", "-")])
    return _table(["device", "date", "preset", "arrays", "bit-identical", "arrays differing",
                   "largest relative difference"], rows)


def multi_device(entries) -> list[str]:
    rows = []
    for run, data in entries:
        for e in data.get("table", []):
            if "run_s" not in e:
                continue
            rows.append(_where(run) + [
                f"{data['runs']} x {data['steps']}, pool {data['pool']:,}", e["variant"],
                f"{e['devices']}", f"{e['run_s']:.2f}", f"{e['compile_s']:.1f}",
                _num(e.get("speedup"), ".2f"), _num(e.get("efficiency"), ".2f"),
                _num(e.get("region_choices_equal"), ".3f", "-"),
                _num(e.get("mse_max_rel_diff"), ".1e", "-"),
                _num(e.get("mjx_speedup"), ".2f", "-")])
    return _table(["device", "date", "scan", "threading", "devices", "run s", "compile s",
                   "speed-up", "efficiency", "same regions", "max rel. MSE diff.",
                   "MJX speed-up"], rows)


def update_cost(entries) -> list[str]:
    rows = []
    for run, data in entries:
        for r in data.get("rows", []):
            if "us_per_update" not in r:
                continue
            rows.append(_where(run) + [
                r["variant"], f"{r['runs']}", data.get("matmul_precision") or "default",
                f"{r['us_per_update']:.1f}", f"{r['compile_s']:.1f}",
                _num(r.get("state_gb_per_s"), ",.0f"), _num(r.get("max_abs_diff"), ".1e", "-")])
    return _table(["device", "date", "variant", "runs", "matmul precision", "us per update",
                   "compile s", "state traffic GB/s", "max |param diff| vs XLA loop"], rows)


def rollout_trace(entries) -> list[str]:
    """Per object type and variant: the median trace + lower seconds over the reps after the
    first (which pays JAX's first-use costs; all reps where there is one), StableHLO lines,
    and whether the variants' results were the same bit for bit."""
    import statistics

    rows = []
    for run, data in entries:
        by = {}
        for r in data.get("rows", []):
            by.setdefault((r["object"], r["variant"]), []).append(r)
        for (obj, variant), rs in by.items():
            later = [r["trace_lower_s"] for r in rs if r["rep"] > 0] or \
                [r["trace_lower_s"] for r in rs]
            shas = {r2["result_sha256"] for (o2, _), rs2 in by.items() if o2 == obj
                    for r2 in rs2 if "result_sha256" in r2}
            rows.append(_where(run) + [
                obj, variant, f"{data.get('batch', '')}", f"{len(later)}",
                f"{statistics.median(later):.2f}", f"{rs[0]['stablehlo_lines']:,}",
                "" if not shas else ("yes" if len(shas) == 1 else "no")])
    return _table(["device", "date", "object", "carry", "batch", "reps", "trace + lower s",
                   "StableHLO lines", "same results"], rows)


def routing(entries) -> list[str]:
    rows = []
    for run, data in entries:
        rows.append(_where(run) + [
            f"{data['runs']} x {data['test_rows'] // data['runs']:,} of {data['pool']:,}",
            data["inputs"], f"{data['sklearn_s']:.1f}", f"{data['jax_s']:.2f}",
            f"{data['jax_first_s']:.1f}", f"{data['labels_differing']}",
            f"{data['raw_labels_differing']}", f"{data['quantised_vs_raw_differing']}"])
    return _table(["device", "date", "runs x test rows of pool", "inputs", "scikit-learn s",
                   "JAX s", "JAX first call s", "labels differing", "raw inputs: differing",
                   "quantised vs raw"], rows)


def statistics(entries) -> list[str]:
    rows = []
    for run, data in entries:
        rows.append(_where(run) + [
            f"{data['methods']} x {data['runs']} x {data['steps']}",
            f"{data['games_howell_steps']}", f"{data['vectorised_s']:.2f}",
            f"{data['reference_s']:.1f}", f"**{data['speedup']:.0f}x**",
            f"{data['max_abs_p_difference']:.1e}", "yes" if data["same_stars"] else "**no**"])
    return _table(["device", "date", "methods x runs x steps", "Games-Howell steps",
                   "vectorised s", "per-value s (scipy, pingouin)", "speed-up",
                   "largest p difference", "same stars"], rows)


def solver_profile(entries) -> list[str]:
    rows = []
    for run, data in entries:
        for b in data.get("batches", []):
            top = (b.get("top_ops") or [{}])[0]
            rows.append(_where(run) + [
                data["type"], f"{b['batch']:,}", b.get("hessian", "mjx"),
                f"{b['step_s'] * 1e3:.2f}",
                f"{b['us_per_row']:.2f}", str(b["batch_niter"]),
                f"{b['kinematics_collision_s'] * 1e3:.2f}",
                f"{top['name'][:60]} ({top['ms']:.2f} ms)" if top else ""])
    return _table(["device", "date", "object", "batch", "Hessian", "step ms", "us a row",
                   "batch iterations", "kinematics + collision ms", "top op"], rows)


def live(entries) -> list[str]:
    rows = []
    for run, data in entries:
        loops = data.get("loops") or ([data["loop"]] if data.get("loop") else [])
        for r in data.get("rows", []):
            a = r.get("agreement", {})
            rows.append(_where(run) + [
                r["type"], f"{r['batch']:,}", f"{r['sized_per_s']:,.0f}",
                f"{r['grid_per_s']:,.0f}", f"{r['sized_over_grid']:.2f}",
                f"{r['sized_compile_s']:.1f}", _num(a.get("same_lifted"), ".3f"),
                _num(a.get("c_vs_grid_same_lifted"), ".3f")])
        for loop in loops:
            rate = loop.get("rate_per_s")
            objects = f", {loop['objects']} objects a round" if loop.get("objects") else ""
            if loop.get("object_levels"):
                objects += f", {loop['object_levels']:,} object levels"
            partial = loop.get("partial")
            stopped = (f", stopped at step {partial['steps_done']}/{partial['steps']}"
                       if partial else "")
            rows.append(_where(run) + [
                f"in the loop ({loop.get('engine', '?')}, {loop.get('loop', 'host')}"
                f"{objects}{stopped})",
                f"{loop['simulated']:,}", _num(rate, ",.0f"), "",
                _num(loop.get("over_grid"), ".2f", ""), "", "", ""])
    return _table(["device", "date", "object", "batch", "sized MJX /s", "grid MJX /s",
                   "sized / grid", "compile s", "same lifted (sized vs grid)",
                   "same lifted (C vs grid)"], rows)


RENDERERS = {"sim": sim, "live": live, "dataset": dataset, "scan": scan, "encoders": encoders,
             "paper": paper, "determinism": determinism, "multi-device": multi_device,
             "scan-variants": scan, "scan-sizes": scan, "scan-eval": scan, "scan-path": scan,
             "sim-graphs": sim,
             "sim-hessian": sim, "sim-batch": sim,
             "solver-profile": solver_profile, "update-cost": update_cost,
             "determinism-det": determinism, "routing": routing, "statistics": statistics,
             "rollout-trace": rollout_trace, "c-tick": c_tick}
# suites whose tables also read another suite's JSON (a sim run with --dataset-out)
_ALSO = {"dataset": ("sim",)}


def load_runs(run_dirs: list[str]) -> list[dict]:
    """Each run directory's run.json with its JSONs by suite, newest first."""
    if not run_dirs:
        run_dirs = sorted(os.path.dirname(p) for p in glob.glob(os.path.join(ROOT,
                                                                             DEFAULT_GLOB)))
    runs = []
    for d in run_dirs:
        path = os.path.join(d, "run.json")
        try:
            with open(path) as f:
                run = json.load(f)
        except (OSError, ValueError) as e:
            raise RenderError(f"{path}: {e}") from None
        run = dict(run, dir=d, date=(run.get("started") or "?")[:10])
        run["data"] = {}
        for name, entry in run.get("suites", {}).items():
            for fn in entry.get("json", []):
                try:
                    with open(os.path.join(d, fn)) as f:
                        data = json.load(f)
                except (OSError, ValueError) as e:
                    raise RenderError(f"{os.path.join(d, fn)}: {e}") from None
                stem = os.path.splitext(fn)[0]
                prefix = _variant_prefix(stem)
                variant = stem[len(prefix):] if prefix else None
                run["data"].setdefault(name, []).append(
                    (dict(run, **entry.get("labels", {}), variant=variant or None), data))
        runs.append(run)
    return sorted(runs, key=lambda r: r.get("started") or "", reverse=True)


def tables(runs: list[dict]) -> dict[str, list[str]]:
    out = {}
    for name, fn in RENDERERS.items():
        entries = [e for r in runs for n in (name, *_ALSO.get(name, ())) for e in
                   r["data"].get(n, [])]
        if name == "dataset":
            entries = [e for e in entries if e[1].get("dataset")]
        if entries:
            out[name] = fn(entries)
    return out


def update_doc(run_dirs: list[str], doc: str, check: bool = False,
               summary: str | None = None) -> int:
    """Fill doc's tables from the run directories (default: every stored run) and, with
    summary (a path), write the paper suite's newest measurement per device there as JSON;
    check: only say whether both are up to date (exit 1 if not)."""
    try:
        with open(doc) as f:
            text = f.read()
    except OSError as e:
        raise RenderError(f"{doc}: {e.strerror}") from None
    runs = load_runs(run_dirs)
    generated = tables(runs)
    shown = set()

    def fill(m):
        name = m.group(2)
        shown.add(name)
        body = generated.get(name, ["(no measurements)"])
        return m.group(1) + "\n".join(body) + "\n" + m.group(4)

    new = _MARK.sub(fill, text)
    for name in sorted(set(generated) - shown):
        print(f"note: {doc} has no marker for suite {name!r}")
    suite_text = json.dumps(paper_suite(runs), indent=1) + "\n" if summary else None
    if check:
        stale = [doc] if new != text else []
        if summary:
            try:
                with open(summary) as f:
                    stale += [summary] if f.read() != suite_text else []
            except OSError:
                stale.append(summary)
        if stale:
            print(f"{', '.join(stale)} out of date: run python -m benchmarks report")
            return 1
        print(f"{doc} is up to date")
        return 0
    if new != text:
        files.write_text(doc, new)
    if summary:
        files.write_text(summary, suite_text)
    print(f"{doc}: {len(shown)} tables from {len(runs)} run directories")
    return 0
