"""The live exploration compiled whole (experiments.live_scan, LiveConfig.loop = "scan") on the
CPU: the tiny preset's live variant with MJX inside the step. The hand's moves are cut short
(a reach that ends before the object, as in test_candidates' MJX test), so that the CPU
simulates a step in seconds; what is tested is the loop, not the physics."""

import dataclasses

import numpy as np
import pytest

from experiments import configs, live, live_scan, overrides, store
from experiments import sweep as sweep_mod

# the tests of the scan itself: about 5 min on 2 cores, one scan compiled, MJX on the CPU
slow = pytest.mark.slow

SCAN = ["live.engine=mjx", "live.loop=scan"]


@pytest.fixture(scope="module")
def scan_sweep(tmp_path_factory):
    """The tiny sweep with its live variant on the compiled loop; the world's moves short."""
    mp = pytest.MonkeyPatch()
    real = live.world_configs

    def short_world(sweep):
        cfgs = real(sweep)
        return dataclasses.replace(cfgs, action=dataclasses.replace(
            cfgs.action, reach_time=0.04, enclose_time=0.0, withdraw_time=0.04,
            settle_time=0.04, slow_descent=0.0, slow_lift=0.0))

    mp.setattr(live, "world_configs", short_world)
    preset = overrides.apply(configs.get_preset("tiny"), SCAN)
    out = tmp_path_factory.mktemp("scan") / "sweep"
    sw = sweep_mod.Sweep(preset, str(out), progress=False, log=None)
    sw.live_scan_steps = 2  # two scans of the 4 steps: a checkpoint between them
    sw.run(only="live")
    yield sw, preset
    mp.undo()


def _run(sw, preset, **kw):
    v = preset.experiment("live").variants[1]
    return live.run_live(sw, v, v.live, v.key_stream or "explore/live/live", scan_steps=2, **kw)


def _run_with(scan_sweep, setting: str):
    """The tiny scan preset's live loop with one more --set `setting`, in scan_sweep's
    directory (its dataset, CAE and regions reused)."""
    sw, _ = scan_sweep
    preset = overrides.apply(configs.get_preset("tiny"), [*SCAN, setting])
    return _run(sweep_mod.Sweep(preset, sw.dir.root, progress=False, log=None), preset)


@slow
def test_the_scan_loop_records_what_it_kept_and_simulated(scan_sweep):
    sw, preset = scan_sweep
    v = preset.experiment("live").variants[1]
    assert live.resolve_loop(v.live) == "scan"
    res = store.unflatten(sweep_mod.read_npz(sw.dir.path("experiments/live/live.npz")))
    pool = store.unflatten(sweep_mod.read_npz(sw.dir.path("experiments/live/pool.npz")))
    k, rounds = v.explore.k, v.live.rounds
    assert list(res) == list(v.methods)
    for m, r in res.items():
        kept, sim = r["kept"], r["simulated"]
        assert kept.shape == (v.n_runs, v.explore.steps) and kept.max() <= k
        np.testing.assert_array_equal(np.diff(sim, axis=1, prepend=0), kept)
        used = np.diff(r["n_used"], axis=1)
        assert np.all(used <= kept[:, 1:]) and np.all(used >= 0)
        assert np.all(r["filed_as_routed"] <= kept)
        assert np.all((r["rounds"] >= 1) & (r["rounds"] <= rounds))
        assert np.all(r["rounds"][kept < k] == rounds)
        np.testing.assert_array_equal(r["initial_mse"], pool[m]["initial_mse"])
        assert np.isfinite(r["mse"]).all() and np.isfinite(r["final_routed_mse"]).all()
    assert sum(r["kept"].sum() for r in res.values()) > 0
    # what XLA reserves for the compiled scan is recorded beside its seconds
    memory = sw.live_timings["scan_memory_bytes"]
    assert set(memory) == {"temp", "argument", "output"} and memory["argument"] > 0
    assert sw.live_timings["scan_compile"] > 0 and sw.live_timings["loop"] == "scan"


