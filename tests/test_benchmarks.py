"""The benchmark runner's bookkeeping and the docs' generated tables (no benchmark is timed)."""

import dataclasses
import json
import os
import sys

import pytest

from benchmarks import host_probe, render, runner, suites

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _fake_suite(name, code, **kw):
    """A suite whose one command runs `code` in Python with the run directory as argv[1]."""
    return suites.Suite(name, f"test suite {name}",
                        lambda size, run_dir, ctx: [[sys.executable, "-c", code, run_dir]], **kw)


WRITE = ("import json, sys, os; json.dump({'runs': 4, 'steps': 10, 'compile_s': 1.5, "
         "'run_s': 2.0, 'per_run_s': 0.5, 'reference_per_run_s': 60.5, 'speedup_per_run': 121.0,"
         " 'us_per_sequential_update': 64.2, 'lockstep_factor': 1.2, 'final_mse': 0.001},"
         " open(os.path.join(sys.argv[1], 'scan.json'), 'w'))")


@pytest.fixture()
def fake_suites(monkeypatch):
    table = {
        "scan": _fake_suite("scan", WRITE),
        "broken": _fake_suite("broken", "import sys; print('boom'); sys.exit(3)"),
        "slow": _fake_suite("slow", "import time; time.sleep(60)"),
        "pair": _fake_suite("pair", "pass", needs_devices=2),
    }
    monkeypatch.setattr(runner, "SUITES", table)
    monkeypatch.setattr(runner, "MAIN", ("scan",))
    monkeypatch.setattr(runner, "probe", lambda: {
        "platform": "cpu", "device": "cpu", "n_devices": 1, "cpu_count": 2, "host": "h",
        "jax": "0", "python": "3"})
    probes = iter(range(1, 1000))  # each probe a new figure, to tell them apart
    monkeypatch.setattr(runner.host_probe, "probe",
                        lambda: {"python_s": 0.1, "compile_s": float(next(probes))})
    return table


def test_run_records_each_suite_and_resumes(fake_suites, tmp_path, capsys):
    out = tmp_path / "run"
    assert runner.main(["run", "all", "broken", "--out", str(out)]) == 1
    rec = json.loads((out / "run.json").read_text())
    assert rec["device"] == "cpu" and rec["size"] == "cpu"
    assert rec["commit_dirty"] in (True, False)  # a git checkout here
    assert rec["suites"]["scan"]["status"] == "done"
    assert rec["suites"]["scan"]["json"] == ["scan.json"]
    assert rec["suites"]["broken"]["status"] == "failed"
    assert rec["suites"]["broken"]["commands"][0]["rc"] == 3
    assert "boom" in (out / "broken.log").read_text()
    # the host's speed probed before each command and after each suite, in that order
    scan, broken = rec["suites"]["scan"], rec["suites"]["broken"]
    assert [scan["commands"][0]["host_probe"]["compile_s"], scan["host_probe_after"]["compile_s"],
            broken["commands"][0]["host_probe"]["compile_s"],
            broken["host_probe_after"]["compile_s"]] == [1.0, 2.0, 3.0, 4.0]
    capsys.readouterr()
    # again: the suite done is not rerun, the failed one is
    assert runner.main(["run", "scan", "broken", "--out", str(out)]) == 1
    assert "done earlier" in capsys.readouterr().out


def test_time_limit_kills_a_command_and_skips_the_rest(fake_suites, tmp_path):
    out = tmp_path / "run"
    assert runner.main(["run", "slow", "scan", "--out", str(out), "--time-limit", "2"]) == 1
    rec = json.loads((out / "run.json").read_text())
    assert rec["suites"]["slow"]["status"] == "timeout"
    assert rec["suites"]["slow"]["seconds"] < 20
    assert rec["suites"]["scan"]["status"] == "skipped"


# the second command of the resumable suite: killed on its first invocation (sleeping past the
# time limit after saving its state), finishing on the next (as a sweep resumes its stages)
STEP = ("import os, sys, time; d = sys.argv[1]; s = os.path.join(d, 'state');\n"
        "if os.path.exists(s): sys.exit(0)\n"
        "open(s, 'w').close(); time.sleep(60)")
COUNT = ("import os, sys; p = os.path.join(sys.argv[1], 'count');"
         "n = int(open(p).read()) if os.path.exists(p) else 0; open(p, 'w').write(str(n + 1))")


