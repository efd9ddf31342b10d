"""`python -m benchmarks`: run suites into a run directory, list them, render the docs' tables."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import signal
import subprocess
import sys
import time

from benchmarks import host_probe, render
from benchmarks.suites import MAIN, PAPER_SWEEPS, ROOT, SUITES
from mjx_sim import files

RUN_FILE = "run.json"
# the device probe runs in its own process: importing jax here would take the GPU's memory
_PROBE = """
import json, os, platform
import jax
d = jax.devices()
model = platform.processor() or None
try:
    with open("/proc/cpuinfo") as f:
        model = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), model)
except OSError:
    pass
usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
# OpenMP's thread-binding variables: a runtime loaded under them pins its loading thread
omp = {k: v for k, v in sorted(os.environ.items())
       if k.startswith(("OMP_", "GOMP_", "KMP_")) or k == "OPENBLAS_NUM_THREADS"}
print(json.dumps({"platform": d[0].platform, "device": d[0].device_kind, "n_devices": len(d),
                  "cpu_count": os.cpu_count(), "cpus_usable": usable, "omp_env": omp or None,
                  "cpu_model": model, "host": platform.node(),
                  "jax": jax.__version__, "python": platform.python_version()}))
"""


class RunError(ValueError):
    """Bad arguments: one line, exit 2, nothing written."""


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _git(*args: str) -> str | None:
    """git's output in this checkout, stripped; None where git or the checkout is missing."""
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _commit() -> str | None:
    return _git("rev-parse", "HEAD") or None


def _dirty() -> bool | None:
    """Whether tracked files differ from the commit (the code that ran is then not HEAD's)."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return None if status is None else bool(status)


def probe() -> dict:
    r = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise RunError(f"cannot start jax: {r.stderr.strip().splitlines()[-1:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def selected(names: list[str]) -> list[str]:
    out = []
    for name in names:
        for n in (MAIN if name == "all" else [name]):
            if n not in SUITES:
                raise RunError(f"unknown suite {n!r}; choose from all, {', '.join(SUITES)}")
            if n not in out:
                out.append(n)
    return out


def _write(run_dir: str, record: dict) -> None:
    files.write_json(os.path.join(run_dir, RUN_FILE), record)


def _run_command(argv, env_extra, log_path, timeout) -> tuple[int | None, float]:
    """(exit status, None on timeout; seconds). The command runs in its own process group,
    killed whole at the timeout."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **env_extra)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, env.get("PYTHONPATH")) if p)
    t0 = time.perf_counter()
    with open(log_path, "a") as log:
        log.write(f"$ {' '.join(argv)}\n")
        log.flush()
        proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=max(timeout, 1))
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = None
    return rc, time.perf_counter() - t0


def _invocation_stages(timings: dict) -> list[dict]:
    """A timings.json's invocations, oldest first: a sweep stopped (time limit, failure) and
    run again has one record per invocation (the stopped one's stages up to its last finished
    stage)."""
    return [*timings.get("earlier", []), timings]


