"""The sweep command end to end on the `tiny` preset: outputs, reuse, crash and resume,
determinism, and one-line errors on bad input."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from experiments import configs, explore_batches, overrides, store
from experiments import sweep as sweep_mod
from experiments.compile_clock import CompileClock
from experiments.store import SweepDir, read_npz

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
ENV["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                           "--xla_cpu_use_fusion_emitters=false"]))


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "experiments.sweep", *args], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """One uninterrupted tiny sweep (in this process, sharing compiled programs)."""
    out = tmp_path_factory.mktemp("tiny") / "sweep"
    preset = configs.get_preset("tiny")
    summary = sweep_mod.Sweep(preset, str(out), progress=False, log=None).run()
    return out, summary


def test_sweep_writes_every_output(tiny_sweep):
    out, summary = tiny_sweep
    for f in ("sweep.json", "summary.json", "report.md", "timings.json", "dataset/dataset.npz",
              "cae/codes.npz", "figures/cae_reconstruction.png", "statistics/main.json",
              "experiments/main/main.npz", "experiments/epsilon/eps_1.npz",
              "figures/main_mse.png", "figures/lp_mean.png",
              "figures/epsilon.png", "figures/latent_regions.png", "dataset/fidelity.json",
              "figures/world_orientation.png", "figures/world_contact.png"):
        assert (out / f).stat().st_size > 0, f
    # the tiny preset's figure_formats: PNGs only (the paper preset's also PDFs)
    assert not list((out / "figures").glob("*.pdf"))
    report = (out / "report.md").read_text()
    assert "## Simulated world" in report and "Physics `v3`" in report
    # the encoder's section: its figure is drawn from the CAE checkpoint the cae stage saved
    assert "## Object encoder (CAE)" in report and "figures/cae_reconstruction.png" in report
    assert summary["cae"]["bce"] >= summary["cae"]["bce_floor"] > 0
    # how the codes keep the objects apart (tiny: 2 objects a type, each the other's neighbour)
    by_type = summary["cae"]["code_neighbours"]["by_type"]
    assert set(by_type) == {"cup", "cylinder", "sphere"}
    assert all(v["objects"] == 2 and v["nearest_adjacent"] == 1.0 for v in by_type.values())
    assert "Codes: each object's nearest code" in report
    assert summary["fidelity"]["physics"] == "v3" and summary["fidelity"]["floor"] > 0
    from mjx_sim import dataset as ds

    checksum = ds.load(str(out / "dataset/dataset.npz")).metadata["checksum"]
    assert summary["dataset"]["checksum"] == checksum and f"`{checksum[:12]}`" in report
    main = summary["experiments"]["main"]["main"]
    assert list(main) == ["latent", "object", "action", "outcome", "random"]
    for m, row in main.items():
        assert row["n"] == 2 and np.isfinite(row["mean"]), m
    res = store.unflatten(read_npz(out / "experiments/main/main.npz"))
    assert res["latent"]["mse"].shape == (2, 4)
    assert res["latent"]["lp"].shape == (2, 4, 3)
    # where its batch's time went: the compiled calls (device work) and the chunks' saving
    clock = json.loads((out / "experiments/main/main.stage.json").read_text())["batch_clock"]
    assert clock["calls"] >= 1 and clock["call_s"] > 0 and clock["checkpoint_s"] > 0
    assert 0 < clock["run_updates_max"] <= clock["sequential_updates"]
    # the summary's mean is the mean of the stored curves' last step
    assert main["latent"]["mean"] == pytest.approx(float(res["latent"]["mse"][:, -1].mean()))
    report = (out / "report.md").read_text()
    assert "LatentIM" in report and "paper: mean" in report and "Stage times" in report
    stats = json.loads((out / "statistics/main.json").read_text())
    assert "anova" in stats["variants"]["main"] and "per_step" in stats
    assert set(stats["region_mean"]) == set(main) and "What the regions alone explain" in report


def test_stage_timings_count_programs_and_compile_phases(tiny_sweep):
    """Each stage records the programs XLA compiled, the slowest by name, its compile phases
    (adding up to its compile seconds) and its compilation-cache hits and misses."""
    timings = json.loads((tiny_sweep[0] / "timings.json").read_text())
    computed = [t for t in timings["stages"].values() if not t["reused"] and t["programs"]]
    assert computed and all(isinstance(t["programs"], int) for t in timings["stages"].values())
    assert any(name == "run" for t in computed for name, _ in t["slowest_programs"])
    assert all(isinstance(t["compile_wall_seconds"], float) for t in timings["stages"].values())
    for t in timings["stages"].values():  # the phases add up to the compile seconds
        assert sum(t["compile_phases_seconds"].values()) == pytest.approx(t["compile_seconds"])
        assert t["cache_hits"] >= 0 and t["cache_misses"] >= 0


def test_rerun_reuses_every_stage(tiny_sweep):
    out, summary = tiny_sweep
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")}
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    again = sw.run()
    assert again["experiments"] == summary["experiments"]
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")} == before
    assert all(t["reused"] for k, t in sw.timings.items() if k not in ("figures", "report"))
    # the first invocation's timings (say a GPU's) are kept below this one's, not overwritten
    timings = json.loads((out / "timings.json").read_text())
    assert timings["stages"]["dataset"]["reused"]
    assert len(timings["earlier"]) >= 1 and not timings["earlier"][0]["stages"]["dataset"]["reused"]
    assert "earlier" not in timings["earlier"][0]
    assert timings["complete"] and timings["earlier"][0]["complete"]


@pytest.mark.slow
def test_on_an_accelerator_the_fidelity_report_runs_beside_the_cae_to_the_same_files(
        tiny_sweep, tmp_path, monkeypatch):
    """Where JAX's backend is not the CPU the fidelity report (host work) runs in a second
    thread, computed by a process of its own, while the CAE trains: the same report and codes
    as one after the other in this process (the CPU computes both here, deterministically),
    each stage timed with its own thread's compiles."""
    import jax

    ref, _ = tiny_sweep
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    sw = sweep_mod.Sweep(configs.get_preset("tiny"), str(tmp_path / "side"), progress=False,
                         log=None, dataset_path=str(ref / "dataset/dataset.npz"))
    sw.run(until="cae")
    assert sw.timings["fidelity"]["side_by_side"] and sw.timings["cae"]["side_by_side"]
    assert not sw.timings["fidelity"]["reused"] and not sw.timings["cae"]["reused"]
    assert sw._side_by_side is False  # one stage at a time again after the pair
    a, b = (json.loads((d / "dataset/fidelity.json").read_text()) for d in (ref, tmp_path / "side"))
    assert a == b
    np.testing.assert_array_equal(read_npz(ref / "cae/codes.npz")["codes"],
                                  read_npz(tmp_path / "side/cae/codes.npz")["codes"])
    assert (tmp_path / "side/figures/world_orientation.png").exists()
    parts = json.loads((tmp_path / "side/fidelity.stage.json").read_text())["timings_s"]
    assert {"kinematics", "floor", "chaos", "chaos_plan", "chaos_simulate", "figures"} <= set(
        parts) and parts["chaos"] >= parts["chaos_simulate"] > 0


def test_on_an_accelerator_the_fidelity_report_runs_beside_the_later_stages(tmp_path,
                                                                            monkeypatch):
    """The fidelity report runs in its own thread while the stages after the dataset run, is
    waited for where asked (and on the way out whatever happens), hands its error to the main
    thread, and each side's timings count only its own thread's compiles."""
    import jax

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    sw = sweep_mod.Sweep(configs.get_preset("tiny"), str(tmp_path), progress=False, log=None)
    main_thread, body_running, seen = threading.get_ident(), threading.Event(), {}
    x = np.arange(7 * 5 * 3, dtype=np.float32).reshape(7, 5, 3)  # shapes no other test uses

    def fidelity(own_process=False):
        assert own_process  # its Python beside the main thread's, in a process of its own
        assert body_running.wait(60)  # runs while the main thread is in the block
        with sw._timed("fidelity"):
            jax.jit(lambda a: a * 5.0 - 2.0)(x)
        seen["thread"] = threading.get_ident()
        return {}

    monkeypatch.setattr(sw, "fidelity", fidelity)
    with sw._fidelity_beside() as done:
        assert sw._side_by_side
        with sw._timed("cae"):
            jax.jit(lambda a: a * 7.0 + 3.0)(x[:2])
            jax.jit(lambda a: a * 7.0 - 3.0)(x[:3])
            body_running.set()
            time.sleep(0.5)
        done()
        assert not sw._side_by_side and seen["thread"] != main_thread
    assert sw.timings["fidelity"]["programs"] == 1 and sw.timings["cae"]["programs"] == 2
    assert sw.timings["cae"]["side_by_side"] and sw.timings["fidelity"]["side_by_side"]

    def failing(own_process=False):
        raise RuntimeError("fidelity failed")

    monkeypatch.setattr(sw, "fidelity", failing)
    with pytest.raises(RuntimeError, match="fidelity failed"):
        with sw._fidelity_beside() as done:
            done()
    assert not sw._side_by_side
    # an error in the main thread wins, once the report's thread has ended
    finished = threading.Event()

    def slow(own_process=False):
        time.sleep(0.3)
        finished.set()

    monkeypatch.setattr(sw, "fidelity", slow)
    with pytest.raises(KeyError, match="main"):
        with sw._fidelity_beside():
            raise KeyError("main")
    assert finished.is_set() and not sw._side_by_side