@pytest.mark.parametrize("resumable", [True, False])
def test_a_resumable_suite_stopped_by_the_time_limit_goes_on_where_it_stopped(
        fake_suites, tmp_path, resumable):
    fake_suites["two"] = suites.Suite(
        "two", "counts, then is killed once", lambda size, run_dir, ctx: [
            [sys.executable, "-c", COUNT, run_dir], [sys.executable, "-c", STEP, run_dir]],
        resumable=resumable)
    out = tmp_path / "run"
    assert runner.main(["run", "two", "--out", str(out), "--time-limit", "3"]) == 1
    first = json.loads((out / "run.json").read_text())["suites"]["two"]
    assert first["status"] == "timeout" and [c["rc"] for c in first["commands"]] == [0, None]
    assert runner.main(["run", "two", "--out", str(out)]) == 0
    entry = json.loads((out / "run.json").read_text())["suites"]["two"]
    assert entry["status"] == "done"
    if not resumable:  # run again from its first command
        assert (out / "count").read_text() == "2" and "resumed" not in entry
        assert (out / "two.log").read_text().count("time.sleep(60)") == 1  # a new log
        return
    assert (out / "count").read_text() == "1"  # the finished command was kept, not rerun
    assert entry["resumed"] == 1 and entry["commands"][0] == first["commands"][0]
    killed = entry["commands"][1]
    assert killed["invocations_s"][0] == first["commands"][1]["seconds"] >= 2.5
    assert killed["seconds"] == pytest.approx(sum(killed["invocations_s"]))
    assert entry["seconds"] == pytest.approx(first["commands"][0]["seconds"] + killed["seconds"])
    assert (out / "two.log").read_text().count("time.sleep(60)") == 2  # both invocations
    # a failure resumes the same way: what finished is kept, the failed command runs again
    (out / "state").unlink()
    fake_suites["two"] = dataclasses.replace(fake_suites["two"], commands=lambda *a: [
        [sys.executable, "-c", COUNT, str(out)],
        [sys.executable, "-c", "import sys; sys.exit(4)"]])
    assert runner.main(["run", "two", "--out", str(out), "--force"]) == 1
    assert (out / "count").read_text() == "2"
    fake_suites["two"] = dataclasses.replace(fake_suites["two"], commands=lambda *a: [
        [sys.executable, "-c", COUNT, str(out)], [sys.executable, "-c", "pass"]])
    assert runner.main(["run", "two", "--out", str(out)]) == 0
    entry = json.loads((out / "run.json").read_text())["suites"]["two"]
    assert (out / "count").read_text() == "2" and entry["resumed"] == 1
    assert entry["commands"][1]["argv"][-1] == "pass" and "invocations_s" not in entry[
        "commands"][1]  # another command than the one that failed: run afresh


def test_the_paper_suites_stage_times_add_up_over_a_resumed_sweeps_invocations(tmp_path):
    """A cold sweep killed after its dataset stage and resumed: paper.json's cold stages hold
    the killed invocation's dataset and the second's CAE, the wall time both commands'."""
    cold = tmp_path / "paper_cold"
    cold.mkdir()
    (cold / "sweep.json").write_text(json.dumps({"preset": "paper"}))
    killed = {"device": "gpu", "complete": False, "stages": {
        "dataset": {"seconds": 150.0, "compile_seconds": 70.0, "reused": False}}}
    (cold / "timings.json").write_text(json.dumps({
        "device": "gpu", "complete": True, "earlier": [killed], "stages": {
            "dataset": {"seconds": 0.1, "compile_seconds": 0.0, "reused": True},
            "cae": {"seconds": 60.0, "compile_seconds": 20.0, "compile_wall_seconds": 18.0,
                    "programs": 12, "slowest_programs": [["train", 15.0], ["init", 2.0]],
                    "compile_phases_seconds": {"trace": 3.0, "lower": 1.0, "compile": 16.0},
                    "cache_hits": 4, "cache_misses": 8, "reused": False}}}))
    entry = {"commands": [{"argv": ["rm"], "rc": 0, "seconds": 0.1},
                          {"argv": ["python", "-m", "experiments.sweep"], "rc": 0,
                           "seconds": 230.0, "invocations_s": [160.0, 70.0],
                           "host_probe": {"python_s": 0.0789, "compile_s": 0.4444}}]}
    runner._collect_paper(str(tmp_path), entry)
    paper = json.loads((tmp_path / "paper.json").read_text())
    assert paper["cold_s"] == 230.0 and paper["cold_invocations"] == 2
    assert paper["cold_stages_s"] == {"dataset": 150.0, "cae": 60.0}
    assert paper["cold_compile_s"] == {"dataset": 70.0, "cae": 20.0}
    assert paper["cold_compile_wall_s"] == {"cae": 18.0}  # the killed one's predates it
    assert paper["cold_programs"] == {"cae": 12}  # the killed invocation's record predates it
    assert paper["cold_slowest_programs"] == {"cae": [["train", 15.0], ["init", 2.0]]}
    assert paper["cold_compile_phases_s"] == {"cae": {"trace": 3.0, "lower": 1.0, "compile": 16.0}}
    assert paper["cold_cache_hits_misses"] == {"cae": [4, 8]}
    row = render.paper([({"date": "2026-12-23", "device": "gpu", "commit": "abcdef123",
                          "commit_dirty": True}, paper)])[2]
    assert "**230** (2 invocations)" in row and "| abcdef1+ |" in row  # tree != commit
    assert "| cold |" in row
    assert paper["cold_host_probe"] == {"python_s": 0.0789, "compile_s": 0.4444}
    assert row.endswith("| 0.079 / 0.44 |")  # the probe before the sweep
    exported = render.paper([({"date": "2026-12-23", "device": "gpu", "commit": "abcdef123",
                               "mjx_sim_exported": "1"}, paper)])[2]
    assert "| cold, exported engines |" in exported
    chunked = render.paper([({"date": "2026-12-23", "device": "gpu", "commit": "abcdef123",
                              "overrides": ["chunk=384"]}, paper)])[2]
    assert "| cold, chunk=384 |" in chunked


