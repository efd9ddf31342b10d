"""The benchmark suites: what each measures and the command it runs, at two sizes.

"gpu" sizes are the paper's (200 runs x 400 steps, the whole 46,656-interaction grid, the paper
CAE); "cpu" sizes finish in minutes on a 2-core CPU and exercise the same code. Each suite is
one or more commands run from the repository root, each in its own process; a suite's JSON is
named after it in the run directory.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable

PY = sys.executable
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


@dataclasses.dataclass(frozen=True)
class Suite:
    """name: the CLI name and the JSON's stem; what: one line for `list` and the docs;
    commands(size, run_dir, ctx): the commands to run in turn, each an argv list or (argv, extra
    environment); experimental: left out of `all`; needs_devices: the fewest accelerators it
    needs at the gpu size (skipped with a line otherwise; the cpu size uses host devices);
    resumable: its commands pick up where a killed run of theirs stopped (sweeps do), so a run
    stopped by the time limit or a failure continues on the next invocation instead of
    starting over."""

    name: str
    what: str
    commands: Callable[[str, str, dict], list[list[str]]]
    experimental: bool = False
    needs_devices: int = 0
    takes_overrides: bool = False
    resumable: bool = False
    labels: Callable[[str], dict] = lambda size: {}  # shown in the tables, e.g. the preset


def _script(name: str, *args) -> list[str]:
    return [PY, os.path.join("benchmarks", name), *map(str, args)]


def _json(run_dir: str, name: str) -> str:
    return os.path.join(run_dir, f"{name}.json")


def _suite_grid(run_dir: str) -> str:
    """Where the dataset suite writes its grid."""
    return os.path.join(run_dir, "dataset.npz")


def _grid(run_dir: str, ctx, suite_grid: bool = True) -> str | None:
    """The runner's --dataset, else (suite_grid) the dataset suite's grid when it ran first in
    this run directory, else None."""
    grid = _suite_grid(run_dir)
    return ctx.get("dataset") or (grid if suite_grid and os.path.isfile(grid) else None)


def _sets(ctx) -> list[str]:
    """The runner's --set assignments as experiments.sweep arguments."""
    return [a for assignment in ctx.get("overrides") or () for a in ("--set", assignment)]


def _sim(size, run_dir, ctx):
    out = _json(run_dir, "sim")
    if size == "gpu":
        return [_script("sim_throughput.py", "--out", out, "--physics", "v1", "v3",
                        "--batches", 4096, 16384, "--c-interactions", 1024,
                        "--contacts", "both")]
    return [_script("sim_throughput.py", "--out", out, "--physics", "v1", "v3", "--types",
                    "sphere", "--batches", 8, "--c-interactions", 64)]


# XLA's command buffers (CUDA graphs) with while loops and conditionals in them: a rollout's
# steps and MJX's solver iterations then run as graph nodes instead of one launch per kernel
GRAPHS_WHILE = ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,"
                "CONDITIONAL")
# XLA's GPU autotuning (of each matmul's kernel) off: the scan's compile without it, and what
# the kernels it would have picked save at run time
NO_AUTOTUNE = "--xla_gpu_autotune_level=0"
# the live loop's simulator calls: a chunk at 8 and at 40 runs per method (default_sim_chunk)
SIM_GRAPHS_BATCHES = (216, 1072)


def _sim_graphs(size, run_dir, ctx):
    """MJX at the live loop's small batches, each variant in its own process: XLA's default
    command buffers, and with while loops and conditionals in them (GRAPHS_WHILE)."""
    sizes = (["--types", "cup", "sphere", "--batches", *SIM_GRAPHS_BATCHES,
              "--c-interactions", 32] if size == "gpu"
             else ["--types", "sphere", "--batches", 8, "--c-interactions", 8])
    return [(_script("sim_throughput.py", "--physics", "v3", *sizes, "--no-depth-rate",
                     "--out", _json(run_dir, f"sim_graphs_{name}")), env)
            for name, env in (("default", {}), ("while", {"XLA_FLAGS": GRAPHS_WHILE}))]