def test_a_fidelity_report_process_that_fails_is_an_error_with_its_last_lines(
        tiny_sweep, tmp_path, monkeypatch):
    import subprocess

    ref, _ = tiny_sweep
    sw = sweep_mod.Sweep(configs.get_preset("tiny"), str(tmp_path), progress=False, log=None,
                         dataset_path=str(ref / "dataset/dataset.npz"))
    calls, envs = [], []

    def failed(cmd, **kwargs):
        calls.append((cmd, kwargs["env"]["JAX_PLATFORMS"]))
        envs.append(kwargs["env"])
        return subprocess.CompletedProcess(cmd, 3, "", "warming up\nTraceback\nMemoryError\n")

    monkeypatch.setattr(sweep_mod.subprocess, "run", failed)
    with pytest.raises(sweep_mod.SweepError, match=r"exit 3\):\nwarming up\nTraceback\nMemoryErr"):
        sw.fidelity(own_process=True)
    (cmd, platforms), = calls
    assert cmd[1:4] == ["-m", "mjx_sim.fidelity", str(ref / "dataset/dataset.npz")]
    assert platforms == "cpu" and not (tmp_path / "dataset/fidelity.json").exists()
    # its gradient boosting on a quarter of the cores, OpenMP's threads sleeping when idle
    # (a value the user set is kept)
    threads = int(cmd[cmd.index("--floor-threads") + 1])
    assert threads == max(1, len(os.sched_getaffinity(0)) // 4)
    assert envs[0]["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "active")
    with pytest.raises(sweep_mod.SweepError):
        sw.fidelity(own_process=True)
    assert envs[-1]["OMP_WAIT_POLICY"] == "active"
    # a precision named as only JAX names it is not handed to the CLI, which would refuse it
    import jax

    before = jax.config.jax_default_matmul_precision
    try:
        for name, handed in (("highest", True), ("tensorfloat32", False)):
            jax.config.update("jax_default_matmul_precision", name)
            with pytest.raises(sweep_mod.SweepError):
                sw.fidelity(own_process=True)
            assert (["--matmul-precision", name] == calls[-1][0][-2:]) == handed
            assert ("--matmul-precision" in calls[-1][0]) == handed
    finally:
        jax.config.update("jax_default_matmul_precision", before)


@pytest.mark.slow  # about 20 s: two tiny datasets and three CAEs
def test_on_an_accelerator_the_cae_trains_beside_the_dataset_to_the_same_codes(
        tiny_sweep, tmp_path, monkeypatch):
    """Where JAX's backend is not the CPU and the dataset is to be simulated, the CAE trains
    in a second thread meanwhile, on images rendered without simulating: the same images as
    the dataset's (mjx_sim.dataset.render_images), the same codes as one after the other."""
    import jax

    from mjx_sim import dataset as ds

    ref, _ = tiny_sweep
    data = ds.load(str(ref / "dataset/dataset.npz"))
    preset = configs.get_preset("tiny")
    stage = overrides.stage_configs(preset)
    np.testing.assert_array_equal(ds.render_images(stage), data.images)
    # the C engine named, since "auto" would pick MJX off the CPU
    preset = dataclasses.replace(preset, dataset=dataclasses.replace(preset.dataset,
                                                                     engine="c"))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    sw = sweep_mod.Sweep(preset, str(tmp_path / "beside"), progress=False, log=None)
    threads = {}
    cae = sw.cae

    def watched(images=None):
        threads[threading.get_ident()] = images is not None
        return cae(images)

    monkeypatch.setattr(sw, "cae", watched)
    sw.run(until="cae")
    assert threading.get_ident() not in [t for t, given in threads.items() if given]
    assert any(threads.values())  # trained from the rendered images, in another thread
    assert sw.timings["cae"]["side_by_side"] and sw.timings["dataset"]["side_by_side"]
    assert not sw.timings["cae"]["reused"] and not sw.timings["dataset"]["reused"]
    np.testing.assert_array_equal(read_npz(ref / "cae/codes.npz")["codes"],
                                  read_npz(tmp_path / "beside/cae/codes.npz")["codes"])
    assert sw._side_by_side is False
    # images rendered otherwise than the dataset's: that CAE is dropped and trained again
    monkeypatch.setattr(ds, "render_images", lambda stage: data.images[::-1].copy())
    logged = []
    sw = sweep_mod.Sweep(preset, str(tmp_path / "other"), progress=False, log=logged.append)
    sw.run(until="cae")
    assert any("differ from those rendered" in line for line in logged)
    np.testing.assert_array_equal(read_npz(ref / "cae/codes.npz")["codes"],
                                  read_npz(tmp_path / "other/cae/codes.npz")["codes"])


@pytest.mark.slow  # about 8 s
def test_on_an_accelerator_two_explorations_run_at_once_to_the_same_results(
        tiny_sweep, tmp_path, monkeypatch):
    """Where JAX's backend is not the CPU the pending batches run from the exploration
    threads, two at a time (one compiling while the other runs), also when the sweep stops
    after the explorations: every stored array as one after the other
    (the CPU computes both here), each variant's stage recorded, the stage timed once.
    Without a chunk, so that each experiment is a batch of its own; two experiments."""
    import shutil

    import jax

    ref, _ = tiny_sweep
    preset = dataclasses.replace(configs.get_preset("tiny"), chunk=None)
    only = ("main", "epsilon")
    pool = [(e, v) for e in preset.experiments for v in e.variants
            if v.live is None and e.name in only]
    outs = {}
    for backend in ("cpu", "gpu"):
        out = outs[backend] = tmp_path / backend
        shutil.copytree(ref, out)
        store = SweepDir(str(out))
        for e, v in pool:
            store.forget(f"experiments/{e.name}/{v.name}")
        monkeypatch.setattr(jax, "default_backend", lambda backend=backend: backend)
        sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
        calls, threads = [], set()
        explore_batch = sw._explore_batch

        def watched(pending, parts=None, timed=True, calls=calls, threads=threads,
                    explore_batch=explore_batch):
            calls.append(timed)
            threads.add(threading.get_ident())
            return explore_batch(pending, parts, timed)

        monkeypatch.setattr(sw, "_explore_batch", watched)
        sw.run(only=",".join(only), until="explore")
        assert len(calls) == 2 and not sw.timings["explore"]["reused"]
        if backend == "gpu":
            # the batches go to the workers as their regions are ready, so a worker done with
            # the first may take the second (the overlap itself: the test below)
            assert not any(calls) and threading.get_ident() not in threads
            assert 1 <= len(threads) <= explore_batches.EXPLORE_THREADS
        else:
            assert all(calls) and threads == {threading.get_ident()}
        for e, v in pool:
            assert store.done(f"experiments/{e.name}/{v.name}", sw.variant_key(v))
    for e, v in pool:
        name = f"experiments/{e.name}/{v.name}.npz"
        a, b = read_npz(outs["cpu"] / name), read_npz(outs["gpu"] / name)
        assert a.keys() == b.keys(), name
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")


def _reexplore(ref, out, preset, only):
    """A copy of the tiny sweep `ref` at `out` with the explorations and statistics of the
    experiments `only` forgotten (the dataset, CAE, regions and fidelity report kept)."""
    import shutil

    shutil.copytree(ref, out)
    store = SweepDir(str(out))
    for e in preset.experiments:
        if e.name in only:
            store.forget(f"statistics/{e.name}")
            for v in e.variants:
                store.forget(f"experiments/{e.name}/{v.name}")
    return store


@pytest.mark.slow  # about 23 s: the later experiments explored again
def test_on_an_accelerator_statistics_and_figures_overlap_the_later_explorations(
        tiny_sweep, tmp_path, monkeypatch):
    """Where JAX's backend is not the CPU the explorations run in threads beside the loop
    over experiments: a batch's regions are prepared while the batch before it runs, an
    experiment's statistics are computed while a later experiment's batch still runs (here
    each of those waits for the other), and every stored exploration and statistic is the
    one computed one after the other (the CPU computes both here)."""
    import jax

    ref, _ = tiny_sweep
    # no chunk: main (with its routed twin) and epsilon are two batches
    preset = dataclasses.replace(configs.get_preset("tiny"), chunk=None)
    only = ("main", "epsilon", "routed")
    outs = {}
    for backend in ("cpu", "gpu"):
        out = outs[backend] = tmp_path / backend
        _reexplore(ref, out, preset, only)
        monkeypatch.setattr(jax, "default_backend", lambda backend=backend: backend)
        sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
        main_stats, main_running, waited = threading.Event(), threading.Event(), {}
        explore_batch, statistics, batch_parts = sw._explore_batch, sw.statistics, sw._batch_parts

        def batch(pending, parts=None, timed=True, explore_batch=explore_batch,
                  main_stats=main_stats, main_running=main_running, waited=waited,
                  backend=backend):
            if backend == "gpu" and pending[0].experiment.name == "main":
                main_running.set()
            if backend == "gpu" and pending[0].experiment.name == "epsilon":
                waited["main statistics first"] = main_stats.wait(60)
            return explore_batch(pending, parts, timed)

        def prepared(pending, batch_parts=batch_parts, main_running=main_running,
                     waited=waited, backend=backend):
            if backend == "gpu" and pending[0].experiment.name == "epsilon":
                waited["main's batch running"] = main_running.wait(60)
            return batch_parts(pending)

        def stats(e, results, statistics=statistics, main_stats=main_stats):
            out = statistics(e, results)
            if e.name == "main":
                main_stats.set()
            return out

        monkeypatch.setattr(sw, "_explore_batch", batch)
        monkeypatch.setattr(sw, "statistics", stats)
        monkeypatch.setattr(sw, "_batch_parts", prepared)
        sw.run(only=",".join(only))
        if backend == "gpu":
            assert waited == {"main's batch running": True, "main statistics first": True}
            assert sw.timings["explore"]["side_by_side"] and not sw._side_by_side
            assert not [t for t in threading.enumerate() if t.name.startswith("explore")]
    for e in preset.experiments:
        if e.name not in only:
            continue
        a, b = (json.loads((outs[k] / f"statistics/{e.name}.json").read_text())
                for k in ("cpu", "gpu"))
        assert a == b, e.name
        for v in e.variants:
            name = f"experiments/{e.name}/{v.name}.npz"
            a, b = read_npz(outs["cpu"] / name), read_npz(outs["gpu"] / name)
            assert a.keys() == b.keys(), name
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")


@pytest.mark.slow
def test_explorations_beside_hand_over_their_errors_and_stop_with_the_loop(
        tiny_sweep, tmp_path, monkeypatch):
    """A batch's error reaches the loop at the experiment that waits for it; an error of the
    loop's cancels the batches not yet started and is raised once the running ones end."""
    import jax

    ref, _ = tiny_sweep
    preset = dataclasses.replace(configs.get_preset("tiny"), chunk=None)
    experiments = [e for e in preset.experiments if e.name in ("main", "epsilon")]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    _reexplore(ref, tmp_path / "a", preset, ("main", "epsilon"))
    sw = sweep_mod.Sweep(preset, str(tmp_path / "a"), progress=False, log=None)
    ran = []

    def failing(pending, parts=None, timed=True):
        ran.append(pending[0].experiment.name)
        if pending[0].experiment.name == "epsilon":
            raise RuntimeError("epsilon's batch failed")
        time.sleep(0.2)
        return []

    monkeypatch.setattr(sw, "_explore_batch", failing)
    reached = []
    with pytest.raises(RuntimeError, match="epsilon's batch failed"):
        with sw._explorations_beside(experiments) as explored:
            explored(experiments[0])  # main's batch: no error
            reached.append("main")
            explored(experiments[1])
            reached.append("epsilon")
    assert reached == ["main"] and sorted(ran) == ["epsilon", "main"]
    assert not sw._side_by_side

    _reexplore(ref, tmp_path / "b", preset, ("main", "epsilon"))
    sw = sweep_mod.Sweep(preset, str(tmp_path / "b"), progress=False, log=None)
    started, release, ran = threading.Event(), threading.Event(), []

    def slow(pending, parts=None, timed=True):
        ran.append(pending[0].experiment.name)
        started.set()
        assert release.wait(60)
        return []

    monkeypatch.setattr(sw, "_explore_batch", slow)
    # one worker busy, so that epsilon's batch waits in the queue when the loop fails
    monkeypatch.setattr(explore_batches, "EXPLORE_THREADS", 1)
    with pytest.raises(KeyError, match="the loop failed"):
        with sw._explorations_beside(experiments):
            assert started.wait(60)
            threading.Timer(0.3, release.set).start()
            raise KeyError("the loop failed")
    assert ran == ["main"] and not sw._side_by_side  # epsilon's batch never started
    assert not [t for t in threading.enumerate() if t.name.startswith("explore")]


def test_a_batch_compiled_ahead_from_stand_in_parts_then_runs_without_compiling(
        tiny_sweep, tmp_path):
    """`_compile_batch` compiles a batch's scan from stand-in labels, before its regions: the
    batch itself then neither traces nor compiles it (the shapes do not follow the labels)."""
    ref, _ = tiny_sweep
    # 3 runs a call: a shape no other test compiles; main, routed and epsilon one batch
    preset = dataclasses.replace(configs.get_preset("tiny"), chunk=3)
    only = ("main", "epsilon", "routed")
    store = _reexplore(ref, tmp_path / "s", preset, only)
    sw = sweep_mod.Sweep(preset, str(tmp_path / "s"), progress=False, log=None)
    batches = sw._pending_batches([e for e in preset.experiments if e.name in only])
    assert len(batches) == 1 and batches[0][0].twins  # routed scores main's runs
    clock = CompileClock
    mark = clock.mark()
    sw._compile_batch(batches[0])
    assert clock.since(mark).by_name.get("run", 0) > 0
    mark = clock.mark()
    sw._explore_batch(batches[0])
    assert "run" not in clock.since(mark).by_name
    for p in batches[0] + batches[0][0].twins:
        assert store.done(f"experiments/{p.experiment.name}/{p.variant.name}", p.key)


def test_region_fits_compiled_ahead_once_each_then_fitted_without_compiling(
        tiny_sweep, tmp_path, monkeypatch):
    """On an accelerator the batches' region fits are compiled ahead beside the main thread
    (`_region_fits_ahead`): each program once over all batches, none for runs whose labels
    are stored (main's) or whose embedding an earlier fit trained (a k-means twin of a VAE);
    the main thread then fits the batches' regions without compiling a fit, and the regions
    stage counts the compiles ahead."""
    import jax

    from latent import regions as region_mod

    ref, _ = tiny_sweep
    base = configs.get_preset("tiny")
    every = {e.name: e for e in base.experiments}
    eps = every["epsilon"]
    v = eps.variants[0]
    # a triplet config no other test trains: its VAE's fit is a new program
    fresh = dataclasses.replace(v.regions, triplet=dataclasses.replace(v.regions.triplet,
                                                                       epochs=7))
    kmeans = dataclasses.replace(fresh, cluster=dataclasses.replace(fresh.cluster,
                                                                    method="kmeans"))
    experiments = (every["main"], dataclasses.replace(
        eps, variants=(dataclasses.replace(v, regions=fresh),)), dataclasses.replace(
        eps, name="epsilon_kmeans", variants=(dataclasses.replace(v, regions=kmeans),)))
    preset = dataclasses.replace(base, chunk=None, experiments=experiments)
    _reexplore(ref, tmp_path / "s", preset, ("main",))
    sw = sweep_mod.Sweep(preset, str(tmp_path / "s"), progress=False, log=None)
    batches = sw._pending_batches(list(experiments))
    assert [b[0].experiment.name for b in batches] == ["main", "epsilon", "epsilon_kmeans"]
    fits = sw._region_fits_ahead(batches)
    learnt = [m for m in v.methods if m != "random"]
    assert [[f[1:] for f in b] for b in fits] == [[], [(m, 0, v.n_runs) for m in learnt], []]
    assert all(f[0] == fresh for f in fits[1])
    programs = [region_mod.fit_program(f[1], f[0], f[3] - f[2]) for f in fits[1]]
    assert len(set(programs)) == len(programs)

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(sw, "_compile_batch", lambda pending: None)
    monkeypatch.setattr(sw, "_explore_batch", lambda pending, parts=None, timed=True: [])
    clock, me = CompileClock, threading.get_ident()
    mark = clock.mark()
    with sw._explorations_beside(list(experiments)):
        pass
    assert "fit_embed" not in clock.since(mark, keep=lambda thread, at: thread == me).by_name
    ahead = clock.since(mark, keep=lambda thread, at: thread != me)
    assert ahead.by_name.get("fit_embed", 0) > 0
    assert "fit_embed" in dict(sw.timings["regions"]["slowest_programs"])
    assert sw.timings["regions"]["compile_seconds"] >= ahead.by_name["fit_embed"]
    assert not sw._side_by_side
    # the labels are those of a fit without compiling ahead
    from experiments import pipeline

    for m in v.methods:
        labels, _ = pipeline.region_labels(pipeline.RunKeys(preset.seed), np.arange(v.n_runs),
                                           m, sw.pool(), fresh)
        np.testing.assert_array_equal(sw.regions(fresh, m, v.n_runs), labels)


def test_batches_of_one_program_share_their_compile_ahead(tmp_path):
    """`_program_shapes`: a forward and an inverse batch of as many runs, or another epsilon,
    run one program (one compile ahead); wider models or another run count do not."""
    preset = dataclasses.replace(configs.get_preset("tiny"), chunk=None)
    sw = sweep_mod.Sweep(preset, str(tmp_path), progress=False, log=None)
    main = next(e for e in preset.experiments if e.name == "main")
    v = main.variants[0]

    def shapes(**explore):
        variant = dataclasses.replace(v, explore=dataclasses.replace(v.explore, **explore))
        return sw._program_shapes([explore_batches.Pending(main, variant, "k")])

    assert shapes() == shapes(model="inverse") == shapes(epsilon=0.9)
    assert shapes() != shapes(hidden=v.explore.hidden + 1)
    more = dataclasses.replace(v, n_runs=v.n_runs + 1)
    assert sw._program_shapes([explore_batches.Pending(main, more, "k")]) != shapes()


def test_a_failed_compile_ahead_leaves_the_batch_to_compile_itself(tiny_sweep, tmp_path,
                                                                   monkeypatch):
    import jax

    ref, _ = tiny_sweep
    preset = dataclasses.replace(configs.get_preset("tiny"), chunk=None)
    experiments = [e for e in preset.experiments if e.name in ("main", "epsilon")]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    _reexplore(ref, tmp_path / "a", preset, ("main", "epsilon"))
    logged, ran = [], []
    sw = sweep_mod.Sweep(preset, str(tmp_path / "a"), progress=False, log=logged.append)

    def failing(pending):
        if pending[0].experiment.name == "epsilon":
            raise MemoryError("no room to compile")

    monkeypatch.setattr(sw, "_compile_batch", failing)
    monkeypatch.setattr(sw, "_explore_batch", lambda pending, parts=None, timed=True:
                        ran.append(pending[0].experiment.name) or [])
    with sw._explorations_beside(experiments) as explored:
        for e in experiments:
            explored(e)
    assert sorted(ran) == ["epsilon", "main"]
    assert [line for line in logged if "compiling ahead failed" in line] == [
        "explore: compiling ahead failed (MemoryError: no room to compile); the batch "
        "compiles its program itself"]


def test_a_stage_beside_counts_the_compiles_of_its_threads_and_no_other(tmp_path):
    """Compiles are each stage's own: a stage beside counts its threads' (a worker pool's
    too, while they work for it), the main thread's stages every other thread's."""
    from concurrent.futures import ThreadPoolExecutor

    import jax

    sw = sweep_mod.Sweep(configs.get_preset("tiny"), str(tmp_path), progress=False, log=None)
    x = np.arange(3 * 5 * 11, dtype=np.float32).reshape(3, 5, 11)  # shapes no other test uses
    go = threading.Event()

    def beside():
        with sw._timed("explore"), ThreadPoolExecutor(
                2, thread_name_prefix="explore", initializer=sw._enter_beside,
                initargs=("explore",)) as pool:
            assert go.wait(60)
            list(pool.map(lambda n: jax.jit(lambda a: a * 11.0 + n)(x[:n]), (1, 2, 3)))

    with sw._beside("explore", beside) as done:
        with sw._timed("statistics"):
            jax.jit(lambda a: a * 13.0 - 1.0)(x)
            go.set()
            done()
        with sw._timed("figures"):
            # a thread that works for no stage beside: the main thread's stage counts it
            t = threading.Thread(target=lambda: jax.jit(lambda a: a * 17.0)(x[:1]))
            t.start()
            t.join()
    assert sw.timings["explore"]["programs"] == 3 and sw.timings["statistics"]["programs"] == 1
    assert sw.timings["figures"]["programs"] == 1
    assert sw.timings["explore"]["side_by_side"] and sw.timings["statistics"]["side_by_side"]
    assert "side_by_side" not in sw.timings["figures"] and not sw._side_by_side


def test_timings_are_written_after_each_stage_so_a_killed_sweep_keeps_them(tmp_path):
    """Inside run() each timed stage rewrites this invocation's record (complete: false);
    the next invocation keeps it under "earlier". Outside run() nothing is written."""
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(tmp_path), progress=False, log=None)
    with sw._timed("cae"):
        pass
    assert not (tmp_path / "timings.json").exists()
    sw._running = True
    for stage in ("dataset", "cae"):
        with sw._timed(stage):
            pass
        timings = json.loads((tmp_path / "timings.json").read_text())
        assert timings["complete"] is False and stage in timings["stages"]
        assert timings["earlier"] == []  # rewritten in place, not stacked
    # a live loop's record so far goes in too (a sweep stopped mid-loop keeps its rate)
    sw._live_progress({"loop": "scan", "steps_done": 5, "steps": 10, "steps_timed": 5,
                       "simulated": 40, "scan_run": 2.0})
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert timings["live_progress"]["steps_done"] == 5 and timings["live_s"] is None
    again = sweep_mod.Sweep(preset, str(tmp_path), progress=False, log=None)
    again._running = True
    with again._timed("explore"):
        pass
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert list(timings["stages"]) == ["explore"]
    assert [list(e["stages"]) for e in timings["earlier"]] == [["cae", "dataset"]]


@pytest.mark.slow  # about 60 s: two CLI processes; chunk resume stays in the fast tier
def test_kill_and_resume_equals_uninterrupted(tiny_sweep, tmp_path):
    """kill -9 the CLI once the main experiment is written, resume, compare bit for bit."""
    ref, _ = tiny_sweep
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "experiments.sweep", "--preset", "tiny",
                             "--out", str(out), "--no-progress"], cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    record = out / "experiments/main/main.stage.json"
    deadline = time.time() + 300
    while not record.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    assert record.exists(), "the sweep never finished its first experiment"
    assert proc.poll() is None, "the sweep finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # main's batch held epsilon's runs too (`Sweep.explore_ahead`): the live runs come later
    assert not (out / "experiments/live/live.stage.json").exists()
    killed = json.loads((out / "timings.json").read_text())  # its stages up to the kill
    assert killed["complete"] is False and not killed["stages"]["dataset"]["reused"]
    for f in out.rglob("*.npz"):  # every file in place is whole (temporaries have other names)
        read_npz(f)
    r = cli("--preset", "tiny", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    for f in ("experiments/main/main.npz", "experiments/epsilon/eps_1.npz", "cae/codes.npz",
              "experiments/live/live.npz"):  # live: the same runs from another process
        a, b = read_npz(ref / f), read_npz(out / f)
        assert a.keys() == b.keys(), f
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{f}:{k}")
    timings = json.loads((out / "timings.json").read_text())
    assert timings["complete"] and timings["earlier"][-1]["stages"] == killed["stages"]
    s_ref = json.loads((ref / "summary.json").read_text())["experiments"]
    assert json.loads((out / "summary.json").read_text())["experiments"] == s_ref


def test_live_exploration_records(tiny_sweep):
    """The tiny sweep's live runs: each step simulates exactly the candidates it kept (at most
    kappa, found within the rounds), learns from the valid ones, and starts from the pool runs'
    very bootstrap."""
    out, summary = tiny_sweep
    preset = configs.get_preset("tiny")
    v = preset.experiment("live").variants[1]
    k, rounds = v.explore.k, v.live.rounds
    live = store.unflatten(read_npz(out / "experiments/live/live.npz"))
    pool = store.unflatten(read_npz(out / "experiments/live/pool.npz"))
    assert list(live) == list(v.methods)
    for m, r in live.items():
        kept, sim = r["kept"], r["simulated"]
        assert kept.shape == (v.n_runs, v.explore.steps) and kept.max() <= k
        np.testing.assert_array_equal(np.diff(sim, axis=1, prepend=0), kept)  # only the kept
        used = np.diff(r["n_used"], axis=1)  # the valid kept interactions, filed somewhere
        assert np.all(used <= kept[:, 1:]) and np.all(used >= 0)
        assert np.all(r["filed_as_routed"] <= kept)
        assert np.all((r["rounds"] >= 1) & (r["rounds"] <= rounds))
        assert np.all(r["rounds"][kept < k] == rounds)  # a short step used every round
        np.testing.assert_array_equal(r["initial_mse"], pool[m]["initial_mse"])
        assert np.isfinite(r["final_routed_mse"]).all()
    report = (out / "report.md").read_text()
    assert "## Live exploration in the simulator" in report and "figures/live_mse.png" in report
    assert (out / "figures/live_mse.png").stat().st_size > 0


def test_live_routed_mse_in_passes_of_runs_equals_a_hand_computation():
    """The final routed MSE scores runs a few at a time (its activations grow with runs x
    regions x pool rows x hidden: 89 GiB at the paper's size in one pass). Each pass size gives
    each run's mean squared error of its test rows under their routed region's model."""
    import jax

    from experiments import live
    from im.config import ExplorationConfig
    from im.exploration import evaluation_rows, make_explorer

    ex = ExplorationConfig(n_regions=3, hidden=16, steps=2, initial_samples=16)
    in_dim, out_dim, runs, n = 4, 2, 5, 96
    rng = np.random.default_rng(0)
    x = np.tile(rng.normal(size=(n, in_dim)).astype(np.float32), (runs, 1, 1))
    y = np.tile(rng.normal(size=(n, out_dim)).astype(np.float32), (runs, 1, 1))
    reg = rng.integers(0, 3, (runs, n)).astype(np.int32)
    test = rng.random((runs, n)) < 0.3
    programs = live.host_programs(ex, in_dim, out_dim, 3)
    rows = evaluation_rows(test, regions=reg, n_regions=3)
    state = programs.init(jax.random.split(jax.random.key(1), runs), x, y, reg, test, rows)
    routed = rng.integers(0, 3, (runs, n)).astype(np.int32)
    explorer = make_explorer(ex, in_dim, out_dim)
    expected = []
    for b in range(runs):
        pred = np.stack([np.asarray(explorer.predict(
            jax.tree.map(lambda a, b=b, r=r: a[b, r], state.params), x[0])) for r in range(3)])
        err = ((pred[routed[b], np.arange(n)] - y[0]) ** 2).sum(-1)
        expected.append(err[test[b]].sum() / (test[b].sum() * out_dim))
    for per_pass in (1, 2, runs):
        got = programs.routed_mse(state.params, routed, test, x[0], y[0], runs_per_pass=per_pass)
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)
    assert live.routed_runs_per_pass(5, 46656, 512) == 4  # 2 GiB / (5 x 46,656 x 512 x 4 B)
    assert live.routed_runs_per_pass(5, 10 ** 9, 512) == 1


