"""experiments.statistics: the paper's ANOVA / post-hoc, Kruskal-Wallis / Mann-Whitney and tables.

Small synthetic data with fixed seeds; the reference values come from scipy and pingouin called
directly, or from hand computation.
"""

import json
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
from scipy import stats as sps

from experiments import statistics as st


def _pair(result, a, b):
    return next(r for r in result["pairwise"] if (r["a"], r["b"]) == (a, b))


def _strict_json_roundtrip(obj):
    """Dump without NaN/inf (strict JSON) and check nothing is lost."""
    text = json.dumps(obj, allow_nan=False)
    assert json.loads(text) == obj
    return text


# ----------------------------------------------------------------------------------- stars


@pytest.mark.parametrize("p, expected", [
    (0.0, "***"), (0.00099, "***"), (0.001, "**"), (0.0099, "**"), (0.01, "*"), (0.0499, "*"),
    (0.05, "ns"), (0.5, "ns"), (1.0, "ns"),
])
def test_stars_thresholds(p, expected):
    assert st.stars(p) == expected


def test_stars_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        st.stars(float("nan"))


# ----------------------------------------------------------------------------- compare_groups


def test_compare_groups_different_means():
    rng = np.random.default_rng(0)
    groups = {"latent": rng.normal(0.0, 1.0, 30), "outcome": rng.normal(2.0, 1.0, 30),
              "random": rng.normal(4.0, 1.0, 30)}
    res = st.compare_groups(groups)
    assert (res["df_between"], res["df_within"]) == (2, 87)  # the paper's F(2, 87) for N = 30
    assert res["p"] < 0.001 and res["stars"] == "***"
    assert [(r["a"], r["b"]) for r in res["pairwise"]] == [
        ("latent", "outcome"), ("latent", "random"), ("outcome", "random")]
    for row in res["pairwise"]:
        assert row["p"] < 0.001 and row["stars"] == "***"
        assert row["mean_diff"] < 0  # every earlier group has the lower mean
        assert row["mean_diff"] == pytest.approx(
            groups[row["a"]].mean() - groups[row["b"]].mean())
    assert res["degenerate"] is None


def test_compare_groups_same_distribution():
    rng = np.random.default_rng(1)
    groups = {name: rng.normal(0.0, 1.0, 30) for name in ("a", "b", "c")}
    res = st.compare_groups(groups)
    assert res["p"] > 0.05 and res["stars"] == "ns"
    assert all(r["p"] > 0.05 for r in res["pairwise"])


def test_anova_f_matches_hand_computation():
    groups = {"a": [1.0, 2.0, 3.0], "b": [4.0, 5.0, 6.0], "c": [7.0, 8.0, 9.0, 10.0]}
    # means 2, 5, 8.5; grand mean 5.5
    ss_between = 3 * 3.5**2 + 3 * 0.5**2 + 4 * 3.0**2  # 73.5
    ss_within = 2.0 + 2.0 + (2.25 + 0.25 + 0.25 + 2.25)  # 9.0
    f_hand = (ss_between / 2) / (ss_within / 7)
    res = st.compare_groups(groups)
    assert res["F"] == pytest.approx(f_hand, rel=1e-12)
    assert res["F"] == pytest.approx(28.583333333333, rel=1e-9)
    assert res["p"] == pytest.approx(sps.f.sf(f_hand, 2, 7), rel=1e-9)
    assert (res["df_between"], res["df_within"]) == (2, 7)


def test_equal_variances_use_tukey_matching_scipy():
    rng = np.random.default_rng(2)
    values = [rng.normal(m, 1.0, 25) for m in (0.0, 0.5, 1.2)]
    res = st.compare_groups(dict(zip("xyz", values, strict=True)))
    assert res["levene_p"] >= 0.05
    assert res["levene_p"] == pytest.approx(sps.levene(*values).pvalue)
    assert res["post_hoc"] == "tukey"
    ref = sps.tukey_hsd(*values)
    for (i, j), row in zip([(0, 1), (0, 2), (1, 2)], res["pairwise"], strict=True):
        assert row["p"] == pytest.approx(ref.pvalue[i, j], rel=1e-9, abs=1e-12)
        assert row["mean_diff"] == pytest.approx(ref.statistic[i, j], rel=1e-12)
    assert any(r["p"] < 0.05 for r in res["pairwise"])  # not a vacuous all-ns comparison