@slow
def test_the_scan_loop_is_deterministic_and_resumes_bit_identical(scan_sweep, tmp_path,
                                                                 monkeypatch, dies_on_call):
    """The same seed gives the same runs; a loop killed in its second scan resumes from the
    checkpoint saved after the first and ends as the uninterrupted one."""
    sw, preset = scan_sweep
    stored = store.unflatten(sweep_mod.read_npz(sw.dir.path("experiments/live/live.npz")))
    again = _run(sw, preset)
    for m in stored:
        for f in stored[m]:
            np.testing.assert_array_equal(again[m][f], stored[m][f], err_msg=f"{m}/{f}")
    real = live_scan.as_numpy
    saved = str(tmp_path / "checkpoint")
    monkeypatch.setattr(live_scan, "as_numpy", dies_on_call(real, 2))  # in scan 2
    with pytest.raises(RuntimeError, match="killed"):
        _run(sw, preset, checkpoint=saved, checkpoint_s=0.0)
    monkeypatch.setattr(live_scan, "as_numpy", real)
    lines, records, timings = [], [], {}
    resumed = _run(sw, preset, checkpoint=saved, checkpoint_s=0.0, log=lines.append,
                   progress=records.append, timings=timings)
    assert any("resumed after step 2/4" in line for line in lines)
    # its progress counts the steps and interactions of this call alone, after each scan
    (last,) = records
    kept = np.concatenate([r["kept"] for r in stored.values()])
    assert last["steps_done"] == 4 and last["steps_timed"] == 2 and last["loop"] == "scan"
    assert last["simulated"] == kept[:, 2:].sum() and last["scan_run"] > 0
    assert timings["simulated"] == last["simulated"]  # the rate's count matches its clock
    for m in stored:
        for f in stored[m]:
            np.testing.assert_array_equal(resumed[m][f], stored[m][f], err_msg=f"{m}/{f}")


def test_scan_settings_that_cannot_run_are_one_line_errors():
    with pytest.raises(ValueError, match="loop must be 'auto', 'host' or 'scan'"):
        configs.LiveConfig(loop="gpu")
    with pytest.raises(ValueError, match="live.engine=mjx") as e:
        live.resolve_loop(configs.LiveConfig(engine="c", loop="scan"))
    assert "\n" not in str(e.value)
    assert live.resolve_loop(configs.LiveConfig(engine="c")) == "host"
    assert live.resolve_loop(configs.LiveConfig(engine="mjx")) == "scan"
    assert live.resolve_loop(configs.LiveConfig(engine="mjx", loop="host")) == "host"
    assert live_scan.scan_length(400, 25) == 25 and live_scan.scan_length(12, 5) == 4
    # a third of a step's candidates, in multiples of 8: the paper's 5 x 40 runs x 16
    assert live_scan.default_sim_chunk(3200) == 1072 and live_scan.default_sim_chunk(20) == 8
    with pytest.raises(ValueError, match="scan_steps must be"):
        live_scan.scan_length(4, 0)


def test_candidates_encoded_at_once_keep_the_cae_activation_within_its_budget():
    from latent.cae import CAEConfig

    paper, smoke = configs.get_preset("paper").cae, configs.get_preset("smoke").cae
    # the paper CAE's first layer: 128 x 128 x 512 float32 = 32 MiB a candidate, so one run's 64
    assert live_scan.candidates_at_once(paper, 64) == 64
    n = live_scan.candidates_at_once(paper, 16)
    assert n == 64 and n * 128 * 128 * 512 * 4 <= live_scan.ENCODE_BYTES
    # narrow CAEs are bounded by PROPOSALS_AT_ONCE, in whole runs
    assert live_scan.candidates_at_once(smoke, 64) == live_scan.PROPOSALS_AT_ONCE
    assert live_scan.candidates_at_once(smoke, 100) == 1000
    # a run's proposals are never split, even past the budget
    wide = CAEConfig(channels=(4096, 8), image_size=256)
    assert live_scan.candidates_at_once(wide, 64) == 64