def _count_renders(monkeypatch) -> list:
    """The number of objects of each call of the live loop's host renderer, from now on."""
    from experiments import live

    rendered = []
    real = live.cand_mod.render

    def counting(cfgs, cands):
        rendered.append(len(cands.r_path))
        return real(cfgs, cands)

    monkeypatch.setattr(live.cand_mod, "render", counting)
    return rendered


def test_live_runs_with_objects_shared_among_proposals(tiny_sweep, monkeypatch):
    """LiveConfig.objects = 2: each proposal round renders (and encodes) two objects per run
    still short of kappa, every step still simulates exactly what it kept."""
    from experiments import live, overrides

    out, _ = tiny_sweep
    preset = overrides.apply(configs.get_preset("tiny"), ["live.objects=2"])
    v = preset.experiment("live").variants[1]
    assert v.live.objects == 2 and v.live.proposals > 2
    rendered = _count_renders(monkeypatch)
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    records = []
    res = live.run_live(sw, v, v.live, v.key_stream or "explore/live/live",
                        progress=records.append)
    rounds = sum(int(r["rounds"].sum()) for r in res.values())
    assert sum(rendered) == 2 * rounds  # two objects a run and round, not the proposals
    # the host loop reports after every step what it has done so far
    steps = v.explore.steps
    assert [r["steps_done"] for r in records] == list(range(1, steps + 1))
    assert [r["steps_timed"] for r in records] == list(range(1, steps + 1))
    kept = np.concatenate([r["kept"] for r in res.values()])
    assert [r["simulated"] for r in records] == list(np.cumsum(kept.sum(axis=0)))
    assert all(r["loop"] == "host" and r["steps"] == steps for r in records)
    for phase in live.PHASES:
        seconds = [r[phase] for r in records]
        assert seconds == sorted(seconds) and seconds[-1] > 0, phase
    for r in res.values():
        np.testing.assert_array_equal(np.diff(r["simulated"], axis=1, prepend=0), r["kept"])
        assert r["kept"].max() <= v.explore.k and np.isfinite(r["final_routed_mse"]).all()