def _collect_paper(run_dir: str, entry: dict) -> None:
    """paper.json: the cold and the warm sweep's wall times (their commands' seconds, summed
    over the invocations of a sweep that was stopped and the runner resumed) and stage
    times (their timings.json, each stage's seconds summed over the invocations that computed
    it)."""
    report = {}
    sweeps = [c for c in entry["commands"] if "experiments.sweep" in c["argv"]]
    for name, cmd in zip(PAPER_SWEEPS, sweeps, strict=False):
        timings_path = os.path.join(run_dir, name, "timings.json")
        if cmd["rc"] != 0 or not os.path.exists(timings_path):
            continue
        with open(timings_path) as f:
            timings = json.load(f)
        with open(os.path.join(run_dir, name, "sweep.json")) as f:
            report["preset"] = json.load(f).get("preset")
        kind = name.removeprefix("paper_")
        seconds, compile_s, compile_wall, programs, slowest = {}, {}, {}, {}, {}
        phases, cache = {}, {}
        for record in _invocation_stages(timings):
            for k, v in record.get("stages", {}).items():
                if not v.get("reused"):
                    seconds[k] = seconds.get(k, 0.0) + v["seconds"]
                    compile_s[k] = compile_s.get(k, 0.0) + (v.get("compile_seconds") or 0.0)
                    if "compile_wall_seconds" in v:  # timings from before it lack it
                        compile_wall[k] = compile_wall.get(k, 0.0) + v["compile_wall_seconds"]
                    if "programs" in v:  # timings from before the count lack it
                        programs[k] = programs.get(k, 0) + v["programs"]
                    for phase, s in v.get("compile_phases_seconds", {}).items():
                        phases.setdefault(k, {})[phase] = phases.get(k, {}).get(phase, 0.0) + s
                    if "cache_hits" in v:  # timings from before the count lack it
                        hits, misses = cache.get(k, (0, 0))
                        cache[k] = (hits + v["cache_hits"], misses + v["cache_misses"])
                    for name, s in v.get("slowest_programs", []):
                        slowest.setdefault(k, {})[name] = slowest.get(k, {}).get(name, 0.0) + s
        report |= {"device": timings.get("device"), f"{kind}_s": cmd["seconds"],
                   f"{kind}_stages_s": seconds, f"{kind}_compile_s": compile_s,
                   f"{kind}_compile_wall_s": compile_wall,
                   f"{kind}_programs": programs,
                   # trace, lower and XLA compile (or cache read) seconds; cache reads, writes
                   f"{kind}_compile_phases_s": phases,
                   f"{kind}_cache_hits_misses": cache,
                   f"{kind}_slowest_programs": {  # each invocation's slowest, summed by name
                       k: sorted(v.items(), key=lambda kv: -kv[1])[:5]
                       for k, v in slowest.items()},
                   f"{kind}_invocations": len(cmd.get("invocations_s", [cmd["seconds"]])),
                   # the host's speed before the sweep (benchmarks.host_probe), where probed
                   f"{kind}_host_probe": cmd.get("host_probe"),
                   f"{kind}_dataset_stage_timings_s": timings.get("dataset_stage_timings_s")}
    if report:
        files.write_json(os.path.join(run_dir, "paper.json"), report)