def _sim_hessian(size, run_dir, ctx):
    """MJX cups and spheres with the elliptic cones' Newton Hessian by blocks and MJX's dense
    assembly side by side, at the live loop's chunk at 40 runs per method and (cups) the
    dataset's batch."""
    runs = ([("cup", [SIM_GRAPHS_BATCHES[-1], 15552]), ("sphere", [SIM_GRAPHS_BATCHES[-1]])]
            if size == "gpu" else [("cup", [8])])
    return [_script("sim_throughput.py", "--physics", "v3", "--types", kind, "--batches",
                    *batches, "--c-interactions", 32 if size == "gpu" else 4, "--hessian",
                    "both", "--no-depth-rate", "--out", _json(run_dir, f"sim_hessian_{kind}"))
            for kind, batches in runs]


SIM_BATCH_CUPS = (4096, 15552)  # rows a call: a quarter of the dataset's cup call, and all of it


def _sim_batch(size, run_dir, ctx):
    """MJX v3 cups with the default Newton Hessian (by blocks) at SIM_BATCH_CUPS rows a call:
    whether the dataset's cups (one call of 15,552) would simulate faster in smaller calls."""
    batches = SIM_BATCH_CUPS if size == "gpu" else (8, 16)
    return [_script("sim_throughput.py", "--physics", "v3", "--types", "cup", "--batches",
                    *batches, "--c-interactions", 32 if size == "gpu" else 4, "--hessian",
                    "blocks", "--no-depth-rate", "--out", _json(run_dir, "sim_batch"))]


def _solver_profile(size, run_dir, ctx):
    """One vmapped MJX step on recorded states at several batch sizes (cups, then spheres),
    each with a profiler trace and its top ops: why a small batch of cups costs more a row."""
    if size == "gpu":
        runs = [("cup", 24, [216, 1072, 4096, 15552]), ("sphere", 12, [216, 1072, 15552])]
    else:
        runs = [("sphere", 2, [8, 16])]
    script = os.path.join("experimental", "solver_profile.py")
    return [_script(script, "--type", kind, "--interactions", n, "--every", 3 if size == "gpu"
                    else 20, "--batches", *batches, "--trace",
                    os.path.join(run_dir, "traces", kind),
                    "--out", _json(run_dir, f"solver_profile_{kind}"))
            for kind, n, batches in runs]


def _dataset(size, run_dir, ctx):
    preset = "paper" if size == "gpu" else "smoke"
    return [_script("sim_throughput.py", "--out", _json(run_dir, "dataset"), "--physics", "v3",
                    "--c-interactions", 256 if size == "gpu" else 8, "--dataset-preset", preset,
                    "--dataset-out", _suite_grid(run_dir))]


def _scan(size, run_dir, ctx):
    sizes = (["--runs", 200, "--steps", 400] if size == "gpu"
             else ["--runs", 8, "--steps", 50, "--pool", 4096])
    return [_script("exploration_scan.py", *sizes, "--reference-runs", 1,
                    "--out", _json(run_dir, "scan"))]


def _encoders(size, run_dir, ctx):
    """Steps/s in each CAE dtype; with a dataset (the runner's --dataset, else the dataset
    suite's grid when it ran first) also the whole fit_cae in each dtype on its images: the
    paper preset's CAE on a GPU, the smoke preset's on a CPU."""
    args = (["--cae-steps", 20] if size == "gpu"
            else ["--skip-paper-cae", "--cae-steps", 3, "--vae-runs", 8, "--vae-epochs", 20])
    data = _grid(run_dir, ctx)
    if data:
        args += ["--fit", data, "--fit-preset", "paper" if size == "gpu" else "smoke"]
    return [_script("encoder_training.py", *args, "--out", _json(run_dir, "encoders"))]


LIVE_GPU_STEPS = 10  # the live suite's steps on a GPU: the paper's batch, a fortieth of its steps
LIVE_GPU_SCAN_STEPS = 5  # steps per compiled scan there: progress (and its rate) after each
# the second scan: every candidate's object drawn anywhere in its range, rendered and encoded
# in the loop (the paper preset's draws them on object levels, encoded before it)
LIVE_RENDERED = "live.object_levels=0"