def test_live_on_object_levels_renders_each_level_once_and_looks_codes_up(tiny_sweep,
                                                                         monkeypatch):
    """LiveConfig.object_levels = 8: the host loop renders every level of every type once,
    before its steps, and nothing in them; a level's code is what encoding a candidate on
    that level gives; every step still simulates exactly what it kept."""
    from experiments import live, overrides
    from latent.cae import downsample, encode

    out, _ = tiny_sweep
    preset = overrides.apply(configs.get_preset("tiny"), ["live.object_levels=8"])
    v = preset.experiment("live").variants[1]
    rendered = _count_renders(monkeypatch)
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    timings = {}
    res = live.run_live(sw, v, v.live, v.key_stream or "explore/live/live", timings=timings)
    assert rendered == [8, 8, 8]  # the table's three types, then nothing in the loop
    assert timings["object_levels"] == 8 and timings["code_table_s"] > 0
    for r in res.values():
        np.testing.assert_array_equal(np.diff(r["simulated"], axis=1, prepend=0), r["kept"])
        assert np.isfinite(r["mse"]).all() and np.isfinite(r["final_routed_mse"]).all()
    cfgs, cae = live.world_configs(sw), live.cae_state(sw)
    table = live.object_code_table(cfgs, cae, preset.cae_image_size, 8)
    cands = live.cand_mod.propose(np.random.default_rng(3), 12, cfgs, 8)
    direct = np.asarray(encode(cae, downsample(live.cand_mod.render(cfgs, cands),
                                                preset.cae_image_size)))
    level = live.cand_mod.object_level(cands.object_type, cands.value, cfgs.scene.objects, 8)
    np.testing.assert_allclose(table[cands.object_type, level], direct, rtol=1e-5, atol=1e-6)


def test_bad_live_settings_are_one_line_errors(tiny_sweep, tmp_path):
    from experiments import live

    with pytest.raises(ValueError, match="rounds must be >= 1"):
        configs.LiveConfig(rounds=0)
    with pytest.raises(ValueError, match="engine must be 'auto', 'c' or 'mjx'"):
        configs.LiveConfig(engine="warp")
    for objects in (-1, 65):
        with pytest.raises(ValueError, match=r"objects must be in \[0, proposals = 64\]"):
            configs.LiveConfig(objects=objects)
    # the paper and smoke presets draw their live objects on levels; tiny anywhere in range
    assert configs.get_preset("paper").experiment("live").variants[1].live.object_levels == \
        configs.PAPER_OBJECT_LEVELS == 4096
    assert configs.get_preset("smoke").experiment("live").variants[1].live.object_levels == \
        configs.SMOKE_OBJECT_LEVELS == 64
    assert configs.get_preset("tiny").experiment("live").variants[1].live.object_levels == 0
    for levels in (-1, 1):
        with pytest.raises(ValueError, match=r"object_levels must be 0 \(continuous\) or >= 2"):
            configs.LiveConfig(object_levels=levels)
    preset = configs.get_preset("tiny")
    v = preset.experiment("live").variants[1]
    for bad, message in ((dataclasses.replace(v, live=configs.LiveConfig(proposals=1)),
                          "proposals"),
                         (dataclasses.replace(v, explore=dataclasses.replace(
                             v.explore, model="inverse")), "forward models")):
        with pytest.raises(ValueError, match=message) as e:
            live.run_live(None, bad, bad.live, "x")
        assert "\n" not in str(e.value)
    ref, _ = tiny_sweep
    empty = sweep_mod.Sweep(preset, str(tmp_path / "no_cae"), progress=False, log=None)
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        live.cae_state(empty)