def test_no_host_probe_leaves_the_probe_out(fake_suites, tmp_path):
    out = tmp_path / "run"
    assert runner.main(["run", "scan", "--out", str(out), "--no-host-probe"]) == 0
    scan = json.loads((out / "run.json").read_text())["suites"]["scan"]
    assert "host_probe" not in scan["commands"][0] and "host_probe_after" not in scan


def test_the_host_probe_times_python_and_a_compile_and_a_failed_one_says_so(monkeypatch,
                                                                             capsys):
    speed = host_probe.probe()  # a process of its own: about 3 s
    assert set(speed) == {"python_s", "compile_s"}
    # a Python loop of a million iterations and a compile take some ms, not minutes
    assert 1e-3 < speed["python_s"] < 60 and 1e-3 < speed["compile_s"] < 60
    monkeypatch.setattr(sys, "executable", "false")
    assert host_probe.probe() is None
    assert "warning: host probe failed" in capsys.readouterr().err


def test_suite_needing_devices_is_skipped_with_its_reason(fake_suites, tmp_path):
    out = tmp_path / "run"
    assert runner.main(["run", "pair", "--out", str(out), "--size", "gpu"]) == 0
    entry = json.loads((out / "run.json").read_text())["suites"]["pair"]
    assert entry["status"] == "skipped" and "needs 2 devices" in entry["reason"]


@pytest.mark.parametrize("args, message", [
    (["run", "nope", "--out", "X"], "unknown suite 'nope'"),
    (["run", "scan", "--out", "X", "--time-limit", "0"], "--time-limit must be > 0"),
    (["run", "scan", "--out", "X", "--dataset", "nowhere.npz"], "--dataset nowhere.npz: no such"),
    (["run", "scan", "--out", "X", "--cae-from", "/no/sweep"], "--cae-from /no/sweep: no "
     "finished CAE stage"),
    (["run", "scan", "--out", "X", "--set", "live.objects=-1"], "LiveConfig.objects must be"),
    (["run", "scan", "--out", "X", "--set", "nothing.here=1"], "unknown key 'nothing.here'"),
    (["run", "scan", "--out", "X", "--set", "live.objects=8"], "none of scan runs one"),
])
def test_bad_arguments_give_one_line_and_write_nothing(fake_suites, tmp_path, capsys, args,
                                                       message):
    args = [str(tmp_path / "X") if a == "X" else a for a in args]
    assert runner.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "X").exists()


def test_report_fills_the_markers_and_check_sees_stale_tables(fake_suites, tmp_path, capsys,
                                                              monkeypatch):
    out = tmp_path / "run"
    monkeypatch.setenv("MJX_SIM_EXPORTED", "1")  # what every command inherits is recorded
    assert runner.main(["run", "scan", "--out", str(out)]) == 0
    assert json.loads((out / "run.json").read_text())["mjx_sim_exported"] == "1"
    doc = tmp_path / "doc.md"
    doc.write_text("# x\n<!-- benchmarks: scan -->\nold\n<!-- /benchmarks: scan -->\ntail\n")
    summary = tmp_path / "paper_suite.json"
    report = ["report", str(out), "--doc", str(doc), "--summary", str(summary)]
    assert runner.main(report) == 0
    text = doc.read_text()
    assert "old" not in text and text.endswith("<!-- /benchmarks: scan -->\ntail\n")
    row = [line for line in text.splitlines() if line.startswith("| cpu |")]
    assert len(row) == 1 and "| 4 x 10 |" in row[0] and "**121x**" in row[0], text
    assert json.loads(summary.read_text()) == {"devices": []}  # no paper suite in this run
    assert runner.main(report + ["--check"]) == 0
    doc.write_text(text.replace("121x", "99x"))
    assert runner.main(report + ["--check"]) == 1
    doc.write_text(text)
    summary.write_text("{}")
    assert runner.main(report + ["--check"]) == 1