def test_unequal_variances_use_games_howell_matching_pingouin():
    import pandas as pd
    import pingouin

    rng = np.random.default_rng(3)
    # names not in alphabetical order: pingouin's own (sorted) pair order must be mapped back
    names = ["zeta", "alpha", "mid"]
    values = [rng.normal(0.0, 0.1, 30), rng.normal(0.3, 1.0, 30), rng.normal(2.0, 4.0, 30)]
    res = st.compare_groups(dict(zip(names, values, strict=True)))
    assert res["levene_p"] < 0.05
    assert res["post_hoc"] == "games-howell"
    data = pd.DataFrame({"y": np.concatenate(values), "g": np.repeat(names, 30)})
    table = pingouin.pairwise_gameshowell(data=data, dv="y", between="g")
    ref = {frozenset((a, b)): p for a, b, p in zip(table["A"], table["B"], table["pval"],
                                                   strict=True)}
    assert len(res["pairwise"]) == 3
    for row in res["pairwise"]:
        assert row["p"] == pytest.approx(ref[frozenset((row["a"], row["b"]))], rel=1e-9)
    row = _pair(res, "zeta", "alpha")
    assert row["mean_diff"] == pytest.approx(values[0].mean() - values[1].mean())


# ------------------------------------------------------------------------- degenerate inputs


def test_degenerate_group_counts_raise():
    with pytest.raises(ValueError, match="at least 2 groups"):
        st.compare_groups({"only": np.arange(5.0)})
    with pytest.raises(ValueError, match="'tiny'"):
        st.compare_groups({"a": np.arange(5.0), "tiny": np.array([1.0])})
    with pytest.raises(ValueError, match="'bad'"):
        st.compare_groups({"a": np.arange(5.0), "bad": np.array([1.0, np.nan, 2.0])})
    with pytest.raises(ValueError, match="'flat'"):
        st.per_step_tests({"a": np.zeros((3, 4)), "flat": np.zeros(4)})


