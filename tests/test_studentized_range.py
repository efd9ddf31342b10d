"""experiments.studentized_range against closed forms (k = 2) and scipy's adaptive integral."""

import numpy as np
import pytest
from scipy import special
from scipy import stats as sps

from experiments import studentized_range as sr


def _close(got, ref, rel=1e-9, abs_=1e-12):
    got, ref = np.asarray(got), np.asarray(ref)
    return np.all((np.abs(got - ref) <= abs_) | (np.abs(got - ref) <= rel * np.abs(ref)))


def test_the_range_of_two_normals_is_a_scaled_half_normal():
    """R_2(w) = P(|Z1 - Z2| > w) = erfc(w / 2), to the far tail (relative)."""
    w = np.r_[0.0, 1e-3, 0.5, 1.0, 2.0, 4.0, 8.0, 12.0, 15.9]
    exact = special.erfc(w / 2)
    for got in (sr.range_sf(w, 2), sr.range_sf_direct(w, 2)):
        np.testing.assert_allclose(got, exact, rtol=1e-10, atol=0)


def test_two_groups_are_a_two_sided_t_test():
    """Q(k = 2, df) / sqrt(2) = |t_df|: sf(q, 2, df) = 2 t.sf(q / sqrt 2, df), also for
    Welch-like non-integer df: relative accuracy 1e-9 down to p = 1e-10, below it 1e-18
    absolute."""
    q = np.r_[0.05, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 15.0, 20.0]
    for df in (1.0, 1.3, 2.0, 3.7, 12.0, 39.4, 195.0, 5e4, 1e7):
        exact = 2 * sps.t.sf(q / np.sqrt(2), df)
        got = sr.sf(q, 2, df)
        big = exact > 1e-10
        np.testing.assert_allclose(got[big], exact[big], rtol=1e-9, err_msg=f"df={df}")
        np.testing.assert_allclose(got[~big], exact[~big], rtol=0, atol=1e-18,
                                   err_msg=f"df={df}")


def test_agrees_with_scipys_adaptive_integral():
    """Within 1e-12 absolute or 1e-9 relative (the tolerances of the statistics tests against
    scipy.stats.tukey_hsd). Past df = 1e3 scipy's integral carries an absolute error near its
    epsabs (1.3e-12 at df = 1e4, 4e-11 at 5e4, where the k = 2 identity above still holds)."""
    q = np.r_[0.01, 0.5, 1.5, 2.5, 3.3, 4.0, 5.0, 6.5, 9.0]
    for k in (3, 5, 12):
        for df in (2.5, 7.0, 45.0, 195.0, 1e3):
            ref = [sps.studentized_range.sf(x, k, df) for x in q]
            assert _close(sr.sf(q, k, df), ref), (k, df)


def test_broadcasts_mixed_k_and_df_and_matches_one_call_per_value():
    rng = np.random.default_rng(0)
    q, k, df = rng.uniform(0, 7, 60), rng.integers(2, 6, 60), rng.uniform(3, 90, 60)
    together = sr.sf(q.reshape(6, 10), k.reshape(6, 10), df.reshape(6, 10))
    assert together.shape == (6, 10)
    alone = [sr.sf(a, b, c) for a, b, c in zip(q, k, df, strict=True)]
    np.testing.assert_allclose(together.ravel(), alone, rtol=1e-13)
    np.testing.assert_allclose(sr.sf(q, k, df, chunk=7), together.ravel(), rtol=1e-13)


def test_infinite_df_is_the_range_and_large_df_approach_it():
    q = np.r_[1.0, 3.0, 5.0]
    limit = sr.sf(q, 4, np.inf)
    np.testing.assert_array_equal(limit, sr.range_sf(q, 4))
    gaps = [np.max(np.abs(sr.sf(q, 4, df) - limit) / limit) for df in (1e3, 1e4, 1e5)]
    assert gaps[0] > gaps[1] > gaps[2] > 0
    assert 5 < gaps[0] / gaps[1] < 20 and 5 < gaps[1] / gaps[2] < 20  # O(1 / df)


def test_special_values_and_bad_arguments():
    got = sr.sf([-1.0, 0.0, np.inf, np.nan], 3, 10)
    assert got[:3].tolist() == [1.0, 1.0, 0.0] and np.isnan(got[3])
    assert sr.sf([], 3, 10).shape == (0,)
    p = sr.sf(np.linspace(0, 10, 50), 5, 30)
    assert np.all(np.diff(p) <= 0) and np.all((p >= 0) & (p <= 1))
    for k in (1, 2.5, sr.K_MAX + 1):
        with pytest.raises(ValueError, match="k must be integers"):
            sr.sf(1.0, k, 10)
    for df in (0.0, -3.0, np.nan):
        with pytest.raises(ValueError, match="df must be > 0"):
            sr.sf(1.0, 3, df)