@pytest.mark.slow  # about 6 s
def test_cae_from_reuses_the_codes_and_checkpoint_of_the_same_images_and_config(
        tiny_sweep, tmp_path, capsys):
    """--cae-from DIR copies a finished sweep's CAE (codes, checkpoint, reconstruction) when it
    trained the same config on the same images; of another config it says so and trains."""
    ref, _ = tiny_sweep
    out = tmp_path / "reuse"
    assert sweep_mod.main(["--preset", "tiny", "--out", str(out), "--dataset",
                           str(ref / "dataset/dataset.npz"), "--cae-from", str(ref),
                           "--until", "cae", "--no-progress"]) == 0
    assert f"codes of the same images copied from {ref}" in capsys.readouterr().out
    np.testing.assert_array_equal(read_npz(str(out / "cae/codes.npz"))["codes"],
                                  read_npz(str(ref / "cae/codes.npz"))["codes"])
    record = json.loads((out / "cae.stage.json").read_text())
    assert record["copied_from"] == str(ref) and record["seconds"] == 0.0
    assert record["reconstruction"] == json.loads((ref / "cae.stage.json").read_text())[
        "reconstruction"]
    assert sorted(os.listdir(out / "cae/checkpoint")) == sorted(os.listdir(ref / "cae/checkpoint"))
    other = tmp_path / "other"
    assert sweep_mod.main(["--preset", "tiny", "--out", str(other), "--dataset",
                           str(ref / "dataset/dataset.npz"), "--cae-from", str(ref),
                           "--set", "cae.seed=1", "--until", "cae", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert f"{ref} holds no CAE of these images and this CAE config" in text
    assert "copied_from" not in json.loads((other / "cae.stage.json").read_text())


def test_different_seed_gives_different_runs(tiny_sweep, tmp_path):
    ref, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    preset = dataclasses.replace(preset, seed=1)
    sw = sweep_mod.Sweep(preset, str(tmp_path / "seed1"), progress=False, log=None,
                         dataset_path=str(ref / "dataset/dataset.npz"))
    sw.run(only="main", until="explore")
    a = read_npz(ref / "experiments/main/main.npz")
    b = read_npz(tmp_path / "seed1/experiments/main/main.npz")
    assert not np.array_equal(a["latent__mse"], b["latent__mse"])


def test_help_lists_every_experiment_of_the_paper_preset():
    text = sweep_mod.build_parser().format_help()
    for e in configs.PRESETS["paper"]().experiments:
        assert f"  {e.name}: " in text, e.name


@pytest.mark.parametrize("args, message", [
    (["--preset", "huge"], "unknown preset"),
    (["--preset", "tiny", "--only", "telepathy"], "unknown experiment"),
    (["--preset", "tiny", "--runs", "0"], "--runs must be >= 1"),
    (["--preset", "tiny", "--chunk", "0"], "--chunk must be >= 1"),
    (["--preset", "tiny", "--physics", "v9"], "unknown physics 'v9'"),
    (["--preset", "tiny", "--fidelity-sample", "-1"], "--fidelity-sample must be >= 0"),
    (["--preset", "tiny", "--cpu-devices", "0"], "--cpu-devices must be >= 1"),
    (["--preset", "tiny", "--live-sim-chunk", "0"], "--live-sim-chunk must be >= 1"),
    (["--preset", "tiny", "--live-scan-steps", "-2"], "--live-scan-steps must be >= 1"),
    (["--preset", "tiny", "--cae-from", "/nowhere/sweep"], "--cae-from /nowhere/sweep: no "
     "finished CAE stage"),
])
def test_bad_arguments_give_one_line(args, message, tmp_path, capsys):
    assert sweep_mod.main([*args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_cpu_devices_split_the_cpu_in_a_fresh_process_and_refuse_a_started_jax():
    import jax

    jax.devices()  # this process's backend has started
    with pytest.raises(ValueError, match="before jax's first computation"):
        sweep_mod.set_cpu_devices(3)
    code = ("from experiments.sweep import set_cpu_devices; set_cpu_devices(3); import jax; "
            "print(jax.device_count())")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True,
                       text=True)
    assert r.returncode == 0 and r.stdout.strip() == "3", r.stderr


def test_a_bad_argument_ends_the_process_with_one_line_and_status_2(tmp_path):
    r = cli("--preset", "huge", "--out", str(tmp_path / "x"))
    assert r.returncode == 2
    assert "unknown preset" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "x").exists()


def test_other_sweeps_directory_is_refused_and_untouched(tiny_sweep, tmp_path, capsys):
    ref, _ = tiny_sweep
    before = {p: p.read_bytes() for p in ref.rglob("*") if p.is_file()}
    assert sweep_mod.main(["--preset", "tiny", "--seed", "7", "--out", str(ref)]) == 2
    err = capsys.readouterr().err
    assert "holds another sweep" in err and len(err.strip().splitlines()) == 1, err
    assert {p: p.read_bytes() for p in ref.rglob("*") if p.is_file()} == before
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes/mine.txt").write_text("keep")
    assert sweep_mod.main(["--preset", "tiny", "--out", str(tmp_path / "notes")]) == 2
    assert "not a sweep directory" in capsys.readouterr().err
    assert (tmp_path / "notes/mine.txt").read_text() == "keep"


def _tampered(src, dst, edit):
    data = dict(np.load(src, allow_pickle=False))
    edit(data)
    np.savez_compressed(dst, **data)
    return dst


@pytest.mark.parametrize("kind", ["truncated", "tampered", "version"])
def test_bad_dataset_file_is_refused(tiny_sweep, tmp_path, kind, capsys):
    ref, _ = tiny_sweep
    src = ref / "dataset/dataset.npz"
    bad = tmp_path / "bad.npz"
    if kind == "truncated":
        bad.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
        message = "not a readable dataset"
    elif kind == "tampered":
        _tampered(src, bad, lambda d: d.__setitem__("outcome", d["outcome"] + 1e-3))
        message = "checksum mismatch"
    else:
        def bump(d):
            meta = json.loads(str(d["metadata"]))
            meta["format_version"] = 999
            d["metadata"] = np.array(json.dumps(meta))
        _tampered(src, bad, bump)
        message = "format version"
    code = sweep_mod.main(["--preset", "tiny", "--out", str(tmp_path / "out"), "--dataset",
                           str(bad), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1


def test_diverged_runs_are_reported_and_left_out():
    res = {"latent": {"mse": np.array([[0.2, 0.1], [0.3, np.nan], [0.2, 0.15]])}}
    lines = []
    bad = store.check_finite(res, "main", "main", 5, lines.append)
    assert bad == [{"method": "latent", "run": 1, "seed": 5}]
    assert "latent run 1" in lines[0] and "seed 5" in lines[0]
    from experiments import analysis

    np.testing.assert_array_equal(analysis.finals(res)["latent"], [0.1, 0.15])


def test_k_larger_than_the_pool_is_refused(tiny_sweep):
    from experiments import pipeline

    ref, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(ref), progress=False, log=None)
    pool = sw.pool()
    n = len(pool.rows)
    tests = np.zeros((1, n), bool)
    cfg = dataclasses.replace(preset.explore, k=n + 1)
    with pytest.raises(ValueError, match="larger than run 0's whole explorable pool"):
        pipeline.explore_methods(cfg, pool, {"random": np.zeros((1, n), np.int32)}, tests,
                                 pipeline.RunKeys(0), "x")


def test_sweep_dir_claim_guards(tmp_path):
    d = SweepDir(str(tmp_path / "a"))
    d.claim("tiny", 0)
    d.claim("tiny", 0)  # the same sweep again is fine
    with pytest.raises(sweep_mod.SweepError, match="holds another sweep"):
        d.claim("smoke", 0)


@pytest.mark.slow  # about 14 s: an exploration interrupted and resumed chunk by chunk
def test_chunk_checkpoints_resume_a_long_exploration(tiny_sweep, tmp_path, monkeypatch):
    """Chunks of runs are saved with orbax; a rerun restores the finished ones (bit for bit)
    and computes only the missing one."""
    import shutil

    from experiments import pipeline

    ref, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(ref), progress=False, log=None)
    labels = {m: sw.regions(preset.regions, m, 2) for m in ("latent", "random")}
    args = (preset.explore, sw.pool(), labels, sw.tests(2), pipeline.RunKeys(0), "ck")
    ck = tmp_path / "chunks"
    first = pipeline.explore_methods(*args, chunk=3, checkpoint=str(ck))
    assert sorted(p.name for p in ck.iterdir()) == ["runs-000000-000003", "runs-000003-000004"]
    shutil.rmtree(ck / "runs-000003-000004")
    calls = []
    real = pipeline.run_many
    monkeypatch.setattr(pipeline, "run_many", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = pipeline.explore_methods(*args, chunk=3, checkpoint=str(ck))
    assert len(calls) == 1
    for m in labels:
        for f, v in first[m].items():
            np.testing.assert_array_equal(v, again[m][f], err_msg=f"{m}:{f}")
        assert first[m]["mse"].shape == (2, preset.explore.steps)
    whole = pipeline.explore_methods(*args)  # unchunked: the same runs
    for m in labels:
        np.testing.assert_allclose(whole[m]["mse"], first[m]["mse"], rtol=1e-5)
        np.testing.assert_array_equal(whole[m]["region"], first[m]["region"])


@pytest.mark.slow  # about 25 s: adaptive regions interrupted and resumed chunk by chunk
def test_adaptive_regions_resume_equals_uninterrupted(tiny_sweep, tmp_path):
    """The sweep's adaptive-regions path (region points recomputed and checked against the
    stored labels) through chunk checkpoints: a rerun with a chunk missing equals the run."""
    import shutil

    from experiments import pipeline

    ref, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(ref), progress=False, log=None)
    cfg = configs.adaptive_regions(preset.explore)
    variant = configs.Variant("adaptive", "adaptive", ("latent", "random"), 2, cfg,
                              preset.regions)
    methods = variant.methods
    part = pipeline.ExplorePart(cfg, {m: sw.regions(preset.regions, m, 2) for m in methods},
                                sw.tests(2), "ck", {m: sw.region_points(variant, m)
                                                    for m in methods})
    points, clusters = part.regions["latent"]
    assert points.shape == (2, len(sw.pool().rows), 3) and clusters.means.shape == (2, 3, 3)
    assert part.regions["random"] == (None, None)
    ck = tmp_path / "chunks"
    run = lambda: pipeline.explore_parts([part], sw.pool(), pipeline.RunKeys(0), 3,  # noqa
                                         checkpoint=str(ck))[0]
    first = run()
    shutil.rmtree(ck / "runs-000003-000004")
    again = run()
    for m in methods:
        assert first[m]["sizes"].shape == (2, cfg.steps, cfg.region_slots)
        for f, v in first[m].items():
            np.testing.assert_array_equal(v, again[m][f], err_msg=f"{m}:{f}")
    # RandomIM's regions never change
    assert np.all(first["random"]["relabelled"] == 0) and np.all(first["random"]["split"] < 0)
    with pytest.raises(ValueError, match="points and clusters"):
        pipeline.explore_parts([part._replace(regions=None)], sw.pool(), pipeline.RunKeys(0))


@pytest.mark.slow  # about 12 s
def test_out_of_memory_halves_the_chunk(tiny_sweep, monkeypatch):
    from experiments import pipeline

    ref, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(ref), progress=False, log=None)
    labels = {"random": sw.regions(preset.regions, "random", 2)}
    args = (preset.explore, sw.pool(), labels, sw.tests(2), pipeline.RunKeys(0), "oom")
    whole = pipeline.explore_methods(*args)
    sizes = []
    real = pipeline.run_many

    def small_device(explorer, keys, *a, **k):
        sizes.append(len(keys))
        if len(keys) > 1:
            raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate")
        return real(explorer, keys, *a, **k)

    monkeypatch.setattr(pipeline, "run_many", small_device)
    lines = []
    got = pipeline.explore_methods(*args, log=lines.append)
    assert sizes == [2, 1, 1] and "retrying with 1" in lines[0]
    np.testing.assert_allclose(got["random"]["mse"], whole["random"]["mse"], rtol=1e-5)
    np.testing.assert_array_equal(got["random"]["region"], whole["random"]["region"])


@pytest.mark.slow  # about 13 s
def test_variants_differing_in_epsilon_theta_and_region_count_run_as_one_batch(tiny_sweep):
    """explore_parts batches variants of one program (configs equal but for epsilon, a fixed
    theta and n_regions; fewer regions are padded): each part's results equal its own
    explore_methods call; other configs are refused."""
    from experiments import pipeline

    ref, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(ref), progress=False, log=None)
    keys = pipeline.RunKeys(0)
    greedy = dataclasses.replace(preset.explore, epsilon=0.0)
    uniform = dataclasses.replace(preset.explore, epsilon=1.0)
    parts = [pipeline.ExplorePart(greedy, {"latent": sw.regions(preset.regions, "latent", 2)},
                                  sw.tests(2), "a"),
             pipeline.ExplorePart(uniform, {m: sw.regions(preset.regions, m, 1)
                                            for m in ("random", "object")}, sw.tests(1), "b"),
             pipeline.ExplorePart(dataclasses.replace(preset.explore, n_regions=2),
                                  {"latent": np.minimum(sw.regions(preset.regions, "latent", 1),
                                                        1)}, sw.tests(1), "c"),
             pipeline.ExplorePart(dataclasses.replace(preset.explore,
                                                      theta=preset.explore.theta + 1),
                                  {"outcome": sw.regions(preset.regions, "outcome", 1)},
                                  sw.tests(1), "d")]
    assert preset.explore.n_regions > 2
    batched = pipeline.explore_parts(parts, sw.pool(), keys)
    assert [list(r) for r in batched] == [["latent"], ["random", "object"], ["latent"],
                                          ["outcome"]]
    assert batched[2]["latent"]["lp"].shape == (1, preset.explore.steps, 2)
    for part, got in zip(parts, batched, strict=True):
        alone = pipeline.explore_methods(part.cfg, sw.pool(), part.labels, part.tests, keys,
                                         part.stream)
        for m in part.labels:
            np.testing.assert_array_equal(got[m]["region"], alone[m]["region"])
            np.testing.assert_allclose(got[m]["mse"], alone[m]["mse"], rtol=1e-5)
            assert got[m]["mse"].shape == (part.tests.shape[0], preset.explore.steps)
    other = dataclasses.replace(preset.explore, k=preset.explore.k + 1)
    with pytest.raises(ValueError, match="differ in more than epsilon"):
        pipeline.explore_parts([parts[0], parts[1]._replace(cfg=other)], sw.pool(), keys)


def test_experiments_sharing_a_program_explore_as_one_batch_with_their_own_results(tiny_sweep):
    """With a chunk, the pending pool explorations of different experiments that share a
    program run as one batch (`Sweep.explore_ahead`), recorded as such; a variant's results
    equal those of its experiment's batch alone, bit for bit."""
    from experiments import pipeline

    out, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    assert preset.chunk is not None
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    experiment = preset.experiment("epsilon")
    parts = [pipeline.ExplorePart(v.explore, {m: sw.evaluation_labels(v, m) for m in v.methods},
                                  sw.tests(v.n_runs), f"explore/epsilon/{v.name}")
             for v in experiment.variants]
    alone = pipeline.explore_parts(parts, sw.pool(), pipeline.RunKeys(preset.seed),
                                   preset.chunk)
    for v, res in zip(experiment.variants, alone, strict=True):
        record = sw.dir.done(f"experiments/epsilon/{v.name}", sw.variant_key(v))
        assert {"main/main", "routed/main", "live/pool"} <= set(record["batched_with"])
        stored = store.unflatten(read_npz(out / f"experiments/epsilon/{v.name}.npz"))
        assert set(stored) == set(res)
        for m in res:
            for f, value in res[m].items():
                np.testing.assert_array_equal(stored[m][f], value, err_msg=f"{m}:{f}")


def test_the_routed_comparison_is_main_s_runs_scored_its_way_not_run_again(tiny_sweep):
    """routed/main is main's runs (same stream and configs, only its test rows' labels
    differ): the sweep scores main's runs by its labels too instead of running them again
    (`ExplorePart.also`); its results equal its own exploration's, bit for bit."""
    from experiments import pipeline

    out, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    main_e, routed_e = preset.experiment("main"), preset.experiment("routed")
    v_main, v_routed = main_e.variants[0], routed_e.variants[0]
    assert explore_batches.scores_runs_of(routed_e, v_routed, main_e, v_main)
    assert not explore_batches.scores_runs_of(main_e, v_main, main_e, v_main)
    eps = preset.experiment("epsilon")
    assert not any(explore_batches.scores_runs_of(eps, v, main_e, v_main) for v in eps.variants)
    assert explore_batches.most_twins(preset.experiments) == 1
    assert explore_batches.most_twins(configs.get_preset("paper").experiments) == 1
    assert explore_batches.most_twins((main_e, eps)) == 0
    record = sw.dir.done("experiments/routed/main", sw.variant_key(v_routed))
    assert record["scored_from_runs_of"] == "experiments/main/main"
    assert "the runs of main/main, scored its way" in (out / "report.md").read_text()
    part = pipeline.ExplorePart(v_routed.explore, sw._labels(v_routed), sw.tests(v_routed.n_runs),
                                v_routed.key_stream)
    alone = pipeline.explore_parts([part], sw.pool(), pipeline.RunKeys(preset.seed),
                                   preset.chunk)[0]
    stored = store.unflatten(read_npz(out / "experiments/routed/main.npz"))
    for m in alone:
        for f, value in alone[m].items():
            np.testing.assert_array_equal(stored[m][f], value, err_msg=f"{m}:{f}")


