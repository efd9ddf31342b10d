"""Does the paper's conclusion depend on the simulator? The main comparison under each physics.

    python -m experiments.physics_study --preset paper --out DIR [--physics v3]
        [--variants v1,v2,v2_table_friction_1,v2_no_rolling,v3] [--variant-dataset v1=PATH ...]
        [--until dataset|explore]

DIR is the preset's sweep directory (its physics: --physics, default v3). Each other variant
runs in DIR/physics/<variant>/ as a sweep of the same preset with that physics, restricted to
the experiments `main` and `routed` (5 methods x 40 runs in the paper preset): dataset (or the
file given by --variant-dataset), fidelity report, CAE (copied from DIR: the depth images do
not depend on the physics), regions, exploration and statistics. The sweep's own variant is
read from (or computed in) DIR itself. Statistics a sweep directory already holds for the same
configs are read, not explored again: for its row DIR needs only its dataset (or --dataset),
its CAE and its statistics of main and routed. The table goes to
DIR/physics/physics_study.json and .md, with a figure of the final MSEs per world
(physics_study.png); the sweep's report.md shows both once the report is rebuilt.

With --runs N (a quicker look) every variant, the sweep's own included, runs in
DIR/physics/runs<N>/<variant>/ and the table goes to DIR/physics/runs<N>/: the sweep's own
results in DIR, with the preset's run counts, are left as they are.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from experiments import configs as cfg_mod
from experiments.physics_table import EXPERIMENTS, FIGURE, TABLE, markdown, table_row
from experiments.store import SweepError, write_json, write_text
from mjx_sim import compile_cache, xla_flags
from mjx_sim import physics as physics_mod

DEFAULT_VARIANTS = ("v1", "v2", "v2_table_friction_1", "v2_no_rolling", "v3")


def study_dir(out: str, runs: int | None) -> str:
    """Where the variants' sweeps and the table go: DIR/physics, or DIR/physics/runs<N>."""
    return os.path.join(out, "physics", *([f"runs{runs}"] if runs is not None else []))


def variant_dir(out: str, base_physics: str, physics: str, runs: int | None = None) -> str:
    if physics == base_physics and runs is None:
        return out
    return os.path.join(study_dir(out, runs), physics)


def variant_preset(preset: cfg_mod.SweepPreset, physics: str) -> cfg_mod.SweepPreset:
    """The preset with `physics` and only the experiments of this study."""
    missing = [n for n in EXPERIMENTS if n not in {e.name for e in preset.experiments}]
    if missing:
        raise SweepError(f"preset {preset.name!r} lacks the experiments {missing}")
    return dataclasses.replace(
        preset, dataset=dataclasses.replace(preset.dataset, physics=physics),
        experiments=tuple(e for e in preset.experiments if e.name in EXPERIMENTS))