def _live(size, run_dir, ctx):
    """The live experiment alone through the sweep (its phases land in timings.json), then the
    candidate simulator against the dataset's engine, reading those phases. On a GPU the
    paper preset's live experiment at its own 40 runs per method (the step's batch: 5 x 40 runs
    x 16 candidates) for LIVE_GPU_STEPS steps in scans of LIVE_GPU_SCAN_STEPS, on the compiled
    loop, again with every proposal's object rendered and encoded in the loop (LIVE_RENDERED:
    what that costs a step; unless the runner's --set gives live.object_levels), then on the
    host loop, all in
    one sweep directory (dataset, CAE, regions and the pool runs made once); on a CPU the tiny
    preset's, host loop. The runner's --dataset (else the dataset suite's grid when it ran
    first at this size, else the paper suite's cold sweep's grid) is read instead of simulating,
    and its --cae-from sweep's CAE (else, on a GPU, the paper suite's cold sweep's: the same
    preset's CAE of the same images) is reused instead of training one (the live experiment's
    time does not include the CAE). On a GPU each loop's rate is written to live.json before
    the next loop runs, and a loop the time limit stops leaves its rate so far in its sweep's
    timings.json (`live_progress`)."""
    sweep = os.path.join(run_dir, "live_sweep")
    # on a CPU the suite runs the tiny preset, whose grid the dataset suite's (smoke) is not
    dataset = _grid(run_dir, ctx, suite_grid=size == "gpu")
    cae_from = ctx.get("cae_from")
    if size == "gpu":
        cold = os.path.join(run_dir, PAPER_SWEEPS[0])
        cold_grid = os.path.join(cold, "dataset", "dataset.npz")
        dataset = dataset or (cold_grid if os.path.isfile(cold_grid) else None)
        # the sweep's record of a finished CAE stage, what --cae-from asks for
        if not cae_from and os.path.isfile(os.path.join(cold, "cae.stage.json")):
            cae_from = cold
    data = ["--dataset", dataset] if dataset else []
    if cae_from:
        data += ["--cae-from", cae_from]
    if size != "gpu":
        return [[PY, "-m", "experiments.sweep", "--preset", "tiny", "--only", "live", *data,
                 *_sets(ctx), "--until", "explore", "--no-progress", "--out", sweep],
                _script("live_throughput.py", "--types", "sphere", "--batch", 8, "--repeats", 1,
                        "--agreement", 8, "--c-interactions", 8, "--sweep-timings",
                        os.path.join(sweep, "timings.json"), "--out", _json(run_dir, "live"))]
    # the preset's adaptive-regions variant refits every 50 steps: it must refit within 10
    steps = ["--set", f"explore.refit_period={max(LIVE_GPU_STEPS // 8, 2)}",
             "--set", f"explore.steps={LIVE_GPU_STEPS}", "--live-scan-steps",
             str(LIVE_GPU_SCAN_STEPS), *_sets(ctx)]
    # the fidelity report's chaos index re-simulates rows in C MuJoCo: not the live loop's cost
    sweep_cmd = [PY, "-m", "experiments.sweep", "--preset", "paper", "--only", "live", *data,
                 *steps, "--fidelity-sample", "0", "--until", "explore", "--no-progress",
                 "--out", sweep]
    timings = os.path.join(sweep, "timings.json")

    def keep(name):  # a copy of the sweep's timings.json, which the next sweep rewrites
        return [PY, "-c", "import shutil, sys; shutil.copy(sys.argv[1], sys.argv[2])", timings,
                os.path.join(sweep, name)]

    out = _json(run_dir, "live")
    loops = [os.path.join(sweep, "timings_scan.json")]
    cmds = [sweep_cmd, keep("timings_scan.json"),
            _script("live_throughput.py", "--sweep-timings", *loops, "--out", out)]
    if not any(a.startswith("live.object_levels=") for a in ctx.get("overrides") or ()):
        loops.append(os.path.join(sweep, "timings_scan_rendered.json"))
        cmds += [[*sweep_cmd, "--set", LIVE_RENDERED], keep("timings_scan_rendered.json"),
                 _script("live_throughput.py", "--loops-only", "--sweep-timings", *loops,
                         "--out", out)]
    return cmds + [[*sweep_cmd, "--set", "live.loop=host"],
                   _script("live_throughput.py", "--loops-only", "--sweep-timings", *loops,
                           timings, "--out", out)]