def test_other_scorings_are_checked(tiny_sweep):
    """ExplorePart.also: labels that differ on explorable rows, other methods or adaptive
    regions are refused with one line."""
    from experiments import pipeline

    out, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    v = preset.experiment("main").variants[0]
    labels, tests = sw._labels(v), sw.tests(v.n_runs)
    part = pipeline.ExplorePart(v.explore, labels, tests, "s")
    moved = {m: np.where(tests, lab, (lab + 1) % v.explore.n_regions)
             for m, lab in labels.items()}
    keys = pipeline.RunKeys(0)
    with pytest.raises(ValueError, match="differ from the part's on explorable rows"):
        pipeline.explore_parts([part._replace(also=(moved,))], sw.pool(), keys)
    with pytest.raises(ValueError, match="are not the part's"):
        pipeline.explore_parts([part._replace(also=({"latent": labels["latent"]},))],
                               sw.pool(), keys)
    adaptive = configs.adaptive_regions(v.explore)
    with pytest.raises(ValueError, match="no other scoring"):
        pipeline.explore_parts([part._replace(cfg=adaptive, also=(labels,),
                                              regions={m: (None, None) for m in labels})],
                               sw.pool(), keys)


def test_routed_comparison_repeats_main_runs_and_scores_them_by_routed_regions(tiny_sweep):
    """Only the test rows are routed, and exploration never samples them: with main's key
    stream the routed variant makes the same choices; the test rows' labels differ."""
    out, summary = tiny_sweep
    main = store.unflatten(read_npz(out / "experiments/main/main.npz"))
    routed = store.unflatten(read_npz(out / "experiments/routed/main.npz"))
    for m in main:
        for field in ("region", "lp", "error", "n_used"):
            np.testing.assert_array_equal(routed[m][field], main[m][field], err_msg=m)
    preset = configs.get_preset("tiny")
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    v_main = preset.experiment("main").variants[0]
    v_routed = preset.experiment("routed").variants[0]
    tests = sw.tests(v_main.n_runs)
    differ = False
    for m in v_main.methods:
        own, scored = sw.evaluation_labels(v_main, m), sw.evaluation_labels(v_routed, m)
        np.testing.assert_array_equal(scored[~tests], own[~tests])
        differ |= bool((scored[tests] != own[tests]).any())
    assert differ  # some method's test rows were routed elsewhere (OutcomeIM's, at least)
    report = (out / "report.md").read_text()
    assert "routed by their inputs" in report and "routed" in summary["experiments"]
    stats = json.loads((out / "statistics/routed.json").read_text())
    assert set(stats["region_mean"]) == set(main)
    assert all(0.0 <= a["mean"] <= 1.0 for a in stats["routing_agreement"].values())
    assert min(a["mean"] for a in stats["routing_agreement"].values()) < 1.0  # as `differ`


def test_fields_added_later_keep_old_hashes_at_their_defaults():
    """Variant.routing and key_stream are left out of the hash while None, so results stored
    before they existed stay reusable; set, they change it."""
    preset = configs.get_preset("tiny")
    v = preset.experiment("main").variants[0]
    fields = configs._hashed_fields(v)
    assert "routing" not in fields and "key_stream" not in fields
    routed = dataclasses.replace(v, routing=configs.RoutingConfig())
    assert "routing" in configs._hashed_fields(routed)
    assert configs.config_hash(routed) != configs.config_hash(v)
    assert configs.config_hash(dataclasses.replace(v, key_stream="explore/x/y")) != \
        configs.config_hash(v)


def test_train_kernel_reaches_every_variant_and_keeps_xla_hashes():
    """--train-kernel fused changes the preset's and every variant's ExplorationConfig (not
    bit-identical training, so new hashes); the default "xla" leaves stored hashes as they were."""
    from im.config import ExplorationConfig

    preset = configs.get_preset("tiny")
    assert "train_kernel" not in configs._hashed_fields(ExplorationConfig())
    fused = sweep_mod.resolve_preset(sweep_mod.build_parser().parse_args(
        ["--preset", "tiny", "--out", "x", "--train-kernel", "fused"]))
    variants = [v for e in fused.experiments for v in e.variants]
    assert fused.explore.train_kernel == "fused"
    assert variants and all(v.explore.train_kernel == "fused" for v in variants)
    old = [v for e in preset.experiments for v in e.variants]
    assert all(configs.config_hash(a) != configs.config_hash(b)
               for a, b in zip(variants, old, strict=True))
    # everything else as it was: the linear ablation keeps its activation, and so on
    assert [dataclasses.replace(v.explore, train_kernel="xla") for v in variants] == \
        [v.explore for v in old]
    same = sweep_mod.resolve_preset(sweep_mod.build_parser().parse_args(
        ["--preset", "tiny", "--out", "x", "--train-kernel", "xla"]))
    assert configs.config_hash(same) == configs.config_hash(preset)


def test_matmul_precision_flag_sets_the_preset_and_changes_its_hash():
    """--matmul-precision reaches the preset (every stage reads it from there) and, since it can
    change results, its hash; left out, the preset's own (highest) stays."""
    parse = sweep_mod.build_parser().parse_args
    preset = configs.get_preset("tiny")
    tf32 = sweep_mod.resolve_preset(parse(["--preset", "tiny", "--out", "x",
                                           "--matmul-precision", "default"]))
    assert tf32.matmul_precision == "default" and preset.matmul_precision == "highest"
    assert configs.config_hash(tf32) != configs.config_hash(preset)
    same = sweep_mod.resolve_preset(parse(["--preset", "tiny", "--out", "x"]))
    assert configs.config_hash(same) == configs.config_hash(preset)
    with pytest.raises(SystemExit):
        parse(["--preset", "tiny", "--out", "x", "--matmul-precision", "tf32"])


def test_a_sweep_sets_its_presets_precision_when_made(tmp_path):
    """Stages called directly (experiments.routing_sensitivity, a notebook), not through run(),
    compute at the preset's precision too, not at a GPU's TF32 default."""
    import jax

    before = jax.config.jax_default_matmul_precision
    try:
        jax.config.update("jax_default_matmul_precision", "default")
        sweep_mod.Sweep(configs.get_preset("tiny"), str(tmp_path / "s"), log=None)
        assert jax.config.jax_default_matmul_precision == "highest"
    finally:
        jax.config.update("jax_default_matmul_precision", before)


def test_config_hash_leaves_out_result_neutral_fields():
    """Execution knobs that cannot change results (minibatches_per_iteration: the same training
    bit for bit, tests/test_im.py) do not invalidate stored results; real changes do."""
    from im.config import ExplorationConfig

    config_hash = configs.config_hash
    cfg = ExplorationConfig()
    same = dataclasses.replace(cfg, minibatches_per_iteration=4)
    assert config_hash(cfg) == config_hash(same)
    assert config_hash({"a": [cfg]}, "x") == config_hash({"a": [same]}, "x")
    assert config_hash(cfg) != config_hash(dataclasses.replace(cfg, epsilon=0.5))


def test_compare_finds_a_changed_array_and_a_missing_file(tiny_sweep, tmp_path, capsys):
    import shutil

    from experiments import compare

    ref, _ = tiny_sweep
    assert compare.main([str(ref), str(ref)]) == 0
    assert "all bit-identical" in capsys.readouterr().out
    copy = tmp_path / "copy"
    shutil.copytree(ref, copy)
    main = read_npz(copy / "experiments/main/main.npz")
    main["latent__mse"] = main["latent__mse"].copy()
    main["latent__mse"][0, -1] = np.nextafter(main["latent__mse"][0, -1], np.float32(1))
    np.savez(copy / "experiments/main/main.npz", **main)
    (copy / "experiments/epsilon/eps_1.npz").unlink()
    data = read_npz(copy / "dataset/dataset.npz")  # stage times differ between any two runs
    data["metadata"] = np.asarray(str(data["metadata"]) + " ")
    np.savez(copy / "dataset/dataset.npz", **data)
    r = compare.compare_dirs(str(ref), str(copy))
    assert r["descriptive_differ"] == ["dataset/dataset.npz:metadata"]
    assert not r["identical"]
    assert list(r["differ"]) == ["experiments/main/main.npz:latent__mse"]
    d = r["differ"]["experiments/main/main.npz:latent__mse"]
    assert d["differing"] == 1 and 0 < d["max_rel"] < 1e-6
    assert r["only_in_a"] == ["experiments/epsilon/eps_1.npz"] and r["only_in_b"] == []
    assert compare.main([str(ref), str(copy), "--out", str(tmp_path / "c.json")]) == 1
    assert "only in a" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        compare.main([str(ref), str(tmp_path / "nowhere")])


def test_routing_sensitivity_matches_the_routed_statistics_at_the_presets_k(tiny_sweep):
    from experiments.routing_sensitivity import format_table, routing_sensitivity

    out, _ = tiny_sweep
    preset = configs.get_preset("tiny")
    k = preset.experiment("routed").variants[0].routing.neighbours
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    res = routing_sensitivity(sw, [1, k])
    stats = json.loads((out / "statistics/routed.json").read_text())
    for m, row in res["methods"].items():
        assert row["agreement"][1] == pytest.approx(stats["routing_agreement"][m]["mean"])
        assert row["region_mean"][1] == pytest.approx(stats["region_mean"][m]["mean"])
        assert 0.0 <= row["agreement"][0] <= 1.0
    # OutcomeIM's own regions are cut by the outcome: its reference is best on them
    own = res["methods"]["outcome"]["region_mean_own"]
    assert own < min(res["methods"]["outcome"]["region_mean"])
    assert "k=1" in format_table(res)


def test_routing_sensitivity_refuses_a_directory_without_the_regions(tiny_sweep, tmp_path,
                                                                       capsys):
    from experiments.routing_sensitivity import main

    def listing(d):
        return sorted((str(p), p.stat().st_mtime_ns) for p in d.rglob("*"))

    empty = tmp_path / "empty"
    assert main([str(empty), "--preset", "tiny"]) == 2
    assert "the dataset is not in" in capsys.readouterr().err
    assert not empty.exists() or not any(empty.iterdir())  # nothing computed there
    out, _ = tiny_sweep
    before = listing(out)
    assert main([str(out), "--preset", "tiny", "--runs", "99"]) == 2  # more runs than it holds
    assert "regions for 99 runs is not in" in capsys.readouterr().err
    assert listing(out) == before
    assert main([str(out), "--preset", "tiny", "--runs", "0"]) == 2
    assert "n_runs must be >= 1" in capsys.readouterr().err


def test_only_takes_a_comma_separated_list_in_the_presets_order():
    preset = configs.get_preset("tiny")
    names = [e.name for e in sweep_mod.selected_experiments(preset, "routed, main")]
    assert names == ["main", "routed"]
    assert len(sweep_mod.selected_experiments(preset, None)) == len(preset.experiments)
    with pytest.raises(KeyError, match="unknown experiment 'nope'"):
        sweep_mod.selected_experiments(preset, "main,nope")