def test_the_paper_suite_summary_keeps_each_devices_newest_run_and_splits_compile(tmp_path):
    def run_dir(name, started, device, cold, warm=True, labels=None, **run):
        d = tmp_path / name
        d.mkdir()
        (d / "paper.json").write_text(json.dumps({
            "preset": "smoke", "device": device, "cold_s": cold,
            **({"warm_s": cold / 2} if warm else {}),
            "cold_stages_s": {"explore": 50.0, "cae": 7.0, "dataset": 100.0, "fidelity": 9.0},
            "cold_compile_s": {"explore": 36.0, "cae": 6.5, "dataset": 150.0, "fidelity": 1.0},
            "cold_compile_wall_s": {"fidelity": 0.5},
            "warm_stages_s": {"explore": 28.0}, "warm_compile_s": {"explore": 15.0}}))
        (d / "run.json").write_text(json.dumps({
            "device": device, "started": started, "commit": name, **run,
            "suites": {"paper": {"status": "done", "json": ["paper.json"],
                                 "labels": labels or {}}}}))
        return str(d)

    dirs = [run_dir("a", "2026-12-16T10:00:00Z", "cpu", 97.0),
            run_dir("b", "2026-12-17T10:00:00Z", "cpu", 90.0),
            run_dir("c", "2026-12-15T10:00:00Z", "NVIDIA H100", 300.0),
            # newer, but not the preset as it ships, or without the warm sweep: left out
            run_dir("e", "2026-12-17T11:00:00Z", "cpu", 50.0, labels={"overrides": ["chunk=4"]}),
            run_dir("f", "2026-12-17T12:00:00Z", "cpu", 51.0, warm=False,
                    labels={"cold_only": True}),
            run_dir("g", "2026-12-17T13:00:00Z", "cpu", 52.0, mjx_sim_exported="1")]
    devices = render.paper_suite(render.load_runs(dirs))["devices"]
    assert [(d["device"], d["commit"], d["cold_s"]) for d in devices] == [
        ("cpu", "b", 90.0), ("NVIDIA H100", "c", 300.0)]
    dirs = dirs[:3]
    assert devices[0]["stages"]["cold"]["explore"] == {"compile_s": 36.0, "run_s": 14.0}
    # three threads compiled at once: the summed compile seconds exceed the stage's wall
    # seconds, and without the wall-clock compile time the split is not known
    assert devices[0]["stages"]["cold"]["dataset"] == {"compile_s": 150.0, "run_s": None}
    assert devices[0]["stages"]["cold"]["fidelity"] == {
        "compile_s": 1.0, "compile_wall_s": 0.5, "run_s": 8.5}
    assert devices[0]["stages"]["warm"] == {"explore": {"compile_s": 15.0, "run_s": 13.0}}
    # a CPU run that names its model is another device than the CPUs that did not
    d = run_dir("d", "2026-12-18T10:00:00Z", "cpu", 160.0)
    run = json.loads((tmp_path / "d" / "run.json").read_text())
    (tmp_path / "d" / "run.json").write_text(json.dumps(
        dict(run, platform="cpu", cpu_model="AMD EPYC", cpu_count=2)))
    devices = render.paper_suite(render.load_runs(dirs + [d]))["devices"]
    assert [(x["device"], x["cold_s"]) for x in devices] == [
        ("cpu (AMD EPYC, 2 cores)", 160.0), ("cpu", 90.0), ("NVIDIA H100", 300.0)]
    assert render.paper(render.load_runs([d])[0]["data"]["paper"])[2].startswith(
        "| cpu (AMD EPYC, 2 cores) | 2026-12-18 | d | smoke | cold |")


def test_the_device_probe_names_the_cpu():
    info = runner.probe()
    assert info["platform"] == "cpu" and info["cpu_count"] >= 1
    if hasattr(os, "sched_getaffinity"):
        assert info["cpus_usable"] == len(os.sched_getaffinity(0))
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f
                          if line.startswith("model name")), None)
    except OSError:
        model = None
    if model is None:
        pytest.skip("no model name in /proc/cpuinfo here")
    assert info["cpu_model"] == model


def test_every_suite_builds_its_commands_at_both_sizes(tmp_path):
    ctx = {"n_devices": 2}
    for suite in suites.SUITES.values():
        for size in ("cpu", "gpu"):
            commands = suite.commands(size, str(tmp_path), ctx)
            assert commands, suite.name
            for cmd in commands:
                argv = cmd[0] if isinstance(cmd, tuple) else cmd
                assert all(isinstance(a, str) for a in argv), argv
                script = next((a for a in argv if a.endswith(".py")), None)
                assert script is None or os.path.exists(os.path.join(ROOT, script)), script


def test_the_encoders_suite_fits_the_cae_in_each_dtype_when_it_has_a_dataset(tmp_path):
    """With the runner's --dataset, or the dataset suite's grid in the run directory, the
    encoders suite also runs the whole fit_cae (paper preset on a GPU, smoke on a CPU); with
    neither it times steps only. Its rows render with their dtype."""
    enc = suites.SUITES["encoders"]
    argv = enc.commands("gpu", str(tmp_path), {"dataset": "/d/grid.npz"})[0]
    assert argv[argv.index("--fit") + 1] == "/d/grid.npz" and "paper" in argv
    assert "--fit" not in enc.commands("cpu", str(tmp_path), {})[0]
    (tmp_path / "dataset.npz").write_bytes(b"")
    argv = enc.commands("cpu", str(tmp_path), {})[0]
    assert argv[argv.index("--fit") + 1] == str(tmp_path / "dataset.npz") and "smoke" in argv
    row = {"channels": [8], "image_size": 128, "batch": 32, "params": 10, "compile_s": 1.0,
           "steps_per_s": 2.0}
    fit = {"preset": "paper", "dtype": "bfloat16", "images": 36, "epochs": 1000,
           "fit_s": 25.0, "compile_s": 5.0, "bce": 0.0112, "bce_floor": 0.0057}
    lines = render.encoders([({"device": "d", "date": "2026-12-17"},
                              {"cae": [row, dict(row, dtype="bfloat16", tflops_per_s=81.234)],
                               "fit": [fit]})])
    text = "\n".join(lines)
    assert "128x128, float32 (matmul default)" in text
    assert "bfloat16 | batch 32 | 2.00 steps/s, 81.2 TFLOP/s" in text
    assert "CAE fit (paper preset), bfloat16 | 36 images, 1000 epochs | 20.0 s (BCE 0.0112" \
        in text