PAPER_SWEEPS = ("paper_cold", "paper_warm")  # the paper suite's sweep directories


def paper_suite_experiments(size: str) -> list[str]:
    """The experiments the paper suite times: at the gpu size every experiment of the paper
    preset but `live` (40 runs x 400 steps x 16 interactions simulated in the loop, timed by the
    `live` suite for LIVE_GPU_STEPS steps instead); at the cpu size all of the smoke preset's."""
    from experiments import configs

    if size != "gpu":
        return [e.name for e in configs.get_preset("smoke").experiments]
    return [e.name for e in configs.get_preset("paper").experiments if e.name != "live"]


def _paper(size, run_dir, ctx):
    """Cold (empty output directory, empty compilation cache), then warm (a new output
    directory, the cache the cold run filled); the cold sweep alone with the runner's
    --cold-only."""
    preset = "paper" if size == "gpu" else "smoke"
    only = ["--only", ",".join(paper_suite_experiments(size))]
    cache = os.path.join(run_dir, "paper_compile_cache")
    sweeps = PAPER_SWEEPS[:1] if ctx.get("cold_only") else PAPER_SWEEPS
    dirs = [os.path.join(run_dir, d) for d in sweeps]
    clear = [PY, "-c", "import shutil, sys; [shutil.rmtree(d, ignore_errors=True) "
             "for d in sys.argv[1:]]", cache, *dirs]
    return [clear] + [[PY, "-m", "experiments.sweep", "--preset", preset, "--no-progress",
                       "--out", d, "--compile-cache", cache, *only, *_sets(ctx)]
                      for d in dirs]


def _determinism(size, run_dir, ctx, name="determinism"):
    preset = "smoke" if size == "gpu" else "tiny"
    dirs = [os.path.join(run_dir, f"{name}_{r}") for r in "ab"]
    return [[PY, "-m", "experiments.sweep", "--preset", preset, "--out", d, "--until",
             "explore", "--no-progress"] for d in dirs] + [
        [PY, "-m", "experiments.compare", *dirs, "--out", _json(run_dir, name)]]


def _determinism_det(size, run_dir, ctx):
    flags = "--xla_gpu_deterministic_ops=true"
    return [(argv, {"XLA_FLAGS": flags}) for argv in _determinism(size, run_dir, ctx,
                                                                   "determinism_det")]


def _multi_device(size, run_dir, ctx):
    out = _json(run_dir, "multi_device")
    if size == "gpu":
        return [_script("multi_device.py", "--platform", "gpu", "--devices", 1,
                        ctx["n_devices"], "--variants", "default", "--runs", 200, "--steps",
                        400, "--pool", 46656, "--mjx-batch", 15552, "--out", out)]
    return [_script("multi_device.py", "--devices", 1, 2, "--runs", 8, "--steps", 50,
                    "--pool", 2048, "--out", out)]


def _scan_variants(size, run_dir, ctx):
    """The scan with the fused training kernel and the XLA loop's levers, each beside its own
    sequential reference (one run), so each ratio is of one process."""
    # the XLA loop's levers first (the default's), then the fused kernel's
    variants = {
        "highest": [],
        "graphs_while": [],
        "unroll4": ["--minibatches-per-iteration", 4],
        "graphs_while_unroll4": ["--minibatches-per-iteration", 4],
        "autotune0": [],
        "fused_tf32": ["--train-kernel", "fused", "--matmul-precision", "default"],
        "fused_tf32_c128": ["--train-kernel", "fused", "--fused-hidden-chunk", 128,
                            "--matmul-precision", "default"],
        "fused": ["--train-kernel", "fused"],
    }
    sizes = ["--runs", 200, "--steps", 400] if size == "gpu" else ["--runs", 4, "--steps", 20,
                                                                    "--pool", 2048]
    return [(_script("exploration_scan.py", *sizes, "--reference-runs", 1, *args, "--out",
                     _json(run_dir, f"scan_variants_{name}")),
             {"XLA_FLAGS": GRAPHS_WHILE} if name.startswith("graphs_while") else
             {"XLA_FLAGS": NO_AUTOTUNE} if name == "autotune0" else {})
            for name, args in variants.items() if size == "gpu" or "fused" not in name]