def run(args) -> int:
    names = selected(args.suites)
    if args.time_limit is not None and args.time_limit <= 0:
        raise RunError(f"--time-limit must be > 0, got {args.time_limit:g}")
    dataset = getattr(args, "dataset", None)
    if dataset and not os.path.isfile(dataset):
        raise RunError(f"--dataset {dataset}: no such file")
    cae_from = getattr(args, "cae_from", None)
    from experiments.store import SweepDir

    if cae_from and not SweepDir(cae_from).recorded("cae"):
        raise RunError(f"--cae-from {cae_from}: no finished CAE stage there (cae.stage.json)")
    overrides = list(getattr(args, "set", None) or [])
    if overrides:
        from experiments import configs
        from experiments import overrides as overrides_mod

        try:  # checked on the paper preset, whose fields every preset shares
            overrides_mod.apply(configs.get_preset("paper"), overrides)
        except overrides_mod.OverrideError as e:
            raise RunError(str(e)) from None
        if not any(SUITES[n].takes_overrides for n in names):
            raise RunError("--set reaches only the sweeps of the suites "
                           + ", ".join(n for n, s in SUITES.items() if s.takes_overrides)
                           + f"; none of {', '.join(names)} runs one")
    info = probe()
    probing = not getattr(args, "no_host_probe", False)
    size = args.size if args.size != "auto" else ("cpu" if info["platform"] == "cpu" else "gpu")
    run_dir = os.path.abspath(args.out)
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, RUN_FILE)
    record = {"format": 1, "suites": {}}
    if os.path.exists(path):
        with open(path) as f:
            record = json.load(f)
        if record.get("size") not in (None, size) or record.get("device") not in (
                None, info["device"]):
            raise RunError(f"{args.out} holds a {record.get('size')}-size run on "
                           f"{record.get('device')}; choose another --out")
    record |= {"device": info["device"], "platform": info["platform"],
               "n_devices": info["n_devices"], "cpu_count": info["cpu_count"],
               "cpus_usable": info.get("cpus_usable"), "omp_env": info.get("omp_env"),
               "cpu_model": info.get("cpu_model"),
               "host": info["host"], "python": info["python"], "jax": info["jax"],
               "size": size, "commit": _commit(), "commit_dirty": _dirty(),
               # every command inherits them (a suite's own variants add theirs per command)
               "xla_flags": os.environ.get("XLA_FLAGS") or None,
               "mjx_sim_exported": os.environ.get("MJX_SIM_EXPORTED") or None,
               "updated": _now()}
    record.setdefault("started", _now())
    _write(run_dir, record)
    t0 = time.perf_counter()
    print(f"benchmarks on {info['device']} x{info['n_devices']} ({size} sizes) -> {args.out}")
    status = 0
    for name in names:
        suite = SUITES[name]
        prev = record["suites"].get(name, {})
        if prev.get("status") == "done" and not args.force:
            print(f"[{name}] done earlier ({prev['seconds']:.1f} s); --force runs it again")
            continue
        left = None if args.time_limit is None else args.time_limit - (time.perf_counter() - t0)
        entry = {"status": "running", "started": _now(), "commands": [], "seconds": 0.0,
                 "labels": suite.labels(size)
                 | ({"overrides": overrides} if overrides and suite.takes_overrides else {})
                 | ({"cold_only": True} if name == "paper"
                    and getattr(args, "cold_only", False) else {})}
        if size == "gpu" and info["n_devices"] < suite.needs_devices:
            entry |= {"status": "skipped", "reason": f"needs {suite.needs_devices} devices, "
                      f"this machine has {info['n_devices']}"}
        elif left is not None and left < 1:
            entry |= {"status": "skipped", "reason": f"time limit: {max(left, 0):.0f} s left"}
        if entry["status"] == "skipped":
            record["suites"][name] = entry
            _write(run_dir, record)
            print(f"[{name}] skipped: {entry['reason']}")
            continue
        log_path = os.path.join(run_dir, f"{name}.log")
        resume = (suite.resumable and not args.force
                  and prev.get("status") in ("timeout", "failed"))
        if not resume:
            open(log_path, "w").close()
        ctx = {"n_devices": info["n_devices"],
               "dataset": os.path.abspath(dataset) if dataset else None,
               "cae_from": os.path.abspath(cae_from) if cae_from else None,
               "overrides": overrides, "cold_only": getattr(args, "cold_only", False)}
        record["suites"][name] = entry
        # a resumable suite the time limit or a failure stopped goes on: its finished commands
        # are kept, the one stopped runs again (resuming its own work) and its seconds add to
        # the earlier invocations'
        earlier = prev.get("commands", []) if resume else []
        if earlier:
            entry["resumed"] = prev.get("resumed", 0) + 1
            print(f"[{name}] resuming the earlier run, stopped ({prev['status']})")
        for i, cmd in enumerate(suite.commands(size, run_dir, ctx)):
            argv, extra = cmd if isinstance(cmd, tuple) else (cmd, {})
            shown = [os.path.relpath(a, ROOT) if os.path.isabs(a) and a.startswith(ROOT)
                     else a for a in argv]
            before = earlier[i] if i < len(earlier) and earlier[i]["argv"] == shown else None
            if before is not None and before["rc"] == 0:
                entry["commands"].append(before)
                entry["seconds"] += before["seconds"]
                continue
            earlier = []  # past the first command to run again, nothing earlier matches
            # the host's speed just before the command (CPU timings of other hours compare
            # through it); not counted in the command's seconds
            speed = host_probe.probe() if probing else None
            left = (None if args.time_limit is None
                    else args.time_limit - (time.perf_counter() - t0))
            rc, seconds = _run_command(argv, extra, log_path, 1e9 if left is None else left)
            done = {"argv": shown, "env": extra, "rc": rc, "seconds": seconds}
            if speed is not None:
                done["host_probe"] = speed
            if before is not None:  # stopped earlier: its invocations' seconds, oldest first
                done["invocations_s"] = before.get("invocations_s", [before["seconds"]]) \
                    + [seconds]
                done["seconds"] = sum(done["invocations_s"])
            entry["commands"].append(done)
            entry["seconds"] += done["seconds"]
            if rc != 0:
                entry["status"] = "timeout" if rc is None else "failed"
                break
            _write(run_dir, record)
        else:
            entry["status"] = "done"
        if probing:
            entry["host_probe_after"] = host_probe.probe()
        if name == "paper":
            _collect_paper(run_dir, entry)
        entry["json"] = sorted(f for f in os.listdir(run_dir) if f.endswith(".json")
                               and f != RUN_FILE and render.suite_of(f) == name)
        entry["finished"] = _now()
        _write(run_dir, record)
        print(f"[{name}] {entry['status']} in {entry['seconds']:.1f} s"
              + ("" if entry["status"] == "done" else f" (log: {log_path})"))
        status = status or int(entry["status"] != "done")
    record["updated"] = _now()
    _write(run_dir, record)
    return status


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks",
                                description="Run the benchmark suites; render their tables.")
    sub = p.add_subparsers(dest="verb", required=True)
    sub.add_parser("list", help="the suites and what each measures")
    r = sub.add_parser("run", help="run suites into a run directory")
    r.add_argument("suites", nargs="+", metavar="SUITE", help="suite names, or all")
    r.add_argument("--out", required=True, help="run directory (created; resumed if present)")
    r.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="seconds for all suites together; a command past it is killed")
    r.add_argument("--size", choices=("auto", "cpu", "gpu"), default="auto",
                   help="paper sizes (gpu) or minutes on a CPU (cpu); auto: by jax's platform")
    r.add_argument("--force", action="store_true", help="run suites already done again")
    r.add_argument("--dataset", default=None, metavar="NPZ",
                   help="the live suite's sweeps read this dataset instead of simulating one")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="passed to the sweeps of the live and paper suites (experiments.sweep "
                        "--set), e.g. live.objects=8 (repeatable; recorded in the suite's labels)")
    r.add_argument("--cold-only", action="store_true",
                   help="the paper suite runs its cold sweep only (no warm one)")
    r.add_argument("--cae-from", default=None, metavar="SWEEP_DIR",
                   help="the live suite's sweeps reuse this sweep's CAE of the same images "
                        "(experiments.sweep --cae-from) instead of training one")
    r.add_argument("--no-host-probe", action="store_true",
                   help="skip the host speed probe (benchmarks.host_probe, about 3 s) before "
                        "each command and after each suite")
    rep = sub.add_parser("report", help="render docs/performance.md's tables from run dirs")
    rep.add_argument("runs", nargs="*", metavar="RUN_DIR",
                     help=f"run directories (default: {render.DEFAULT_GLOB})")
    rep.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    rep.add_argument("--summary", default=os.path.join(ROOT, render.PAPER_SUITE_JSON),
                     help="where the paper suite's newest measurement per device goes (JSON)")
    rep.add_argument("--no-summary", dest="summary", action="store_const", const=None,
                     help="leave the paper-suite JSON alone")
    rep.add_argument("--check", action="store_true",
                     help="exit 1 if the doc's tables or the JSON are not what the runs give")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.verb == "list":
            for name, suite in SUITES.items():
                print(f"{name:14s} {'(experimental) ' if suite.experimental else ''}"
                      f"{suite.what}")
            return 0
        if args.verb == "run":
            return run(args)
        return render.update_doc(args.runs, args.doc, check=args.check, summary=args.summary)
    except (RunError, render.RenderError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