def test_all_equal_groups_give_p_one_without_warnings():
    groups = {"a": np.full(10, 0.25), "b": np.full(10, 0.25), "c": np.full(12, 0.25)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = st.compare_groups(groups)
    assert res["degenerate"] == "all_equal"
    assert (res["F"], res["p"], res["levene_p"]) == (0.0, 1.0, 1.0)
    assert res["post_hoc"] == "none"
    assert [r["p"] for r in res["pairwise"]] == [1.0, 1.0, 1.0]
    assert [r["mean_diff"] for r in res["pairwise"]] == [0.0, 0.0, 0.0]
    _strict_json_roundtrip(res)


def test_constant_but_different_groups():
    groups = {"a": np.full(5, 1.0), "b": np.full(5, 2.0), "c": np.full(5, 1.0)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = st.compare_groups(groups)
    assert res["degenerate"] == "zero_within_variance"
    assert res["F"] == math.inf and res["p"] == 0.0 and res["post_hoc"] == "none"
    assert [r["p"] for r in res["pairwise"]] == [0.0, 1.0, 0.0]  # a-b, a-c, b-c
    json.dumps(res)  # F = inf is written as Infinity


def test_two_constant_groups_under_games_howell():
    rng = np.random.default_rng(4)
    groups = {"a": np.full(20, 1.0), "b": np.full(20, 3.0), "noisy": rng.normal(2.0, 3.0, 20)}
    res = st.compare_groups(groups)
    assert res["post_hoc"] == "games-howell"
    assert res["degenerate"] == "constant_pairs"
    assert _pair(res, "a", "b")["p"] == 0.0
    for row in res["pairwise"]:
        assert 0.0 <= row["p"] <= 1.0
    assert np.isfinite(res["F"]) and 0.0 < res["p"] < 1.0


def test_undefined_levene_counts_as_equal_variances():
    # groups of two with equal ranges: every |x - median| is 0.5, scipy's Levene p is NaN
    values = [[0.0, 1.0], [5.0, 6.0], [2.0, 3.0]]
    with np.errstate(invalid="ignore"):
        assert math.isnan(sps.levene(*values).pvalue)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the module handles it quietly
        res = st.compare_groups(dict(zip("abc", values, strict=True)))
    assert res["levene_p"] == 1.0 and res["post_hoc"] == "tukey"
    ref = sps.tukey_hsd(*values).pvalue
    assert [r["p"] for r in res["pairwise"]] == pytest.approx([ref[0, 1], ref[0, 2], ref[1, 2]])


# ----------------------------------------------------------------------------- per-step tests


def _fake_steps(ps, steps=None):
    """A per_step_tests-shaped result with the given post-hoc p-values of the pair (x, y)."""
    return {"groups": ["x", "y"], "steps": list(range(len(ps))) if steps is None else steps,
            "results": [{"pairwise": [{"a": "x", "b": "y", "mean_diff": 0.0, "p": p,
                                       "stars": st.stars(p)}]} for p in ps]}


def test_first_step_significant_after_needs_significance_to_the_end():
    assert st.first_step_significant_after(_fake_steps([1e-4, 0.5, 1e-4, 1e-4]), "x", "y") == 2
    assert st.first_step_significant_after(_fake_steps([1e-4, 1e-4, 0.002]), "x", "y") is None
    assert st.first_step_significant_after(_fake_steps([1e-4, 1e-4, 0.002]), "y", "x",
                                           alpha=0.01) == 0
    assert st.first_step_significant_after(_fake_steps([0.5, 1e-4], [50, 60]), "x", "y") == 60
    assert st.first_step_significant_after(_fake_steps([0.5, 0.001]), "x", "y") is None  # strict


def _separating_curves(seed=5, n_runs=20, n_steps=40, split=10):
    """latent == twin in distribution throughout; outcome equals them until `split`, then 1.0
    higher (noise sd 0.2): latent vs outcome is significant from `split` on."""
    rng = np.random.default_rng(seed)
    base = np.linspace(1.0, 0.2, n_steps)
    gap = np.where(np.arange(n_steps) >= split, 1.0, 0.0)
    return {
        "latent": base + rng.normal(0, 0.2, (n_runs, n_steps)),
        "outcome": base + gap + rng.normal(0, 0.2, (n_runs, n_steps)),
        "twin": base + rng.normal(0, 0.2, (n_runs, n_steps)),
    }


def test_first_step_significant_after_separation():
    curves = _separating_curves()
    res = st.per_step_tests(curves)
    assert res["steps"] == list(range(40)) and len(res["results"]) == 40
    assert st.first_step_significant_after(res, "latent", "outcome") == 10
    assert st.first_step_significant_after(res, "outcome", "latent") == 10
    assert st.first_step_significant_after(res, "latent", "twin") is None
    with pytest.raises(ValueError, match="no pair"):
        st.first_step_significant_after(res, "latent", "nobody")
    late = _pair(res["results"][-1], "latent", "outcome")
    assert late["mean_diff"] < 0 and late["p"] < 0.001
    sub = st.per_step_tests(curves, steps=range(0, 40, 5))
    assert sub["steps"] == [0, 5, 10, 15, 20, 25, 30, 35]
    assert st.first_step_significant_after(sub, "latent", "outcome") == 10
    _strict_json_roundtrip(sub)


def test_per_step_matches_scipy_and_pingouin_column_by_column():
    import pandas as pd
    import pingouin

    rng = np.random.default_rng(6)
    n_runs, n_steps = 15, 4
    spread = np.array([1.0, 1.0, 8.0, 1.0])  # step 2: very unequal variances
    curves = {"a": rng.normal(0.0, 1.0, (n_runs, n_steps)),
              "b": rng.normal(0.8, 1.0, (n_runs, n_steps)),
              "c": rng.normal(0.4, spread, (n_runs + 3, n_steps))}  # unequal run counts
    res = st.per_step_tests(curves)
    assert [r["post_hoc"] for r in res["results"]] == [
        "tukey", "tukey", "games-howell", "tukey"]
    for t, r in zip(res["steps"], res["results"], strict=True):
        cols = [v[:, t] for v in curves.values()]
        anova, levene = sps.f_oneway(*cols), sps.levene(*cols)
        assert r["F"] == pytest.approx(anova.statistic, rel=1e-10)
        assert r["p"] == pytest.approx(anova.pvalue, rel=1e-10)
        assert r["levene_p"] == pytest.approx(levene.pvalue, rel=1e-10)
        assert (r["df_between"], r["df_within"]) == (2, 3 * n_runs + 3 - 3)
        if r["post_hoc"] == "tukey":
            ref = sps.tukey_hsd(*cols).pvalue
            expected = [ref[0, 1], ref[0, 2], ref[1, 2]]
        else:
            data = pd.DataFrame({"y": np.concatenate(cols),
                                 "g": np.repeat(list("abc"), [len(c) for c in cols])})
            table = pingouin.pairwise_gameshowell(data=data, dv="y", between="g")
            expected = list(table["pval"])  # pairs a-b, a-c, b-c
        assert [x["p"] for x in r["pairwise"]] == pytest.approx(expected, rel=1e-9)
        means = [c.mean() for c in cols]
        assert [x["mean_diff"] for x in r["pairwise"]] == pytest.approx(
            [means[0] - means[1], means[0] - means[2], means[1] - means[2]], rel=1e-12)
    single = st.compare_groups({k: v[:, 2] for k, v in curves.items()})
    assert single == res["results"][2]


def test_per_step_workers_give_same_results():
    curves = _separating_curves(n_steps=6, split=3)
    one = st.per_step_tests(curves)
    two = st.per_step_tests(curves, workers=2)
    assert one == two


def test_per_step_rejects_bad_steps_and_lengths():
    curves = _separating_curves(n_steps=5)
    with pytest.raises(ValueError, match="out of range"):
        st.per_step_tests(curves, steps=[0, 5])
    curves["latent"] = curves["latent"][:, :4]
    with pytest.raises(ValueError, match="different numbers of steps"):
        st.per_step_tests(curves)


# -------------------------------------------------------------------------------- smoothing


def _smooth_loop(x, window, axis):
    x = np.moveaxis(np.asarray(x, float), axis, 0)
    out = np.empty_like(x)
    for t in range(x.shape[0]):
        out[t] = x[max(0, t - window + 1):t + 1].mean(axis=0)
    return np.moveaxis(out, 0, axis)


@pytest.mark.parametrize("shape, window", [((50,), 16), ((3, 50), 16), ((3, 50, 2), 16),
                                           ((2, 10, 3), 25), ((4, 30), 1), ((4, 30), 7)])
def test_smooth_matches_loop(shape, window):
    x = np.random.default_rng(7).normal(size=shape)
    axis = 0 if len(shape) == 1 else 1
    y = st.smooth(x, window)
    assert y.shape == x.shape
    np.testing.assert_allclose(y, _smooth_loop(x, window, axis), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(st.smooth(x, window, axis=axis), y)


def test_smooth_is_trailing_and_checks_window():
    x = np.zeros(10)
    x[5] = 16.0
    y = st.smooth(x, 4)
    assert np.all(y[:5] == 0.0)  # no look-ahead
    np.testing.assert_allclose(y[5:9], 4.0)
    assert y[9] == 0.0
    with pytest.raises(ValueError, match="window"):
        st.smooth(x, 0)


# ------------------------------------------------------------------------ exploration order


def _lp(seed=8, n_runs=20, n_steps=200):
    """R2 leads inside t = [0, 139], R3 after it; R1 stays low."""
    rng = np.random.default_rng(seed)
    lp = rng.normal(0.0, 0.05, (n_runs, n_steps, 3))
    t = np.arange(n_steps)
    lp[:, :, 1] += np.where(t < 140, 0.5, 0.0)
    lp[:, :, 2] += np.where(t >= 140, 0.8, 0.1)
    return lp


def test_exploration_order_ranks_and_matches_scipy():
    lp = _lp()
    res = st.exploration_order(lp)
    assert res["regions"] == ["R1", "R2", "R3"]
    assert res["window"] == [0, 139]
    assert [r["region"] for r in res["ranking"]] == ["R2", "R3", "R1"]
    pooled = [lp[:, 0:140, k].ravel() for k in range(3)]
    ref = sps.kruskal(*pooled)
    kw = res["kruskal"]
    assert kw["H"] == pytest.approx(ref.statistic, rel=1e-12)
    assert kw["p"] == pytest.approx(ref.pvalue, rel=1e-9, abs=1e-300)
    assert (kw["df"], kw["n_per_region"], kw["degenerate"]) == (2, 20 * 140, False)
    assert res["ranking"][0]["mean_lp"] == pytest.approx(pooled[1].mean())
    assert [p["t"] for p in res["points"]] == [28, 56, 83, 111]
    smoothed = st.smooth(lp, 16)
    for point in res["points"]:
        values = smoothed[:, point["t"], :]
        row = next(r for r in point["pairs"] if (r["a"], r["b"]) == ("R1", "R2"))
        assert row["greater"] == "R2" and row["p"] < 0.001 and row["stars"] == "***"
        mw = sps.mannwhitneyu(values[:, 0], values[:, 1], alternative="two-sided")
        assert row["U"] == mw.statistic and row["p"] == pytest.approx(mw.pvalue)
    _strict_json_roundtrip(res)


def test_exploration_order_options():
    lp = _lp(n_steps=100)
    cfg = st.StatsConfig(kruskal_smoothed=True)
    res = st.exploration_order(lp, cfg, points=[99, 150 - 60], region_names=["a", "b", "c"])
    assert res["window"] == [0, 99]  # clipped to the run length
    pooled = [st.smooth(lp, 16)[:, :100, k].ravel() for k in range(3)]
    assert res["kruskal"]["H"] == pytest.approx(sps.kruskal(*pooled).statistic, rel=1e-12)
    assert res["kruskal"]["smoothed"] is True
    assert [p["t"] for p in res["points"]] == [99, 90]
    assert res["ranking"][0]["region"] == "b"
    with pytest.raises(ValueError, match="out of range"):
        st.exploration_order(lp, points=[100])
    with pytest.raises(ValueError, match="region names"):
        st.exploration_order(lp, region_names=["a", "b"])
    with pytest.raises(ValueError, match="starts after"):
        st.exploration_order(lp, st.StatsConfig(lp_window=(100, 139)))


def test_exploration_order_constant_lp():
    lp = np.zeros((6, 50, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = st.exploration_order(lp)
    kw = res["kruskal"]
    assert (kw["H"], kw["p"], kw["degenerate"]) == (0.0, 1.0, True)
    for point in res["points"]:
        for row in point["pairs"]:
            assert row["p"] == 1.0 and row["greater"] is None
    _strict_json_roundtrip(res)


# ----------------------------------------------------------------------------------- tables


def test_summary_table_and_markdown():
    rng = np.random.default_rng(9)
    finals = {"latent": rng.normal(0.0068, 0.0002, 40), "outcome": rng.normal(0.0092, 0.0003, 40),
              "random": rng.normal(0.0118, 0.0002, 40)}
    rows = st.summary_table(finals)
    assert [r["method"] for r in rows] == ["latent", "outcome", "random"]
    for row in rows:
        v = finals[row["method"]]
        assert row["mean"] == pytest.approx(v.mean())
        assert row["std"] == pytest.approx(v.std(ddof=1))
        assert row["std"] != pytest.approx(v.std(ddof=0), rel=1e-6)
        assert row["n"] == 40
    _strict_json_roundtrip(rows)

    cmp = st.compare_groups(finals)
    text = st.format_table_markdown(rows, cmp)
    lines = text.strip().splitlines()
    assert lines[0] == "| method | mean | std (ddof=1) | n | mean - mean(latent) |"
    assert len(lines) == 2 + 3
    assert lines[2].startswith("| latent |") and lines[2].endswith("| - |")
    diff = finals["outcome"].mean() - finals["latent"].mean()
    assert lines[3].endswith(f"| {diff:+.6g}*** |")  # outcome - latent, sign flipped from a-b
    ref_random = st.format_table_markdown(rows, cmp["pairwise"], reference="random")
    assert "mean - mean(random)" in ref_random
    assert f"{finals['latent'].mean() - finals['random'].mean():+.6g}***" in ref_random

    plain = st.format_table_markdown(st.summary_table({"solo": [0.5]}))
    assert plain.strip().splitlines()[-1] == "| solo | 0.5 | - | 1 |"


# ------------------------------------------------------------------------------------- misc


def test_config_validation():
    with pytest.raises(ValueError, match="alpha"):
        st.StatsConfig(alpha=0.0)
    with pytest.raises(ValueError, match="lp_window"):
        st.StatsConfig(lp_window=(10, 5))
    with pytest.raises(ValueError, match="smooth_window"):
        st.StatsConfig(smooth_window=0)
    cfg = st.StatsConfig()
    assert (cfg.alpha, cfg.lp_window, cfg.smooth_window) == (0.05, (0, 139), 16)


def test_import_does_not_load_pandas_or_pingouin():
    code = ("import sys, experiments.statistics; "
            "assert 'pandas' not in sys.modules and 'pingouin' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_region_mean_mse_matches_hand_computation():
    from experiments.analysis import region_mean_mse

    y = np.array([[0.0, 0], [2, 0], [5, 0], [10, 0], [10, 0], [13, 0]])
    labels = np.array([[0, 0, 0, 1, 1, 1],
                       [0, 0, 0, 0, 0, 1]])  # run 1: region 1 has no explorable row
    tests = np.array([[0, 0, 1, 0, 0, 1],
                      [0, 0, 0, 0, 0, 1]], bool)
    got = region_mean_mse(labels, tests, y)
    # run 0: region means 1 and 10 -> (16 + 9) / 2 points, halved by the constant second column
    # run 1: region 1 falls back to the explorable mean 5.4 -> (13 - 5.4)^2 / 2
    assert got == pytest.approx([12.5 / 2, 7.6 ** 2 / 2])
    with pytest.raises(ValueError, match="must both be"):
        region_mean_mse(labels[:, :5], tests[:, :5], y)