def test_the_live_suite_times_both_loops_on_a_gpu_and_reads_a_given_dataset(tmp_path):
    """At the gpu size the paper preset's live experiment runs on the compiled scan, then on the
    host loop in the same sweep directory, and the throughput script reads both timings."""
    live = suites.SUITES["live"]
    cmds = live.commands("gpu", str(tmp_path), {"n_devices": 1, "dataset": "/d/grid.npz"})
    sweeps = [c for c in cmds if "experiments.sweep" in c]
    assert len(sweeps) == 3 and all("/d/grid.npz" in c and "paper" in c for c in sweeps)
    # the scan, the scan rendering and encoding every proposal's object, the host loop
    assert suites.LIVE_RENDERED == "live.object_levels=0"
    assert not any("live.loop=host" in c or suites.LIVE_RENDERED in c for c in sweeps[:1])
    assert suites.LIVE_RENDERED in sweeps[1]
    assert "live.loop=host" in sweeps[2] and suites.LIVE_RENDERED not in sweeps[2]
    assert len({c[c.index("--out") + 1] for c in sweeps}) == 1
    for c in sweeps:  # short steps in short scans: each scan's progress is written
        assert c[c.index("--live-scan-steps") + 1] == str(suites.LIVE_GPU_SCAN_STEPS)
        assert f"explore.steps={suites.LIVE_GPU_STEPS}" in c
    timings = cmds[-1][cmds[-1].index("--sweep-timings") + 1:][:3]
    assert [os.path.basename(t) for t in timings] == ["timings_scan.json",
                                                      "timings_scan_rendered.json", "timings.json"]
    # object levels the runner's --set gives: no second scan
    given = live.commands("gpu", str(tmp_path), {"n_devices": 1,
                                                 "overrides": ["live.object_levels=64"]})
    assert len([c for c in given if "experiments.sweep" in c]) == 2
    cpu = live.commands("cpu", str(tmp_path), {"n_devices": 1})
    assert "--dataset" not in cpu[0] and "tiny" in cpu[0] and "--cae-from" not in cpu[0]
    # without --dataset: the dataset suite's grid of the same run directory, where it ran
    assert not any("--dataset" in c for c in live.commands("gpu", str(tmp_path),
                                                             {"n_devices": 1}))
    (tmp_path / "dataset.npz").write_bytes(b"")
    cmds = live.commands("gpu", str(tmp_path), {"n_devices": 1})
    assert all(c[c.index("--dataset") + 1] == str(tmp_path / "dataset.npz")
               for c in cmds if "experiments.sweep" in c)
    cmds = live.commands("gpu", str(tmp_path), {"n_devices": 1, "dataset": "/d/grid.npz",
                                                "cae_from": "/s/v3"})
    sweeps = [c for c in cmds if "experiments.sweep" in c]
    assert all(c[c.index("--cae-from") + 1] == "/s/v3" for c in sweeps)


def test_on_a_gpu_the_live_suite_reuses_the_paper_suites_cold_sweep_and_keeps_the_scans_rate(
        tmp_path):
    """Where the paper suite ran first in the run directory, the live suite reads its cold
    sweep's grid and reuses its CAE; the scan's rate is written before the host loop runs,
    which then only adds its loop to the report."""
    live = suites.SUITES["live"]
    assert not any("--cae-from" in c for c in live.commands("gpu", str(tmp_path),
                                                              {"n_devices": 1}))
    cold = tmp_path / suites.PAPER_SWEEPS[0]
    (cold / "dataset").mkdir(parents=True)
    (cold / "dataset" / "dataset.npz").write_bytes(b"")
    (cold / "cae.stage.json").write_text("{}")
    cmds = live.commands("gpu", str(tmp_path), {"n_devices": 1})
    sweeps = [i for i, c in enumerate(cmds) if "experiments.sweep" in c]
    for i in sweeps:
        assert cmds[i][cmds[i].index("--dataset") + 1] == str(cold / "dataset" / "dataset.npz")
        assert cmds[i][cmds[i].index("--cae-from") + 1] == str(cold)
    throughput = [i for i, c in enumerate(cmds) if any("live_throughput" in a for a in c)]
    # each loop's rate before the next loop runs
    assert len(throughput) == 3 and throughput[0] < sweeps[1] < throughput[1] < sweeps[2] \
        < throughput[2]
    assert "--loops-only" not in cmds[throughput[0]]
    assert all("--loops-only" in cmds[i] for i in throughput[1:])
    # a given dataset or CAE sweep still wins; on a CPU (tiny preset) neither is taken
    given = live.commands("gpu", str(tmp_path), {"n_devices": 1, "dataset": "/d/grid.npz",
                                                 "cae_from": "/s/v3"})
    assert all(c[c.index("--cae-from") + 1] == "/s/v3" and c[c.index("--dataset") + 1]
               == "/d/grid.npz" for c in given if "experiments.sweep" in c)
    assert "--cae-from" not in live.commands("cpu", str(tmp_path), {"n_devices": 1})[0]