@pytest.mark.slow  # about 25 s: a second physics simulated and explored
def test_physics_study_table_and_report(tiny_sweep, tmp_path):
    """The study in a copy of the tiny sweep: v3 (the sweep's own physics) read from it, v1
    computed in physics/v1/ with the CAE copied (same images); the table's rows are the
    variants' statistics and fidelity reports, and the rebuilt report shows the table."""
    import shutil

    from experiments import physics_study
    from experiments.store import read_json

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    assert physics_study.main(["--preset", "tiny", "--out", str(out), "--variants", "v1,v3",
                               "--fidelity-sample", "0", "--no-progress"]) == 0
    table = read_json(out / "physics" / "physics_study.json")
    assert [r["physics"] for r in table["rows"]] == ["v3", "v1"]  # the sweep's own first
    v3, v1 = table["rows"]
    assert v1["dataset_checksum"] != v3["dataset_checksum"]
    own = read_json(out / "statistics" / "main.json")["variants"]["main"]["table"]
    assert v3["own"] == {r["method"]: r["mean"] for r in own}
    v1_stats = read_json(out / "physics" / "v1" / "statistics" / "routed.json")
    assert v1["routed"] == {r["method"]: r["mean"]
                            for r in v1_stats["variants"]["main"]["table"]}
    assert v1["routed_std"] == {r["method"]: r["std"]
                                for r in v1_stats["variants"]["main"]["table"]}
    v1_world = read_json(out / "physics" / "v1" / "dataset" / "fidelity.json")
    assert v1_world["physics"] == "v1" and v1["floor"] == v1_world["learnability_floor"]["mse"]
    record = read_json(out / "physics" / "v1" / "cae.stage.json")
    assert os.path.samefile(record["copied_from"], out)
    assert np.array_equal(read_npz(out / "physics" / "v1" / "cae" / "codes.npz")["codes"],
                          read_npz(out / "cae" / "codes.npz")["codes"])
    assert set(v1["claims"]) >= {"main_order"} and isinstance(v1["claims"]["main_order"], bool)
    md = (out / "physics" / "physics_study.md").read_text()
    assert "| v1 | c |" in md and "| v3 | c |" in md
    assert (out / "physics" / "physics_study.png").stat().st_size > 0
    summary = sweep_mod.Sweep(configs.get_preset("tiny"), str(out), progress=False,
                              log=None).run()
    report = (out / "report.md").read_text()
    assert "## Does the conclusion depend on the simulator?" in report and "| v1 | c |" in report
    assert "| physics/v1/" not in report  # the variants' own stage records stay in their sweeps
    assert [r["physics"] for r in summary["physics_study"]] == ["v3", "v1"]


@pytest.mark.slow  # about 20 s: the sweep's own physics explored again with one run
def test_physics_study_with_runs_leaves_the_sweeps_results_alone(tiny_sweep, tmp_path):
    import shutil

    from experiments import physics_study
    from experiments.store import read_json

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    before = {p: p.read_bytes() for p in (out / "experiments").rglob("*") if p.is_file()}
    before |= {p: p.read_bytes() for p in (out / "statistics").rglob("*") if p.is_file()}
    assert physics_study.main(["--preset", "tiny", "--out", str(out), "--variants", "v3",
                               "--runs", "1", "--fidelity-sample", "0", "--no-progress"]) == 0
    assert {p: p.read_bytes() for p in before} == before
    assert not (out / "physics" / "physics_study.json").exists()
    table = read_json(out / "physics" / "runs1" / "physics_study.json")
    assert table["runs_per_method"] == 1 and [r["physics"] for r in table["rows"]] == ["v3"]
    res = store.unflatten(read_npz(out / "physics" / "runs1" / "v3" / "experiments" /
                                       "main" / "main.npz"))
    assert res["latent"]["mse"].shape[0] == 1
    from experiments import physics_table

    assert physics_table.read_table(str(out))["folder"] == os.path.join("physics", "runs1")


@pytest.mark.slow
def test_physics_study_until_dataset_stops_after_each_variants_fidelity_report(tiny_sweep,
                                                                             tmp_path):
    """--until dataset: every variant's dataset and fidelity report, nothing after (no CAE,
    regions or exploration), so a CPU can prepare what a GPU then explores."""
    import shutil

    from experiments import physics_study

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    assert physics_study.main(["--preset", "tiny", "--out", str(out), "--variants", "v2",
                               "--runs", "1", "--fidelity-sample", "0", "--no-progress",
                               "--until", "dataset"]) == 0
    variant = out / "physics" / "runs1" / "v2"
    assert (variant / "dataset.stage.json").exists() and (variant / "fidelity.stage.json").exists()
    assert not (variant / "cae.stage.json").exists() and not (variant / "experiments").exists()
    assert not (out / "physics" / "runs1" / "physics_study.json").exists()


def test_physics_study_reads_the_sweeps_statistics_without_its_explorations(tiny_sweep,
                                                                            tmp_path):
    """A sweep directory that kept its statistics but not its explorations' files (as
    results/ does) gives the study its row from those statistics: nothing is explored."""
    import shutil

    from experiments import physics_study
    from experiments.store import read_json

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    shutil.rmtree(out / "experiments")
    for f in (out / "regions").glob("*"):
        f.unlink()
    assert physics_study.main(["--preset", "tiny", "--out", str(out), "--variants", "v3",
                               "--fidelity-sample", "0", "--no-progress"]) == 0
    assert not (out / "experiments").exists() and not any((out / "regions").iterdir())
    (row,) = read_json(out / "physics" / "physics_study.json")["rows"]
    for name, scoring in (("main", "own"), ("routed", "routed")):
        table = read_json(out / "statistics" / f"{name}.json")["variants"]["main"]["table"]
        assert row[scoring] == {r["method"]: r["mean"] for r in table}


def test_the_report_reads_the_full_physics_table_before_quicker_ones(tmp_path):
    from experiments import physics_table
    from experiments.store import write_json

    assert physics_table.read_table(str(tmp_path)) is None
    for runs in (2, 8):
        write_json(tmp_path / "physics" / f"runs{runs}" / "physics_study.json",
                   {"runs_per_method": runs, "rows": []})
    (tmp_path / "physics" / "runs_x").mkdir()  # not a runs<N> folder
    assert physics_table.read_table(str(tmp_path))["runs_per_method"] == 8
    write_json(tmp_path / "physics" / "physics_study.json", {"runs_per_method": 40, "rows": []})
    table = physics_table.read_table(str(tmp_path))
    assert table["runs_per_method"] == 40 and table["folder"] == "physics"


def test_the_physics_section_says_whose_row_the_sweeps_physics_is(tmp_path):
    from experiments import report
    from experiments.store import write_json

    def row(physics, checksum):
        return {"physics": physics, "engine": "c", "dataset_checksum": checksum, "held": 0.9,
                "floor": 0.008, "chaos": 0.004, "own": {}, "routed": {}, "latent_purity": 0.8,
                "lp_order": None, "lp_kruskal_p": None, "claims": {}}

    write_json(tmp_path / "physics" / "physics_study.json",
               {"runs_per_method": 40, "base_physics": "v3",
                "rows": [row("v3", "a" * 64), row("v1", "b" * 64)]})
    _, lines = report.physics_section(str(tmp_path), "a" * 64)
    text = "\n".join(lines)
    assert "this sweep's own row from here" in text
    assert f"| v3 | c | `{'a' * 12}` | 90% |" in text and f"| v1 | c | `{'b' * 12}` |" in text
    _, lines = report.physics_section(str(tmp_path), "c" * 64)
    text = "\n".join(lines)
    assert "own row" not in text
    assert f"its v3 row is a sweep of its own on grid `{'a' * 12}`, not this sweep's" in text
    assert "physics_study.png" not in text  # no figure drawn: none linked
    from experiments import figures
    from experiments.store import read_json

    table = read_json(tmp_path / "physics" / "physics_study.json")
    table["rows"][1]["floor"] = None  # a variant without a fidelity report
    for r, scale in zip(table["rows"], (1.0, 2.0), strict=True):
        r["own"] = {"latent": 0.011 * scale, "outcome": 0.004 * scale}
        r["routed"] = {"latent": 0.012 * scale}
    table["rows"][0]["own_std"] = {"latent": 0.0004, "outcome": None}  # one run: no spread
    made = figures.physics_worlds(table, str(tmp_path / "physics" / "physics_study"))
    assert [os.path.basename(f) for f in made] == ["physics_study.png", "physics_study.pdf"]
    assert all(os.path.getsize(f) > 0 for f in made)
    _, lines = report.physics_section(str(tmp_path), "a" * 64)
    assert "![Final MSE per physics variant](physics/physics_study.png)" in lines