# runs per compiled call for the scan-sizes suite: a preset's `chunk` candidates
SCAN_SIZES = (96, 192, 384, 768)


def _scan_sizes(size, run_dir, ctx):
    """The scan at several runs per call (no reference): how a call's time grows with its
    runs, which sets the chunk that packs a preset's explorations best."""
    runs, steps = (SCAN_SIZES, 400) if size == "gpu" else ((4, 8), 20)
    pool = [] if size == "gpu" else ["--pool", 2048]
    return [_script("exploration_scan.py", "--runs", n, "--steps", steps, *pool,
                    "--reference-runs", 0, "--out", _json(run_dir, f"scan_sizes_{n}"))
            for n in runs]


# the scan's evaluation of the updated region's test rows: blocks over the sweep's width (a
# run's test count; the default), larger blocks, one pass over that width, one pass over the
# width of the largest region's rows (the labels')
SCAN_EVAL = {"blocks512": ["--eval-block", 512], "blocks2048": ["--eval-block", 2048],
             "one_pass": ["--eval-block", 0],
             "labels_width": ["--evaluation", "region-tight", "--eval-block", 0]}


def _scan_eval(size, run_dir, ctx):
    """The scan's evaluation forms side by side (no reference) on the paper-sized pool, where
    the widths differ (a small pool's are capped by its size): 200 and 768 runs a call on a
    GPU, 8 on a CPU."""
    runs, steps = ((200, 768), 400) if size == "gpu" else ((8,), 60)
    return [_script("exploration_scan.py", "--runs", n, "--steps", steps, "--repeats", 3,
                    "--reference-runs", 0, *args, "--out", _json(run_dir, f"scan_eval_{name}_{n}"))
            for n in runs for name, args in SCAN_EVAL.items()]


def _scan_path(size, run_dir, ctx):
    """The bare scan against the same runs through `run_many` as the sweep calls it (each
    run's own labels and test rows, results to the host), with no other scoring and with the
    one the paper preset's frozen-region batches carry: 200 runs x 400 steps on the
    paper-sized pool on a GPU (main's batch), 4 x 20 on a CPU."""
    sizes = ["--runs", 200, "--steps", 400] if size == "gpu" else ["--runs", 4, "--steps", 20,
                                                                    "--pool", 2048]
    return [_script("exploration_scan.py", *sizes, "--reference-runs", 0, "--sweep-path", e,
                    "--out", _json(run_dir, f"scan_path_{e}")) for e in (0, 1)]


def _routing(size, run_dir, ctx):
    """Both routing engines on the paper-sized pool (the runner's --dataset grid, else a
    synthetic one of its shape): 200 runs (5 methods x 40) on a GPU, 4 on a CPU."""
    data = ["--dataset", ctx["dataset"]] if ctx.get("dataset") else []
    return [_script("routing.py", "--runs", 200 if size == "gpu" else 4, *data,
                    "--out", _json(run_dir, "routing"))]


def _statistics(size, run_dir, ctx):
    """The per-step tests at the paper's size (5 methods x 40 runs x 400 steps) at both sizes:
    they run on the host's CPU either way."""
    return [_script("statistics_speed.py", "--out", _json(run_dir, "statistics"))]


def _host_contention(size, run_dir, ctx):
    return [_script(os.path.join("experimental", "host_contention.py"),
                    "--out", _json(run_dir, "host_contention"))]


def _rollout_trace(size, run_dir, ctx):
    return [_script(os.path.join("experimental", "rollout_trace.py"), "--reps", 3,
                    "--check-results", "--out", _json(run_dir, "rollout_trace"))]


def _c_tick(size, run_dir, ctx):
    return [_script(os.path.join("experimental", "c_tick.py"), "--interactions",
                    64 if size == "gpu" else 32, "--reps", 3, "--out", _json(run_dir, "c_tick"))]


def _update_cost(size, run_dir, ctx):
    runs = [200, 1, 25] if size == "gpu" else [4, 1]
    return [_script(os.path.join("experimental", "update_cost.py"), "--runs", *runs,
                    "--matmul-precision", "default", "--out", _json(run_dir, "update_cost"))]