def _trace_renders(monkeypatch) -> list:
    """The shapes of the candidates every renderer the scan builds is traced with."""
    traced = []
    real = live_scan.live_world.make_renderer

    def recording(cfgs):
        render = real(cfgs)

        def wrapped(c):
            traced.append(c.r_path.shape)
            return render(c)

        return wrapped

    monkeypatch.setattr(live_scan.live_world, "make_renderer", recording)
    return traced


@slow
def test_the_scan_loop_renders_only_the_shared_objects(scan_sweep, monkeypatch):
    """LiveConfig.objects = 2 on the compiled loop: the renderer is traced for two objects a
    run, and every step still simulates exactly what it kept."""
    traced = _trace_renders(monkeypatch)
    res = _run_with(scan_sweep, "live.objects=2")
    assert traced and all(s == (2,) for s in traced)
    for r in res.values():
        np.testing.assert_array_equal(np.diff(r["simulated"], axis=1, prepend=0), r["kept"])
        assert np.isfinite(r["mse"]).all()


@slow
def test_the_scan_loop_on_object_levels_renders_nothing(scan_sweep, monkeypatch):
    """LiveConfig.object_levels = 8 on the compiled loop: the step looks the codes up (no
    renderer traced), and every step still simulates exactly what it kept."""
    traced = _trace_renders(monkeypatch)
    res = _run_with(scan_sweep, "live.object_levels=8")
    assert traced == []
    for r in res.values():
        np.testing.assert_array_equal(np.diff(r["simulated"], axis=1, prepend=0), r["kept"])
        assert r["kept"].sum() > 0 and np.isfinite(r["mse"]).all()


@slow
def test_skipping_the_runs_no_longer_short_changes_no_result(scan_sweep, monkeypatch):
    """The proposal rounds render, encode and route only blocks of runs still short of kappa
    (`live_scan.map_short_runs`): the loop's results equal those of rounds that compute every
    run's proposals."""
    import jax

    sw, preset = scan_sweep
    stored = store.unflatten(sweep_mod.read_npz(sw.dir.path("experiments/live/live.npz")))
    monkeypatch.setattr(live_scan, "map_short_runs",
                        lambda fn, xs, short, b: jax.lax.map(fn, xs, batch_size=b))
    every = _run(sw, preset)
    assert any((r["rounds"] > 1).any() for r in stored.values())  # some rounds skipped runs
    for m in stored:
        for f in stored[m]:
            np.testing.assert_array_equal(every[m][f], stored[m][f], err_msg=f"{m}/{f}")


def test_map_short_runs_computes_only_blocks_with_a_short_run():
    """As lax.map in blocks of batch_size (the rest in one), zeros for blocks of runs none of
    which is short, whose rows are never computed."""
    import jax
    import jax.numpy as jnp

    rows = []

    def fn(a):
        x, y = a
        jax.debug.callback(lambda v: rows.append(np.asarray(v).copy()), x[0, 0])
        return {"sum": jnp.tanh(x @ y).sum(), "twice": x * 2.0}

    rng = np.random.default_rng(0)
    xs = (jnp.asarray(rng.normal(size=(7, 3, 4)), jnp.float32),
          jnp.asarray(rng.normal(size=(7, 4, 5)), jnp.float32))
    ref = jax.lax.map(fn, xs, batch_size=3)
    run = jax.jit(lambda xs, short: live_scan.map_short_runs(fn, xs, short, 3))
    for short in ([0, 0, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1], [1] * 7, [0] * 7):
        short = np.asarray(short, bool)
        blocks = np.repeat([short[i:i + 3].any() for i in range(0, 7, 3)], 3)[:7]
        rows.clear()
        got = jax.block_until_ready(run(xs, short))
        for key in ref:
            np.testing.assert_array_equal(np.asarray(got[key])[blocks],
                                          np.asarray(ref[key])[blocks])
            assert not np.asarray(got[key])[~blocks].any()
        computed = np.asarray(xs[0])[blocks, 0, 0]
        assert sorted(map(float, rows)) == sorted(map(float, computed))