@pytest.mark.parametrize("args, message", [
    (["--variants", "v1,v9"], "unknown physics 'v9'"),
    (["--variants", "v1,v1"], "repeats"),
    (["--variant-dataset", "v1"], "expected VARIANT=PATH"),
    (["--variant-dataset", "v1=/no/such.npz"], "no such file"),
])
def test_physics_study_bad_arguments_give_one_line(args, message, tmp_path, capsys):
    from experiments import physics_study

    assert physics_study.main(["--preset", "tiny", "--out", str(tmp_path / "s"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "s").exists()


def test_set_live_reaches_every_live_variant_and_only_those():
    from experiments import overrides

    tiny = configs.get_preset("tiny")
    p = overrides.apply(tiny, ["live.engine=c", "live.rounds=2"])
    pool, live = p.experiment("live").variants
    assert pool.live is None and (live.live.engine, live.live.rounds) == ("c", 2)
    assert p.experiment("main").variants == tiny.experiment("main").variants
    assert configs.config_hash(live) != configs.config_hash(tiny.experiment("live").variants[1])
    for bad, message in ((["live.engine=warp"], "engine must be 'auto', 'c' or 'mjx'"),
                         (["live.nope=1"], "valid keys at live: proposals, rounds"),
                         (["live=1"], "name a field")):
        with pytest.raises(overrides.OverrideError, match=message) as e:
            overrides.apply(tiny, bad)
        assert "\n" not in str(e.value)


def test_set_runs_sets_every_variant_of_one_experiment_and_only_those():
    from experiments import overrides

    paper = configs.get_preset("paper")
    p = overrides.apply(paper, ["runs.live=8", "runs.epsilon=3"])
    assert [v.n_runs for v in p.experiment("live").variants] == [8, 8]
    assert {v.n_runs for v in p.experiment("epsilon").variants} == {3}
    assert p.experiment("main").variants == paper.experiment("main").variants
    assert p.overrides == ("runs.live=8", "runs.epsilon=3")
    for bad, message in ((["runs.nope=2"], "expected runs.<experiment>=N, experiments: main"),
                         (["runs=2"], "expected runs.<experiment>=N"),
                         (["runs.live=0"], "runs must be >= 1"),
                         (["runs.live=two"], "expected int")):
        with pytest.raises(overrides.OverrideError, match=message) as e:
            overrides.apply(paper, bad)
        assert "\n" not in str(e.value)


def test_set_routing_reaches_every_routed_variant_and_only_those():
    from experiments import overrides

    tiny = configs.get_preset("tiny")
    p = overrides.apply(tiny, ["routing.levels=0", "routing.neighbours=7"])
    (routed,) = p.experiment("routed").variants
    assert (routed.routing.levels, routed.routing.neighbours) == (0, 7)
    assert p.experiment("main").variants == tiny.experiment("main").variants
    for bad, message in ((["routing.levels=1"], "levels must be 0"),
                         (["routing.nope=1"], "valid keys at routing: neighbours, levels"),
                         (["routing=1"], "name a field")):
        with pytest.raises(overrides.OverrideError, match=message) as e:
            overrides.apply(tiny, bad)
        assert "\n" not in str(e.value)


def test_set_reaches_the_base_and_every_variant_that_does_not_sweep_the_field():
    from experiments import overrides

    paper = configs.get_preset("paper")
    p = overrides.apply(paper, ["explore.epsilon=0.5", "explore.hidden=64",
                                "regions.cluster.n_regions=4", "explore.n_regions=4"])
    assert p.explore.epsilon == 0.5 and p.explore.hidden == 64
    assert p.overrides == ("explore.epsilon=0.5", "explore.hidden=64",
                           "regions.cluster.n_regions=4", "explore.n_regions=4")
    eps = {v.name: v.explore for v in p.experiment("epsilon").variants}
    assert {k: e.epsilon for k, e in eps.items()} == {"eps_0": 0.0, "eps_0.5": 0.5,
                                                      "eps_0.7": 0.7, "eps_1": 1.0}
    assert all(e.hidden == 64 for e in eps.values())
    counts = {v.name: v.regions.cluster.n_regions for v in p.experiment("regions").variants}
    assert counts == {f"regions_{n}": n for n in range(2, 8)}  # the sweep keeps its values
    assert p.experiment("main").variants[0].regions.cluster.n_regions == 4
    assert p.experiment("main").variants[0].explore.epsilon == 0.5
    with pytest.raises(overrides.OverrideError, match="makes 4 regions, the exploration "
                                                      "expects 5"):
        overrides.apply(paper, ["regions.cluster.n_regions=4"])
    # a value set to what it was changes no variant's hash
    same = overrides.apply(paper, [f"explore.epsilon={paper.explore.epsilon}"])
    assert cfg_hash_of(same) == cfg_hash_of(paper) != cfg_hash_of(p)


def cfg_hash_of(preset):
    return [configs.config_hash(v) for e in preset.experiments for v in e.variants]


def test_set_parses_by_the_fields_type_and_stage_keys_make_a_custom_world():
    from experiments import overrides
    from mjx_sim import dataset as ds

    tiny = configs.get_preset("tiny")
    p = overrides.apply(tiny, ["scene.gripper.solimp=[0.9, 0.95, 0.002]", "chunk=none",
                               "scene.objects.condim=4", "explore.activation=linear",
                               "cae_image_size=none", "rollout.rest_speed=0.02"])
    stage = overrides.stage_configs(p)
    assert stage.scene.gripper.solimp == (0.9, 0.95, 0.002)
    assert stage.scene.objects.condim == 4 and stage.rollout.rest_speed == 0.02
    assert p.chunk is None and p.cae_image_size is None and p.explore.activation == "linear"
    assert ds.physics_name(stage) == "v3+custom"
    assert ds.physics_name(overrides.stage_configs(tiny)) == "v3"
    for bad, message in [("explore.k=1.5", "expected int"), ("chunk=0", "chunk must be"),
                         ("scene.cone=round", "cone"), ("explore.epsilon", "KEY=VALUE")]:
        with pytest.raises(overrides.OverrideError, match=message):
            overrides.apply(tiny, [bad])


@pytest.mark.parametrize("args, message", [
    (["--set", "explore.epsilonn=0.5"], "valid keys at explore: epsilon, theta"),
    (["--set", "telepathy=1"], "valid keys at the top level: dataset, cae"),
    (["--set", "explore.epsilon=lots"], "explore.epsilon: expected float, got 'lots'"),
    (["--set", "explore.epsilon=1.5"], "epsilon must be in [0, 1]"),
    (["--set", "scene.table_friction=0.7", "--dataset", "x.npz"], "drop one of the two"),
])
def test_bad_set_gives_one_line_and_touches_nothing(args, message, tmp_path, capsys):
    out = tmp_path / "s"
    assert sweep_mod.main(["--preset", "tiny", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


@pytest.mark.slow  # about 9 s
def test_set_is_hashed_recorded_and_reported(tiny_sweep, tmp_path):
    """In a copy of the tiny sweep, --set explore.epochs=2 recomputes the exploration (its key
    changes), reuses dataset, CAE and regions, and is recorded in sweep.json and the report."""
    import shutil

    from experiments import overrides
    from experiments.store import read_json

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    preset = overrides.apply(configs.get_preset("tiny"), ["explore.epochs=2"])
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    summary = sw.run(only="main")
    assert sw.timings["explore"]["reused"] is False
    assert sw.timings["cae"]["reused"] and sw.timings["regions"]["reused"]
    assert read_json(out / "sweep.json")["overrides"] == ["explore.epochs=2"]
    assert summary["overrides"] == ["explore.epochs=2"]
    assert "(`--set`): `explore.epochs=2`" in (out / "report.md").read_text()
    before = tiny_sweep[1]["experiments"]["main"]["main"]["latent"]["mean"]
    assert summary["experiments"]["main"]["main"]["latent"]["mean"] != before


def test_the_chaos_sample_is_the_presets_unless_given(tmp_path):
    from experiments import overrides

    smoke = configs.get_preset("smoke")
    assert smoke.fidelity_sample == 96 and configs.get_preset("paper").fidelity_sample == 512
    assert sweep_mod.Sweep(smoke, str(tmp_path / "a"), log=None).fidelity_sample == 96
    assert sweep_mod.Sweep(smoke, str(tmp_path / "b"), log=None,
                           fidelity_sample=0).fidelity_sample == 0
    assert overrides.apply(smoke, ["fidelity_sample=10"]).fidelity_sample == 10
    with pytest.raises(overrides.OverrideError, match="fidelity_sample must be >= 0"):
        overrides.apply(smoke, ["fidelity_sample=-1"])


def test_figure_formats_are_the_presets_and_checked(tmp_path):
    """Figures are written in the preset's formats (the paper's PNG and PDF, the quick presets'
    PNG); a --set chooses others; a list without png, or an unknown format, is refused."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments import overrides
    from mjx_sim import files

    assert configs.get_preset("paper").figure_formats == ("png", "pdf")
    assert configs.get_preset("smoke").figure_formats == ("png",)
    fig = plt.figure()
    assert [os.path.basename(p) for p in files.save_figure(fig, str(tmp_path / "a"))] == [
        "a.png", "a.pdf"]
    with files.figure_formats(("png", "svg")):
        assert [os.path.basename(p) for p in files.save_figure(fig, str(tmp_path / "b"))] == [
            "b.png", "b.svg"]
    assert [os.path.basename(p) for p in files.save_figure(fig, str(tmp_path / "c"))] == [
        "c.png", "c.pdf"]  # the default again after the block
    plt.close(fig)
    assert overrides.apply(configs.get_preset("smoke"),
                           ['figure_formats=["png", "pdf"]']).figure_formats == ("png", "pdf")
    for bad in ('["pdf"]', '["png", "jpeg"]'):
        with pytest.raises(overrides.OverrideError, match="figure formats must include png"):
            overrides.apply(configs.get_preset("smoke"), [f"figure_formats={bad}"])


def test_live_progress_gives_the_pace_and_time_left():
    from experiments.live import _pace

    assert _pace(10.0, 1, 400) == ", 10 s a step, about 66 min left"
    assert _pace(2.0, 1, 3) == ", 2 s a step, about 4 s left"
    assert _pace(36000.0, 1, 3) == ", 36000 s a step, about 20.0 h left"
    assert _pace(30.0, 12, 12) == ", 2.5 s a step"


@pytest.mark.slow  # about 16 s: a live run killed and resumed
def test_a_killed_live_run_resumes_from_its_checkpoint(tiny_sweep, tmp_path, monkeypatch,
                                                       dies_on_call):
    """The live loop saves its state after every step (checkpoint_s = 0); a run that dies at
    step 3 of 4 resumes after step 2 and ends bit-identical to the uninterrupted run, and the
    checkpoint is removed once the variant's file is written."""
    import shutil

    from mjx_sim import candidates

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    for f in ("live.npz", "live.stage.json"):
        (out / "experiments/live" / f).unlink()
    simulate = candidates.simulate
    preset, lines = configs.get_preset("tiny"), []
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=lines.append)
    sw.live_checkpoint_s = 0.0
    monkeypatch.setattr(candidates, "simulate", dies_on_call(simulate, 3))  # at step 3
    with pytest.raises(RuntimeError, match="killed"):
        sw.run(only="live")
    saved = [p for p in (out / "experiments/live").iterdir() if ".checkpoint-" in p.name]
    assert len(saved) == 1
    monkeypatch.setattr(candidates, "simulate", simulate)
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=lines.append)
    sw.run(only="live")
    assert any("resumed after step 2/4" in line for line in lines)
    assert not saved[0].exists()
    a = read_npz(tiny_sweep[0] / "experiments/live/live.npz")
    b = read_npz(out / "experiments/live/live.npz")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_sweep_killed_while_training_the_cae_resumes_its_training(tiny_sweep, tmp_path,
                                                                    monkeypatch, dies_on_call):
    """The CAE stage saves its training after every epoch (cae_checkpoint_s = 0); a sweep that
    dies in epoch 3 of 3 resumes after epoch 2, writes the uninterrupted sweep's codes bit for
    bit and removes the training checkpoint."""
    import shutil

    from latent.cae import fit as cae_fit

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    shutil.rmtree(out / "cae")
    (out / "cae.stage.json").unlink()
    make = cae_fit.make_cae_trainer
    preset, lines = configs.get_preset("tiny"), []
    trainer = make(preset.cae)
    dying = trainer._replace(train_epoch=dies_on_call(trainer.train_epoch, 3))  # in epoch 3
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=lines.append)
    sw.cae_checkpoint_s = 0.0
    monkeypatch.setattr(cae_fit, "make_cae_trainer", lambda cfg: dying)
    with pytest.raises(RuntimeError, match="killed"):
        sw.run(until="cae")
    assert (out / "cae/training").is_dir() and not (out / "cae.stage.json").exists()
    monkeypatch.setattr(cae_fit, "make_cae_trainer", make)
    sweep_mod.Sweep(preset, str(out), progress=False, log=lines.append).run(until="cae")
    assert "CAE: resuming from the training checkpoint at epoch 2 of 3" in lines
    assert not (out / "cae/training").exists()
    assert json.loads((out / "cae.stage.json").read_text())["resumed_at_epoch"] == 2
    a, b = read_npz(tiny_sweep[0] / "cae/codes.npz"), read_npz(out / "cae/codes.npz")
    for k in ("codes", "loss"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_region_fits_are_recomputed_in_the_batches_the_regions_stage_used(tiny_sweep, tmp_path,
                                                                           monkeypatch):
    """A vmapped fit of another batch of runs may round differently, so the fits behind stored
    labels are recomputed in the stored batches (the stage records them) and cut to the runs
    asked for; the recomputed labels equal the stored ones."""
    import shutil

    from experiments import pipeline

    out = tmp_path / "sweep"
    shutil.copytree(tiny_sweep[0], out)
    preset = configs.get_preset("tiny")
    cfgs = preset.experiment("main").variants[0].regions
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    stored = sw.regions(cfgs, "latent", 3)  # the main runs' 2, then run 2 alone
    key = next(p.name for p in (out / "regions").iterdir() if p.name.endswith(
        "-latent.stage.json"))
    assert json.loads((out / "regions" / key).read_text())["batches"] == [[0, 2], [2, 3]]
    real, calls = pipeline.region_labels, []

    def spy(keys, run_ids, *args, **kw):
        calls.append(list(run_ids))
        return real(keys, run_ids, *args, **kw)

    monkeypatch.setattr(pipeline, "region_labels", spy)
    for n_runs in (1, 3):
        sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
        assert sw.fitted_regions(cfgs, "latent", n_runs) is None  # nothing fitted here yet
        calls.clear()
        labels, fit = sw.region_fit(cfgs, "latent", n_runs)
        assert calls == [list(range(0, 2))] + ([[2]] if n_runs == 3 else [])
        np.testing.assert_array_equal(labels, stored[:n_runs])
        assert len(np.asarray(fit.refits)) == n_runs
        # what the figures take: the fit this process made, cut to the runs asked for, no refit
        again, fit_again = sw.fitted_regions(cfgs, "latent", 1)
        np.testing.assert_array_equal(again, stored[:1])
        assert len(np.asarray(fit_again.refits)) == 1 and calls == [[0, 1]] + (
            [[2]] if n_runs == 3 else [])
    # labels another version stored (here: one changed) cannot be refitted: a one-line error
    from experiments.store import write_npz

    path = out / "regions" / key.replace(".stage.json", ".npz")
    changed = read_npz(path)["labels"].copy()
    changed[1, 0] = (changed[1, 0] + 1) % 3
    write_npz(str(path), {"labels": changed})
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    with pytest.raises(RuntimeError, match=r"\(1 labels, runs 1\).*new directory") as e:
        sw.region_fit(cfgs, "latent", 3)
    assert "\n" not in str(e.value)