SUITES = {s.name: s for s in (
    Suite("sim", "MJX rollouts (jit + vmap) against C MuJoCo on every core, physics v1 and v3",
          _sim),
    Suite("sim-graphs", "MJX at the live loop's small batches with XLA's default command "
          "buffers and with while loops in them (CUDA graphs; GPU tuning)", _sim_graphs,
          experimental=True),
    Suite("sim-hessian", "MJX cups and spheres with the elliptic cones' Newton Hessian by "
          "blocks against MJX's dense assembly, at the live loop's and the dataset's batches "
          "(GPU tuning)", _sim_hessian, experimental=True),
    Suite("sim-batch", "MJX v3 cups at a quarter of the dataset's cup call and at all of it "
          "(GPU tuning: the dataset's batch size)", _sim_batch, experimental=True),
    Suite("solver-profile", "one MJX step at several batch sizes on recorded cup and sphere "
          "states, with a profiler trace's top ops each (GPU tuning)", _solver_profile,
          experimental=True),
    Suite("dataset", "the paper grid (smoke grid on a CPU) simulated with MJX under v3: stage "
          "times, compile apart", _dataset),
    Suite("scan", "the IM loop as one vmapped scan against a sequential per-step reference",
          _scan),
    Suite("encoders", "CAE training steps/s at paper and narrow width in float32 and bfloat16, "
          "the whole CAE fit in each (time, BCE); the vmapped VAE fit", _encoders),
    Suite("live", "live exploration: candidates of any size on MJX against the dataset's "
          "engine, interactions/s inside the loop (paper preset; tiny on a CPU)", _live,
          takes_overrides=True, resumable=True,
          labels=lambda size: {"preset": "paper" if size == "gpu" else "tiny"}),
    Suite("routing", "routing test rows by their inputs: the scikit-learn k-d tree against "
          "the JAX brute force on the device, the same labels", _routing),
    Suite("statistics", "the per-step tests of a paper-sized comparison: vectorised "
          "studentized-range p-values against scipy's and pingouin's per value", _statistics),
    Suite("paper", "the paper preset (smoke on a CPU) from an empty directory, timed by stage "
          "(at paper size every experiment but live, which the live suite times)", _paper,
          takes_overrides=True, resumable=True),
    Suite("determinism", "the smoke preset (tiny on a CPU) twice, each in its own process, "
          "every array compared bit for bit", _determinism,
          labels=lambda size: {"preset": "smoke" if size == "gpu" else "tiny"}),
    Suite("determinism-det", "determinism with XLA's deterministic GPU ops "
          "(--xla_gpu_deterministic_ops=true)", _determinism_det, experimental=True,
          labels=lambda size: {"preset": "smoke" if size == "gpu" else "tiny"}),
    Suite("multi-device", "the exploration scan (and MJX rollouts on GPUs) on 1 and N devices "
          "of one host", _multi_device, needs_devices=2),
    Suite("scan-variants", "the scan with the fused Pallas training kernel and the XLA loop's "
          "levers (GPU tuning)", _scan_variants, experimental=True),
    Suite("scan-sizes", "the scan at several runs per compiled call: a call's time against "
          "its runs, for choosing a preset's chunk (GPU tuning)", _scan_sizes,
          experimental=True),
    Suite("scan-eval", "the scan's evaluation of a region's test rows: in blocks, in one pass, "
          "over the fixed width or the labels' (GPU tuning)", _scan_eval, experimental=True),
    Suite("scan-path", "the bare scan against the same runs through run_many as the sweep "
          "calls it, without and with the routed comparison's extra scoring (GPU tuning)",
          _scan_path, experimental=True),
    Suite("update-cost", "the local models' minibatch loop alone at several run counts (GPU "
          "tuning)", _update_cost, experimental=True),
    Suite("rollout-trace", "tracing and lowering each type's vmapped MJX engine with the "
          "per-interaction carry and without it, their results compared", _rollout_trace,
          experimental=True),
    Suite("c-tick", "the C engine's Python per control tick against the same law written with "
          "numpy and against its physics alone, CPU seconds of one core", _c_tick,
          experimental=True),
    Suite("host-contention", "the CAE's training (and the C engine's pool start) alone and "
          "beside a busy Python thread, as beside a sweep's tracing", _host_contention,
          experimental=True),
)}
MAIN = tuple(n for n, s in SUITES.items() if not s.experimental)