def test_live_throughput_loops_only_adds_the_loops_to_the_engines_rows(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(os.path.join(suites.ROOT, "benchmarks"))
    import live_throughput

    out, timings = tmp_path / "live.json", tmp_path / "timings.json"
    with pytest.raises(SystemExit):
        live_throughput.main(["--loops-only", "--out", str(out)])
    rows = [{"object": "cup", "grid_per_s": 80.0}, {"object": "sphere", "grid_per_s": 120.0}]
    out.write_text(json.dumps({"device": "X", "rows": rows}))
    timings.write_text(json.dumps({"live_s": {"loop": "scan", "engine": "mjx", "scan_run": 10.0,
                                              "simulated": 500}}))
    live_throughput.main(["--loops-only", "--sweep-timings", str(timings), "--out", str(out)])
    report = json.loads(out.read_text())
    assert report["rows"] == rows and report["device"] == "X"
    (loop,) = report["loops"]
    assert loop["rate_per_s"] == 50.0 and loop["over_grid"] == pytest.approx(0.5)
    assert loop["partial"] is None
    # a sweep stopped mid-loop: its loop's record so far, marked partial; none before a step
    progress = {"loop": "scan", "engine": "mjx", "scan_compile": 30.0, "scan_run": 4.0,
                "simulated": 100, "steps_done": 10, "steps": 25, "steps_timed": 5}
    timings.write_text(json.dumps({"live_s": None, "live_progress": progress}))
    live_throughput.main(["--loops-only", "--sweep-timings", str(timings), "--out", str(out)])
    (loop,) = json.loads(out.read_text())["loops"]
    assert loop["rate_per_s"] == 25.0 and loop["partial"] == {"steps_done": 10, "steps": 25}
    text = "\n".join(render.live([({"device": "d", "date": "2026-12-25"},
                                    {"loops": [{**loop, "objects": 8}]})]))
    assert "in the loop (mjx, scan, 8 objects a round, stopped at step 10/25)" in text
    text = "\n".join(render.live([({"device": "d", "date": "2026-12-25"},
                                    {"loops": [{**loop, "objects": 64, "object_levels": 4096}]})]))
    assert "(mjx, scan, 64 objects a round, 4,096 object levels, stopped at step 10/25)" in text
    timings.write_text(json.dumps({"live_s": None, "live_progress": {**progress,
                                                                     "steps_timed": 0}}))
    live_throughput.main(["--loops-only", "--sweep-timings", str(timings), "--out", str(out)])
    assert json.loads(out.read_text())["loops"] == []


def test_the_runners_set_reaches_the_live_and_paper_sweeps_and_is_recorded(fake_suites,
                                                                          tmp_path):
    ctx = {"n_devices": 1, "overrides": ["live.objects=8", "cae.dtype=bfloat16"]}
    for name in ("live", "paper"):
        for size in ("gpu", "cpu"):
            sweeps = [c for c in suites.SUITES[name].commands(size, str(tmp_path), ctx)
                      if "experiments.sweep" in c]
            assert sweeps and all("--set live.objects=8 --set cae.dtype=bfloat16"
                                  in " ".join(c) for c in sweeps), (name, size)
    fake_suites["live"] = _fake_suite("live", "pass", takes_overrides=True)
    out = tmp_path / "run"
    assert runner.main(["run", "scan", "live", "--out", str(out), "--set",
                        "live.objects=8"]) == 0
    rec = json.loads((out / "run.json").read_text())["suites"]
    assert rec["live"]["labels"] == {"overrides": ["live.objects=8"]}
    assert "overrides" not in rec["scan"]["labels"]


def test_performance_doc_tables_are_generated_from_the_stored_runs():
    """docs/performance.md's tables are what `python -m benchmarks report` renders from
    results/paper/bench/*/run.json (run it after adding a run)."""
    doc = os.path.join(ROOT, "docs", "performance.md")
    with open(doc) as f:
        text = f.read()
    runs = render.load_runs([])
    assert runs, "no stored benchmark runs"
    generated = render.tables(runs)
    for name, lines in generated.items():
        marker = f"<!-- benchmarks: {name} -->\n"
        assert marker in text, f"docs/performance.md has no table for {name}"
        block = text.split(marker, 1)[1].split(f"<!-- /benchmarks: {name} -->", 1)[0]
        assert block == "\n".join(lines) + "\n", f"{name}: run python -m benchmarks report"
    with open(os.path.join(ROOT, render.PAPER_SUITE_JSON)) as f:
        assert json.load(f) == json.loads(json.dumps(render.paper_suite(runs))), \
            "results/paper/bench/paper_suite.json: run python -m benchmarks report"


def test_cold_only_is_recorded_in_the_paper_suites_labels(fake_suites, tmp_path):
    fake_suites["paper"] = suites.Suite(
        "paper", "test paper suite", lambda size, run_dir, ctx: [
            [sys.executable, "-c", "import sys; sys.exit(0 if sys.argv[1] == 'True' else 1)",
             str(ctx.get("cold_only"))]])
    out = tmp_path / "run"
    assert runner.main(["run", "scan", "paper", "--out", str(out), "--cold-only"]) == 0
    rec = json.loads((out / "run.json").read_text())["suites"]
    assert rec["paper"]["labels"] == {"cold_only": True} and rec["scan"]["labels"] == {}


def test_the_paper_suite_times_every_experiment_but_live_at_paper_size(tmp_path):
    from experiments import configs

    gpu = suites.paper_suite_experiments("gpu")
    assert "live" not in gpu and "main" in gpu and "adaptive_regions" in gpu
    assert set(gpu) == {e.name for e in configs.get_preset("paper").experiments} - {"live"}
    assert "live" in suites.paper_suite_experiments("cpu")
    commands = suites.SUITES["paper"].commands("gpu", str(tmp_path), {})
    sweeps = [c for c in commands if "experiments.sweep" in c]
    assert len(sweeps) == 2 and all(c[c.index("--only") + 1] == ",".join(gpu) for c in sweeps)
    # the runner's --cold-only: the cold sweep alone, into the directory the live suite reads
    commands = suites.SUITES["paper"].commands("gpu", str(tmp_path), {"cold_only": True})
    sweeps = [c for c in commands if "experiments.sweep" in c]
    assert len(sweeps) == 1 and sweeps[0][sweeps[0].index("--out") + 1] == str(
        tmp_path / suites.PAPER_SWEEPS[0])


def test_the_statistics_suite_compares_both_post_hoc_tests_and_renders(tmp_path, monkeypatch):
    """The statistics script on a small comparison: both post-hoc tests occur, the p-values
    equal the per-value references, and its row renders."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "benchmarks"))  # the scripts' own imports
    import statistics_speed

    out = tmp_path / "statistics.json"
    assert statistics_speed.main(["--runs", "12", "--steps", "30", "--reference-steps", "30",
                                  "--repeats", "1", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert 0 < data["games_howell_steps"] < 30  # Tukey and Games-Howell steps both compared
    assert data["max_abs_p_difference"] < 1e-11 and data["same_stars"]
    text = "\n".join(render.statistics([({"device": "d", "date": "2026-12-22"}, data)]))
    assert "| 5 x 12 x 30 |" in text and "| yes |" in text


def test_the_sim_graphs_suite_runs_each_variant_in_its_own_process_and_renders_them(tmp_path):
    commands = suites.SUITES["sim-graphs"].commands("gpu", str(tmp_path), {})
    envs = {cmd[0][cmd[0].index("--out") + 1]: cmd[1] for cmd in commands}
    assert envs == {str(tmp_path / "sim_graphs_default.json"): {},
                    str(tmp_path / "sim_graphs_while.json"): {"XLA_FLAGS": suites.GRAPHS_WHILE}}
    assert "WHILE" in suites.GRAPHS_WHILE and "CONDITIONAL" in suites.GRAPHS_WHILE
    row = {"physics": "v3", "object": "cup", "engine": "mjx", "contacts": "unique",
           "batch": 1072, "interactions_per_s": 100.0, "env_steps_per_s": 1.07e5,
           "compile_s": 20.0, "speedup_vs_c": 3.0}
    for variant, rate in (("default", 100.0), ("while", 250.0)):
        (tmp_path / f"sim_graphs_{variant}.json").write_text(
            json.dumps({"rows": [dict(row, interactions_per_s=rate)]}))
    (tmp_path / "run.json").write_text(json.dumps({
        "device": "gpu0", "started": "2026-12-23T00:00:00Z", "suites": {"sim-graphs": {
            "json": ["sim_graphs_default.json", "sim_graphs_while.json"]}}}))
    table = render.tables(render.load_runs([str(tmp_path)]))
    assert "sim" not in table
    rows = [line for line in table["sim-graphs"] if line.startswith("| gpu0 |")]
    assert len(rows) == 2
    assert "MJX (unique, mjx Hessian), graphs default" in rows[0] and "| 100 |" in rows[0]
    assert "MJX (unique, mjx Hessian), graphs while" in rows[1] and "| 250 |" in rows[1]


def test_the_sim_batch_suite_times_cups_at_two_call_sizes_and_renders_them(tmp_path):
    (cmd,) = suites.SUITES["sim-batch"].commands("gpu", str(tmp_path), {})
    i = cmd.index("--batches")
    assert cmd[i + 1:i + 3] == ["4096", "15552"] and cmd[cmd.index("--types") + 1] == "cup"
    assert cmd[cmd.index("--hessian") + 1] == "blocks"
    assert cmd[cmd.index("--out") + 1] == str(tmp_path / "sim_batch.json")
    row = {"physics": "v3", "object": "cup", "engine": "mjx", "contacts": "unique",
           "hessian": "blocks", "batch": 4096, "interactions_per_s": 500.0,
           "env_steps_per_s": 5.3e5, "compile_s": 40.0}
    (tmp_path / "sim_batch.json").write_text(json.dumps({"rows": [row]}))
    (tmp_path / "run.json").write_text(json.dumps({
        "device": "gpu0", "started": "2026-12-26T00:00:00Z", "suites": {"sim-batch": {
            "json": ["sim_batch.json"]}}}))
    table = render.tables(render.load_runs([str(tmp_path)]))
    assert "sim" not in table
    (line,) = [x for x in table["sim-batch"] if x.startswith("| gpu0 |")]
    assert "| cup | MJX (unique, blocks Hessian) | 4,096 | 500 |" in line


def test_the_solver_profile_suite_renders_each_batch_with_its_top_op(tmp_path):
    commands = suites.SUITES["solver-profile"].commands("gpu", str(tmp_path), {})
    outs = [cmd[cmd.index("--out") + 1] for cmd in commands]
    assert outs == [str(tmp_path / "solver_profile_cup.json"),
                    str(tmp_path / "solver_profile_sphere.json")]
    assert all("--trace" in cmd and "--batches" in cmd for cmd in commands)
    (tmp_path / "solver_profile_cup.json").write_text(json.dumps({"type": "cup", "batches": [
        {"batch": 1072, "step_s": 0.0419, "us_per_row": 39.1, "batch_niter": 9,
         "kinematics_collision_s": 0.002, "top_ops": [{"name": "fusion_7", "ms": 30.5,
                                                        "count": 3}]},
        {"batch": 1072, "hessian": "blocks", "step_s": 0.0102, "us_per_row": 9.5,
         "batch_niter": 9, "kinematics_collision_s": 0.002, "top_ops": []}]}))
    (tmp_path / "run.json").write_text(json.dumps({
        "device": "gpu0", "started": "2026-12-23T00:00:00Z", "suites": {"solver-profile": {
            "json": ["solver_profile_cup.json"]}}}))
    rows = render.tables(render.load_runs([str(tmp_path)]))["solver-profile"]
    # a row without a "hessian" key predates the choice: MJX's own assembly
    assert rows[2] == ("| gpu0 | 2026-12-23 | cup | 1,072 | mjx | 41.90 | 39.10 | 9 | 2.00 | "
                       "fusion_7 (30.50 ms) |")
    assert rows[3] == "| gpu0 | 2026-12-23 | cup | 1,072 | blocks | 10.20 | 9.50 | 9 | 2.00 |  |"


def test_the_rollout_trace_table_takes_the_median_past_the_first_rep_and_compares_results():
    def row(rep, variant, seconds, sha=None):
        return {"rep": rep, "variant": variant, "object": "cup", "trace_lower_s": seconds,
                "stablehlo_lines": 1000, **({"result_sha256": sha} if sha else {})}

    data = {"batch": 8, "rows": [row(0, "new", 9.0, "a"), row(1, "new", 5.0), row(2, "new", 6.0),
                                 row(0, "old", 9.0, "a"), row(1, "old", 8.0), row(2, "old", 7.0)]}
    run = {"device": "d", "date": "2026-12-25"}
    text = "\n".join(render.rollout_trace([(run, data)]))
    assert "| cup | new | 8 | 2 | 5.50 | 1,000 | yes |" in text
    assert "| cup | old | 8 | 2 | 7.50 | 1,000 | yes |" in text
    data["rows"][3]["result_sha256"] = "b"
    assert text.replace("yes", "no") == "\n".join(render.rollout_trace([(run, data)]))


def test_the_scan_path_suite_times_the_sweeps_call_beside_the_bare_scan(tmp_path):
    """Two processes, without and with one other scoring; the table gives each the bare
    scan's row and a row of the same runs through run_many."""
    cmds = suites.SUITES["scan-path"].commands("gpu", str(tmp_path), {"n_devices": 1})
    assert [c[c.index("--sweep-path") + 1] for c in cmds] == ["0", "1"]
    assert all(c[c.index("--runs") + 1] == "200" and c[c.index("--steps") + 1] == "400"
               for c in cmds)
    data = {"runs": 200, "steps": 400, "compile_s": 12.0, "run_s": 8.0, "per_run_s": 0.04,
            "us_per_sequential_update": 100.0, "final_mse": 0.001,
            "sweep_path": {"scorings": 1, "compile_s": 13.0, "run_s": 16.0,
                           "repeat_run_s": [16.0], "same_records": True}}
    lines = render.scan([({"device": "d", "date": "2026-12-25"}, data)])
    assert "| xla, through run_many, 1 other scorings | 13.0 | 16.00 | 0.0800 |" in lines[-1]
    assert render.suite_of("scan_path_1.json") == "scan-path"


def test_the_c_tick_table_shows_each_loops_milliseconds_and_python_a_tick():
    row = {"object": "cup", "interactions": 32, "reps": 3, "mean_ticks": 171.4,
           "physics_ms": 18.2, "engine_ms": 22.26, "plain_ms": 25.83,
           "engine_python_us_per_tick": 23.7, "plain_python_us_per_tick": 44.63,
           "same_results": True}
    run = {"device": "d", "date": "2026-12-25"}
    text = "\n".join(render.c_tick([(run, {"physics": "v3", "rows": [row]})]))
    assert ("| d | 2026-12-25 | v3 | cup | 32 | 3 | 171 | 18.20 | 22.26 | 25.83 | 23.7 | 44.6 "
            "| yes |") in text
    assert render.suite_of("c_tick.json") == "c-tick"
    assert "c-tick" in suites.SUITES and suites.SUITES["c-tick"].experimental