def run_variant(preset, physics: str, out: str, base_physics: str, dataset_path=None,
                until: str = "report", progress: bool = True, log=print,
                fidelity_sample: int | None = None, runs: int | None = None) -> dict | None:
    """One variant's sweep; returns its row of the table (None when stopped before the
    statistics: `until="dataset"` after the dataset and its fidelity report, e.g. on a CPU
    before a GPU explores; `until="explore"` on a GPU machine). runs: the --runs the preset
    was given (None: the preset's own), which decides the variant's directory."""
    from experiments import report
    from experiments.sweep import Sweep

    sweep = Sweep(variant_preset(preset, physics),
                  variant_dir(out, base_physics, physics, runs),
                  progress=progress, log=lambda *a, **k: log(f"[{physics}]", *a, **k),
                  dataset_path=dataset_path, fidelity_sample=fidelity_sample,
                  cae_from=(out,))  # a Sweep sets its preset's matmul precision
    sweep.dir.claim(sweep.preset.name, sweep.preset.seed)
    sweep.dataset()
    world = sweep.fidelity()
    if until == "dataset":
        return None
    sweep.cae()
    stats = {}
    for e in sweep.preset.experiments:
        # statistics already here (e.g. the sweep's own, whose explorations' files were not
        # kept) are what the table needs: the variant is not explored again for them
        done = sweep.done_statistics(e)
        if done is not None:
            stats[e.name] = done
            continue
        results = sweep.explore(e)
        if until == "explore":
            continue
        stats[e.name] = sweep.statistics(e, results)
    sweep._write_timings()
    if until == "explore":
        return None
    return table_row(physics, sweep.dataset().metadata, world, stats,
                     report.claim_verdicts(stats))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.physics_study", description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="smoke", help="sweep preset (as experiments.sweep)")
    p.add_argument("--out", required=True, help="the preset's sweep directory")
    p.add_argument("--physics", default=None,
                   help="physics of the sweep in --out (default: the dataset default, "
                        f"{physics_mod.DEFAULT})")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                   help="physics variants to compare, comma separated")
    p.add_argument("--dataset", default=None,
                   help="dataset .npz of the sweep's own physics (as experiments.sweep)")
    p.add_argument("--variant-dataset", action="append", default=[], metavar="VARIANT=PATH",
                   help="use this dataset .npz for a variant instead of simulating it")
    p.add_argument("--until", default="report", choices=("dataset", "explore", "report"),
                   help="dataset: stop after each variant's dataset and fidelity report (e.g. "
                        "on a CPU, before a GPU explores); explore: stop after the exploration "
                        "(e.g. on a GPU machine)")
    p.add_argument("--runs", type=int, default=None, help="runs per method (quick looks)")
    p.add_argument("--fidelity-sample", type=int, default=None,
                   help="rows re-simulated for each fidelity report's chaos index (default: "
                        "the preset's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    compile_cache.add_arguments(p)
    return p


def parse(args) -> tuple[cfg_mod.SweepPreset, str, list[str], dict]:
    from mjx_sim import physics

    try:
        preset = cfg_mod.get_preset(args.preset)
    except KeyError as e:
        raise SweepError(e.args[0]) from None
    if args.runs is not None:
        if args.runs < 1:
            raise SweepError(f"--runs must be >= 1, got {args.runs}")
        preset = cfg_mod.with_runs(preset, args.runs)
    base = args.physics or preset.dataset.physics
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in [base, *variants]:
        if v not in physics.VARIANTS:
            raise SweepError(f"unknown physics {v!r}; choose from {', '.join(physics.VARIANTS)}")
    if len(set(variants)) != len(variants):
        raise SweepError(f"--variants repeats a variant: {args.variants}")
    paths = {base: args.dataset} if args.dataset else {}
    for item in args.variant_dataset:
        name, sep, path = item.partition("=")
        if not sep or name not in variants:
            raise SweepError(f"--variant-dataset {item!r}: expected VARIANT=PATH with VARIANT "
                             f"one of {', '.join(variants)}")
        if not os.path.isfile(path):
            raise SweepError(f"--variant-dataset {item!r}: no such file")
        paths[name] = path
    if args.fidelity_sample is not None and args.fidelity_sample < 0:
        raise SweepError(f"--fidelity-sample must be >= 0, got {args.fidelity_sample}")
    return preset, base, variants, paths


def main(argv=None) -> int:
    xla_flags.set_cpu_flags()  # MJX on a CPU: before jax's first computation
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    try:
        preset, base, variants, paths = parse(args)
        compile_cache.from_args(args)
        rows = []
        # the sweep's own variant first: the others copy its CAE
        for v in sorted(variants, key=lambda v: v != base):
            row = run_variant(preset, v, args.out, base, paths.get(v), args.until,
                              progress=not args.no_progress, fidelity_sample=args.fidelity_sample,
                              runs=args.runs)
            if row is not None:
                rows.append(row)
    except (SweepError, ValueError, KeyError, FileNotFoundError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {msg}", file=sys.stderr)
        return 2
    if args.until != "report":
        done = ("exploration" if args.until == "explore"
                else "datasets and fidelity reports")
        print(f"physics study: {done} done in {time.perf_counter() - t0:.1f} s; run again "
              f"without --until to go on and write the table")
        return 0
    runs = next(v.n_runs for e in preset.experiments if e.name == "main" for v in e.variants)
    table = {"preset": preset.name, "seed": preset.seed, "base_physics": base,
             "runs_per_method": runs, "rows": rows}
    folder = study_dir(args.out, args.runs)
    write_json(os.path.join(folder, os.path.basename(TABLE)), table)
    from experiments import figures

    figures.physics_worlds(table, os.path.join(folder, FIGURE))
    md = os.path.join(folder, "physics_study.md")
    write_text(md, "\n".join(["# The main comparison under each physics variant", ""]
                             + markdown(table)) + "\n")
    print("\n".join(markdown(table)[:len(rows) + 2]))
    print(f"physics study done in {time.perf_counter() - t0:.1f} s: {md}"
          + (" (the sweep's report.md shows it once rebuilt: run the sweep's command again)"
             if args.runs is None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
