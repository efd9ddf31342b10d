"""The adaptive learning-progress window (ExplorationConfig.theta_mode = "adaptive")."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from im import learning_progress as lp
from im.config import ExplorationConfig
from im.exploration import make_explorer, window_setting
from im.synthetic import IN_DIM as IN
from im.synthetic import OUT_DIM as OUT
from im.synthetic import TOY_CONFIG as FIXED


@pytest.fixture(scope="module")
def pool(toy_pool):
    return toy_pool


def test_trend_slope_hand_computed():
    # the last 4 of [_, _, 1, 3, 5, 7]: slope 2; with count 3 only [3, 5, 7]: still 2
    v = jnp.array([9.0, -9.0, 1.0, 3.0, 5.0, 7.0])
    assert float(lp.trend_slope(v, 4)) == pytest.approx(2.0)
    assert float(lp.trend_slope(v, 3)) == pytest.approx(2.0)
    assert float(lp.trend_slope(v, 100)) == pytest.approx(
        np.polyfit(np.arange(6), np.asarray(v), 1)[0], rel=1e-5)
    assert float(lp.trend_slope(v, 1)) == 0.0  # one point: no trend
    assert float(lp.trend_slope(jnp.array([0.0, 4.0, 2.0]), 2)) == pytest.approx(-2.0)


def test_adapt_window_moves_by_one_within_bounds():
    t = jnp.asarray(16, jnp.int32)
    assert int(lp.adapt_window(t, 0.3, 4, 64)) == 17  # error rising: longer window
    assert int(lp.adapt_window(t, -0.3, 4, 64)) == 15  # falling: shorter
    assert int(lp.adapt_window(t, 0.0, 4, 64)) == 16
    assert int(lp.adapt_window(jnp.asarray(64, jnp.int32), 1.0, 4, 64)) == 64
    assert int(lp.adapt_window(jnp.asarray(4, jnp.int32), -1.0, 4, 64)) == 4


@pytest.mark.slow  # about 16 s: two explorations compiled
def test_window_pinned_to_theta_equals_the_fixed_window(pool):
    """Bounds theta_min = theta_max = theta: the same run, bit for bit, as the fixed window."""
    pinned = dataclasses.replace(FIXED, theta_mode="adaptive", theta_min=3, theta_max=3)
    key = jax.random.key(5)
    _, a, ia = jax.jit(make_explorer(FIXED, IN, OUT).run)(key, *pool)
    _, b, ib = jax.jit(make_explorer(pinned, IN, OUT).run)(key, *pool)
    assert np.all(np.asarray(a.theta) == 3) and np.all(np.asarray(b.theta) == 3)
    for f in ("mse", "region", "lp", "error", "n_used"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)),
                                      err_msg=f)
    assert float(ia) == float(ib)


@pytest.mark.slow  # about 15 s: three explorations compiled
def test_fixed_and_adaptive_windows_share_one_program_and_keep_their_results(pool):
    """Whether the window adapts, and its bounds, are run inputs (`window_setting`): the
    program of a fixed window given an adaptive setting runs the adaptive exploration bit for
    bit, and given none its own fixed one, whose window never moves."""
    from experiments.pipeline import program_config

    adaptive = dataclasses.replace(FIXED, theta_mode="adaptive", theta=4, theta_min=1,
                                   theta_max=8)
    assert program_config(adaptive) == program_config(FIXED)
    key = jax.random.key(5)
    run = jax.jit(make_explorer(FIXED, IN, OUT).run)
    _, shared, ia = run(key, *pool, theta=jnp.int32(4), window=window_setting(adaptive))
    _, own, ib = jax.jit(make_explorer(adaptive, IN, OUT).run)(key, *pool)
    for a, b in zip(jax.tree.leaves(shared), jax.tree.leaves(own), strict=True):
        np.testing.assert_array_equal(a, b)
    assert float(ia) == float(ib)
    assert len(set(np.asarray(shared.theta).tolist())) > 1  # it moved on this problem
    _, fixed, _ = run(key, *pool)
    assert np.all(np.asarray(fixed.theta) == FIXED.theta)
    assert not np.array_equal(np.asarray(fixed.lp), np.asarray(shared.lp))


@pytest.mark.slow  # about 7 s
def test_adaptive_window_moves_and_recomputes_every_regions_lp(pool):
    cfg = dataclasses.replace(FIXED, theta_mode="adaptive", theta_min=1, theta_max=8,
                              theta_trend=4)
    _, rec, _ = jax.jit(make_explorer(cfg, IN, OUT).run)(jax.random.key(5), *pool)
    theta = np.asarray(rec.theta)
    assert theta.min() >= 1 and theta.max() <= 8
    assert np.all(np.abs(np.diff(np.concatenate([[cfg.theta], theta]))) <= 1)
    assert len(set(theta.tolist())) > 1  # it moved on this problem
    # each step's LP of every region is the one its error history gives at that step's window
    errors, regions = np.asarray(rec.error), np.asarray(rec.region)
    hist = [[] for _ in range(cfg.n_regions)]
    for t in range(cfg.steps):
        hist[regions[t]].append(errors[t, regions[t]])
        for r in range(cfg.n_regions):
            e = jnp.asarray(hist[r] + [0.0] * (cfg.steps - len(hist[r])), jnp.float32)
            want = float(lp.learning_progress(e, len(hist[r]), int(theta[t])))
            assert float(rec.lp[t, r]) == pytest.approx(want, abs=1e-6), (t, r)


@pytest.mark.parametrize("kwargs", [
    dict(theta_mode="auto"),
    dict(theta_mode="adaptive", theta_min=0),
    dict(theta_mode="adaptive", theta=16, theta_min=20),
    dict(theta_mode="adaptive", theta=16, theta_max=8),
    dict(theta_trend=1)])
def test_bad_adaptive_settings(kwargs):
    with pytest.raises(ValueError, match="theta"):
        ExplorationConfig(**kwargs)


def test_auto_theta_experiment_in_the_paper_preset():
    from experiments import configs

    e = configs.get_preset("paper").experiment("auto_theta")
    fixed = [v for v in e.variants if v.explore.theta_mode == "fixed"]
    assert [v.explore.theta for v in fixed] == [4, 16, 64]
    (adaptive,) = [v for v in e.variants if v.explore.theta_mode == "adaptive"]
    assert (adaptive.explore.theta_min, adaptive.explore.theta, adaptive.explore.theta_max) == (
        4, 16, 64)
    assert all(v.n_runs == 30 and v.methods == configs.THREE_METHODS for v in e.variants)
    assert "window" in e.analyses
    # its variants hash apart; a fixed window hashes without the new fields, as stored
    # results from before they existed did
    assert len({configs.config_hash(v) for v in e.variants}) == len(e.variants)
    hashed = configs._hashed_fields(fixed[1].explore)
    assert not {"theta_mode", "theta_min", "theta_max", "theta_trend"} & set(hashed)
    # fixed and adaptive windows run in one program, so the experiment is one batch
    from experiments.pipeline import program_config

    assert len({program_config(v.explore) for v in e.variants}) == 1


@pytest.mark.slow  # about 15 s: two explorations compiled
def test_explore_parts_record_the_window_of_adaptive_variants_only():
    from experiments import pipeline

    rng = np.random.default_rng(0)
    n = 400
    scaled = tuple(rng.random((n, d)).astype(np.float32) for d in (8, 5, 5))
    pool = pipeline.Pool(np.arange(n), *scaled, scaled)
    labels = {"random": rng.integers(0, 3, (2, n))}
    tests = rng.random((2, n)) < 0.2
    small = dataclasses.replace(FIXED, n_regions=3, steps=6, k=4, initial_samples=8)
    keys = pipeline.RunKeys(0)
    fixed = pipeline.explore_methods(small, pool, labels, tests, keys, "s")["random"]
    adaptive = pipeline.explore_methods(dataclasses.replace(
        small, theta_mode="adaptive", theta_min=1, theta_max=5), pool, labels, tests, keys,
        "s")["random"]
    assert "theta" not in fixed and adaptive["theta"].shape == (2, 6)
    assert set(fixed) | {"theta"} == set(adaptive)



def test_window_analysis_figure_and_report_lines(tmp_path):
    """The auto_theta experiment's own analysis on made-up results: the window's late mean
    and range per adaptive variant, its figure, and the report's line; fixed variants
    (no recorded window) are skipped."""
    from experiments import analysis, configs, figures, report

    e = configs.get_preset("smoke").experiment("auto_theta")
    theta = np.array([[3, 4, 5, 6, 6, 6, 5, 4, 4, 4, 4, 4],
                      [3, 2, 1, 1, 1, 2, 3, 4, 5, 6, 6, 6]])
    rng = np.random.default_rng(0)
    finals = {v.name: rng.normal(1.0 + i, 0.1, 2) for i, v in enumerate(e.variants)}
    results = {v.name: {m: {"mse": np.c_[np.ones((2, 11)), finals[v.name]]}
                        | ({"theta": theta} if v.name == "theta_adaptive" else {})
                        for m in v.methods} for v in e.variants}
    windows = analysis._windows(e, results)
    assert list(windows) == ["theta_adaptive"]
    w = windows["theta_adaptive"]["latent"]
    assert w["late_mean"] == pytest.approx(5.0) and (w["min"], w["max"]) == (1, 6)
    assert w["mean_by_step"][0] == 3.0 and w["late_std"] == pytest.approx(np.std([4, 6],
                                                                                  ddof=1))
    made = figures.window_curves({"latent": theta}, str(tmp_path / "w"), "t", bounds=(1, 6))
    assert (tmp_path / "w.png").stat().st_size > 0 and made
    # the final MSE against each fixed window: the difference of means, Welch's p
    from scipy import stats as sp_stats

    fixed = [v.name for v in e.variants if v.name != "theta_adaptive"]
    assert list(w["against_fixed"]) == fixed
    for f in fixed:
        a, b = finals["theta_adaptive"], finals[f]
        assert w["against_fixed"][f]["diff"] == pytest.approx(a.mean() - b.mean())
        assert w["against_fixed"][f]["p"] == pytest.approx(
            sp_stats.ttest_ind(a, b, equal_var=False).pvalue)
    stats = {"variants": {v.name: {"label": v.label} for v in e.variants}, "window": windows}
    lines = report._window_lines("auto_theta", stats)
    assert "LatentIM 5.0 ± 1.4 (1-6)" in lines[0]
    c = w["against_fixed"][fixed[0]]
    assert lines[2].startswith("Final MSE, adaptive theta in [1, 6] minus each fixed window")
    assert f"theta = 1 {c['diff']:+.5f} (p = {c['p']:.2g})" in lines[2]
    assert lines[4] == "![window](figures/auto_theta_theta_adaptive.png)"
