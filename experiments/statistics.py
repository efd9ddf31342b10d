"""The paper's statistics (Section V and the Appendix tables), as pure functions on numpy arrays.

* Comparison of overall performances: a one-way ANOVA over the methods' weighted MSE at a step
  (or at the end), then a post-hoc test on every pair of methods: Tukey's HSD when Levene's test
  does not reject equal variances, Games-Howell otherwise (`compare_groups`, `per_step_tests`,
  `first_step_significant_after`).
* Exploration order of skill prediction: a Kruskal-Wallis test over the regions' learning
  progress pooled from the interval t = [0, 139], then two-sided Mann-Whitney U tests between
  every pair of regions at chosen points of the smoothed (alpha = 16) LP (`exploration_order`).
* Tables of mean / standard deviation over runs with significance stars (`summary_table`,
  `format_table_markdown`).

Every result is made of plain dicts, lists, str, int, float and None, so `json.dumps` takes it as
is. Floats are finite except F = inf in the documented `"zero_within_variance"` case (which
`json.dumps` writes as `Infinity`). Both post-hoc tests take their p-values from the studentized
range distribution (`experiments.studentized_range`, vectorised: scipy's adaptive integral per
value dominated the per-step tests); the tests check them against scipy.stats.tukey_hsd and
pingouin.pairwise_gameshowell.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import multiprocessing
import warnings
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from scipy import stats as sps

from experiments import studentized_range

# Significance thresholds for `stars`, strictest first: p < 0.001 -> "***", and so on.
STAR_LEVELS: tuple[tuple[float, str], ...] = ((0.001, "***"), (0.01, "**"), (0.05, "*"))
NOT_SIGNIFICANT = "ns"

TUKEY = "tukey"
GAMES_HOWELL = "games-howell"
NO_POST_HOC = "none"  # every group constant: pairwise p-values are exact (0 or 1), no test ran

# Values of the `degenerate` flag of `compare_groups` (None when the data are not degenerate).
ALL_EQUAL = "all_equal"
ZERO_WITHIN_VARIANCE = "zero_within_variance"
CONSTANT_PAIRS = "constant_pairs"


@dataclasses.dataclass(frozen=True)
class StatsConfig:
    """Settings of the paper's statistics.

    alpha: significance level of Levene's test deciding the post-hoc test: Levene p >= alpha ->
        equal variances -> Tukey's HSD; p < alpha -> Games-Howell (the paper names both tests
        but not the level; 0.05 is the convention).
    levene_center: `center` of scipy.stats.levene: "median" (scipy's default, the
        Brown-Forsythe variant, robust to skew) or "mean" (Levene's original statistic). The
        paper does not say which.
    lp_window: (first, last) exploration step, both inclusive, of the Kruskal-Wallis test and of
        the default Mann-Whitney points (the paper's t = [0, 139]); clipped to the run length.
    smooth_window: length of the trailing moving average of the LP (the paper's alpha = 16).
    n_points: how many evenly spaced points inside lp_window get pairwise Mann-Whitney tests when
        none are given (the paper discusses four, A-D, whose steps it does not state).
    kruskal_smoothed: pool the smoothed LP (True) or the raw LP (False) into the Kruskal-Wallis
        test; the paper does not say, raw values are the conservative choice.
    """

    alpha: float = 0.05
    levene_center: str = "median"
    lp_window: tuple[int, int] = (0, 139)
    smooth_window: int = 16
    n_points: int = 4
    kruskal_smoothed: bool = False

    def __post_init__(self):
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if self.levene_center not in ("median", "mean", "trimmed"):
            raise ValueError(f"levene_center must be median, mean or trimmed, got "
                             f"{self.levene_center!r}")
        first, last = self.lp_window
        if first < 0 or last < first:
            raise ValueError(f"lp_window must be (first, last) with 0 <= first <= last, got "
                             f"{self.lp_window}")
        if self.smooth_window < 1:
            raise ValueError(f"smooth_window must be >= 1, got {self.smooth_window}")
        if self.n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {self.n_points}")


def stars(p: float) -> str:
    """Significance stars of a p-value: "***" (p < 0.001), "**" (< 0.01), "*" (< 0.05), "ns".

    The thresholds are strict (p = 0.001 gets "**"). A NaN p-value raises ValueError.
    """
    p = float(p)
    if math.isnan(p):
        raise ValueError("p-value is NaN")
    for level, mark in STAR_LEVELS:
        if p < level:
            return mark
    return NOT_SIGNIFICANT


# --------------------------------------------------------------------------------------------
# ANOVA + post-hoc


def _as_groups(groups: Mapping[str, np.ndarray], ndim: int, what: str):
    """Names and float64 arrays of `groups`, checked: >= 2 groups, each of `ndim` dims, finite,
    with >= 2 values (runs) along axis 0."""
    if len(groups) < 2:
        raise ValueError(f"need at least 2 groups to compare, got {len(groups)}: {list(groups)}")
    names, arrays = [], []
    for name, values in groups.items():
        a = np.asarray(values, dtype=np.float64)
        if a.ndim != ndim:
            raise ValueError(f"group {name!r}: expected a {ndim}-D array of {what}, got shape "
                             f"{a.shape}")
        if a.shape[0] < 2:
            raise ValueError(f"group {name!r} has {a.shape[0]} value(s) along the run axis; "
                             f"need at least 2")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"group {name!r} contains NaN or inf")
        names.append(str(name))
        arrays.append(a)
    return names, arrays


def _pairs(k: int):
    return list(itertools.combinations(range(k), 2))


def _exact_pair_p(diff: float) -> float:
    """p-value of a pair of constant groups: certain difference (0) or certain equality (1)."""
    return 0.0 if diff != 0.0 else 1.0


def _tukey_pvalues(q: np.ndarray, k: int, df: int) -> np.ndarray:
    """Tukey HSD p-values of studentized-range statistics q (any shape), as scipy.stats.tukey_hsd
    computes them (sf of the studentized range with k groups and the pooled df), in one call
    for all steps and pairs."""
    if q.size == 0:
        return q
    return studentized_range.sf(q, k, df)


def _games_howell_pvalues(arrays: list[np.ndarray], pairs) -> np.ndarray:
    """Games-Howell p-values [n_pairs, S] of every column of the [R_i, S] arrays, as
    pingouin.pairwise_gameshowell computes them: q = sqrt(2) |mean_i - mean_j| / Welch SE,
    studentized range with k groups and Welch-Satterthwaite df. NaN where the Welch SE is 0
    (two constant groups: the caller gives those pairs their exact p)."""
    ns = np.array([a.shape[0] for a in arrays], float)
    v = np.stack([a.var(axis=0, ddof=1) for a in arrays]) / ns[:, None]  # [k, S]
    means = np.stack([a.mean(axis=0) for a in arrays])
    i, j = np.array(pairs).T
    se2 = v[i] + v[j]  # [n_pairs, S]
    zero = se2 == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.sqrt(2.0) * np.abs(means[i] - means[j]) / np.sqrt(se2)
        df = se2 ** 2 / (v[i] ** 2 / (ns[i, None] - 1) + v[j] ** 2 / (ns[j, None] - 1))
    p = np.full(q.shape, np.nan)
    p[~zero] = studentized_range.sf(q[~zero], len(arrays), df[~zero])
    return p


def _compare_columns(names: list[str], arrays: list[np.ndarray], cfg: StatsConfig) -> list[dict]:
    """`compare_groups` on every column of the [R_i, S] arrays (one result per column)."""
    k = len(names)
    ns = np.array([a.shape[0] for a in arrays])
    n_total, n_cols = int(ns.sum()), arrays[0].shape[1]
    df_between, df_within = k - 1, n_total - k
    pairs = _pairs(k)

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")  # degenerate columns are handled below, not warned about
        anova = sps.f_oneway(*arrays, axis=0)
        levene = sps.levene(*arrays, axis=0, center=cfg.levene_center)
    f_stat, f_p = np.atleast_1d(anova.statistic), np.atleast_1d(anova.pvalue)
    lev_p = np.atleast_1d(levene.pvalue)

    means = np.stack([a.mean(axis=0) for a in arrays])  # [k, S]
    constant = np.stack([np.ptp(a, axis=0) == 0 for a in arrays])  # [k, S]
    ss_within = sum(((a - a.mean(axis=0)) ** 2).sum(axis=0) for a in arrays)  # [S]
    diffs = np.stack([means[i] - means[j] for i, j in pairs])  # [n_pairs, S]

    results = []
    for s in range(n_cols):
        res = {
            "groups": names, "n": [int(n) for n in ns],
            "means": {name: float(means[g, s]) for g, name in enumerate(names)},
            "df_between": df_between, "df_within": df_within, "degenerate": None,
        }
        if constant[:, s].all():
            all_equal = bool(np.all(means[:, s] == means[0, s]))
            res.update(degenerate=ALL_EQUAL if all_equal else ZERO_WITHIN_VARIANCE,
                       F=0.0 if all_equal else math.inf, p=1.0 if all_equal else 0.0,
                       levene_p=1.0, post_hoc=NO_POST_HOC)
        else:
            lp = float(lev_p[s])
            # NaN Levene: the absolute deviations have no spread in any group (e.g. groups of 2
            # with equal ranges): no evidence against equal variances.
            lp = 1.0 if math.isnan(lp) else lp
            res.update(F=float(f_stat[s]), p=float(f_p[s]), levene_p=lp,
                       post_hoc=TUKEY if lp >= cfg.alpha else GAMES_HOWELL)
        res["stars"] = stars(res["p"])
        res["pairwise"] = [None] * len(pairs)
        results.append(res)

    # Tukey p-values of all Tukey columns in one vectorised call (k and df are shared).
    tukey_cols = [s for s, r in enumerate(results) if r["post_hoc"] == TUKEY]
    if tukey_cols:
        cols = np.array(tukey_cols)
        mse = ss_within[cols] / df_within
        norm = np.array([1.0 / ns[i] + 1.0 / ns[j] for i, j in pairs])[:, None]
        q = np.abs(diffs[:, cols]) / np.sqrt(norm * mse[None, :] / 2.0)
        tukey_p = _tukey_pvalues(q, k, df_within)  # [n_pairs, len(cols)]

    gh_cols = [s for s, r in enumerate(results) if r["post_hoc"] == GAMES_HOWELL]
    if gh_cols:
        gh_p = _games_howell_pvalues([a[:, gh_cols] for a in arrays], pairs)

    for s, res in enumerate(results):
        if res["post_hoc"] == NO_POST_HOC:
            ps = [_exact_pair_p(float(diffs[m, s])) for m in range(len(pairs))]
        elif res["post_hoc"] == TUKEY:
            ps = [float(v) for v in tukey_p[:, tukey_cols.index(s)]]
        else:
            ps = [float(v) for v in gh_p[:, gh_cols.index(s)]]
            for m, (i, j) in enumerate(pairs):
                if constant[i, s] and constant[j, s]:  # Welch SE = 0: no p from the test
                    ps[m] = _exact_pair_p(float(diffs[m, s]))
                    res["degenerate"] = CONSTANT_PAIRS
        res["pairwise"] = [
            {"a": names[i], "b": names[j], "mean_diff": float(diffs[m, s]), "p": p,
             "stars": stars(p)}
            for m, ((i, j), p) in enumerate(zip(pairs, ps, strict=True))
        ]
    return results


def compare_groups(groups: Mapping[str, np.ndarray], cfg: StatsConfig | None = None) -> dict:
    """One-way ANOVA over the groups, Levene's test, and the post-hoc test on every pair.

    cfg: None means StatsConfig() (so for the other functions taking cfg).

    groups: name -> 1-D array of values (e.g. each method's final weighted MSE over runs), in
        the order pairs are reported.
    Returns a dict:
        groups, n, means: the group names, sizes and means;
        F, p, stars, df_between (k - 1), df_within (N - k): scipy.stats.f_oneway;
        levene_p: scipy.stats.levene (center = cfg.levene_center);
        post_hoc: "tukey" (levene_p >= cfg.alpha; p-values those of scipy.stats.tukey_hsd)
            or "games-howell" (those of pingouin.pairwise_gameshowell), or "none" (see
            degenerate); both to 1e-12 absolute or 1e-9 relative (tests/test_statistics.py);
        pairwise: [{a, b, mean_diff = mean(a) - mean(b), p, stars}] for every pair with a before
            b in the input order;
        degenerate: None, or
            "all_equal": every value identical -> F = 0.0, p = 1.0, levene_p = 1.0,
                post_hoc "none", every pairwise p = 1.0 (no evidence of any difference; scipy
                would give NaN);
            "zero_within_variance": every group constant but the constants differ ->
                F = inf, p = 0.0, levene_p = 1.0, post_hoc "none", pairwise p = 0.0 for pairs
                with different constants and 1.0 for equal ones (differences without noise);
            "constant_pairs": Games-Howell ran, but some pair had two constant groups (zero
                Welch standard error) -> those pairs get the exact p of the previous case.
    Raises ValueError for fewer than 2 groups, a group with fewer than 2 values, a non-1-D or
    non-finite group (the message names it). A NaN Levene p (no spread in the absolute
    deviations, e.g. two values per group) is reported as 1.0 (equal variances).
    """
    cfg = cfg or StatsConfig()
    names, arrays = _as_groups(groups, 1, "values")
    return _compare_columns(names, [a[:, None] for a in arrays], cfg)[0]


def per_step_tests(curves: Mapping[str, np.ndarray], cfg: StatsConfig | None = None,
                   steps: Sequence[int] | None = None, workers: int = 1) -> dict:
    """`compare_groups` of the methods at every exploration step (or the given ones).

    curves: method -> array [R_runs, T_steps] (runs may differ between methods, T may not).
    steps: indices into the step axis (0 <= t < T), in the order wanted; None: all T steps.
    workers: processes to spread the steps over (spawned, so safe from a process running JAX;
        as with any spawned pool, a calling script needs an `if __name__ == "__main__":`
        guard); 1 runs in this process. Only worth it on a machine with idle cores.
    Cost: ANOVA, Levene and both post-hoc tests are vectorised over the steps (one
    studentized-range call for all Tukey steps, one for all Games-Howell steps): 5 methods x 40
    runs x 400 steps take about 1 s on a 2-core CPU (benchmarks suite `statistics`).
    Returns {"groups": names, "steps": [t, ...], "results": [compare_groups result per step]}.
    """
    cfg = cfg or StatsConfig()
    names, arrays = _as_groups(curves, 2, "curves [runs, steps]")
    n_steps = {a.shape[1] for a in arrays}
    if len(n_steps) != 1:
        raise ValueError(f"curves have different numbers of steps: "
                         f"{ {n: a.shape[1] for n, a in zip(names, arrays, strict=True)} }")
    n_steps = n_steps.pop()
    idx = list(range(n_steps)) if steps is None else [int(t) for t in steps]
    bad = [t for t in idx if not 0 <= t < n_steps]
    if bad:
        raise ValueError(f"steps out of range [0, {n_steps}): {bad}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    columns = [a[:, idx] for a in arrays]
    if workers == 1 or len(idx) < 2:
        results = _compare_columns(names, columns, cfg) if idx else []
    else:
        chunks = [c for c in np.array_split(np.arange(len(idx)), workers) if c.size]
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=len(chunks), mp_context=ctx) as pool:
            futures = [pool.submit(_compare_columns, names, [c[:, ch] for c in columns], cfg)
                       for ch in chunks]
            results = [r for f in futures for r in f.result()]
    return {"groups": names, "steps": idx, "results": results}


def first_step_significant_after(result: dict, a: str, b: str,
                                 alpha: float = 0.001) -> int | None:
    """First step from which the pair (a, b) stays significant (post-hoc p < alpha) through the
    last tested step of a `per_step_tests` result; None if it is not significant at the last
    step. (The paper: "after t = 50 LatentIM and OutcomeIM differ significantly, p < 0.001".)
    The order of a and b does not matter. Steps are taken in the result's order."""
    ps = []
    for res in result["results"]:
        row = next((r for r in res["pairwise"] if {r["a"], r["b"]} == {a, b}), None)
        if row is None or a == b:
            raise ValueError(f"no pair ({a!r}, {b!r}) among groups {result['groups']}")
        ps.append(row["p"])
    first = None
    for t, p in zip(result["steps"], ps, strict=True):
        if p < alpha:
            first = t if first is None else first
        else:
            first = None
    return first


# --------------------------------------------------------------------------------------------
# Learning progress: smoothing and exploration order


def smooth(x: np.ndarray, window: int, axis: int | None = None) -> np.ndarray:
    """Trailing moving average along the step axis, same shape as x (float64).

    y[t] = mean(x[max(0, t - window + 1) : t + 1]): the first window - 1 steps average the
    steps available so far (a shrinking window, no padding). window = 1 returns x.
    axis: the step axis; None means 0 for a 1-D x ([T]) and 1 otherwise ([R, T], [R, T, K]).
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    x = np.asarray(x, dtype=np.float64)
    if axis is None:
        axis = 0 if x.ndim == 1 else 1
    x = np.moveaxis(x, axis, 0)
    n = x.shape[0]
    csum = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
    t = np.arange(n)
    lo = np.maximum(t - window + 1, 0)
    width = (t - lo + 1).reshape((n,) + (1,) * (x.ndim - 1))
    y = (csum[t + 1] - csum[lo]) / width
    return np.moveaxis(y, 0, axis)


def _default_points(first: int, last: int, n_points: int) -> list[int]:
    """n_points evenly spaced interior steps of [first, last] (duplicates dropped)."""
    pts = np.rint(np.linspace(first, last, n_points + 2)[1:-1]).astype(int)
    return sorted({int(p) for p in pts})


def exploration_order(lp: np.ndarray, cfg: StatsConfig | None = None,
                      points: Sequence[int] | None = None,
                      region_names: Sequence[str] | None = None) -> dict:
    """Kruskal-Wallis test over the regions' LP, Mann-Whitney U tests of pairs at points.

    lp: learning progress [R_runs, T_steps, K_regions] (finite).
    points: steps (0 <= t < T) for the pairwise tests; None: cfg.n_points evenly spaced interior
        steps of the window.
    region_names: K names; None: "R1", ..., "RK" (the paper's figure labels).
    Returns a dict:
        regions: the names; window: [first, last] actually used (last clipped to T - 1);
        kruskal: {H, df (K - 1), p, stars, n_per_region (runs x window steps), smoothed,
            degenerate}: scipy.stats.kruskal over each region's LP values pooled over runs and
            the window's steps (raw LP, or smoothed if cfg.kruskal_smoothed). degenerate: every
            pooled value identical -> H = 0.0, p = 1.0 (scipy would give NaN); else False;
        ranking: [{region, index, mean_lp}] by decreasing mean of the same pooled values;
        points: [{t, medians: {region: median}, pairs: [{a, b, U, p, stars, greater}]}] where the
            pairs (a before b in region order) are two-sided scipy.stats.mannwhitneyu tests
            over runs of the smoothed LP (trailing window cfg.smooth_window) at step t, U is
            the statistic of a, and greater is the region with the larger median (None on a
            tie).
    """
    cfg = cfg or StatsConfig()
    lp = np.asarray(lp, dtype=np.float64)
    if lp.ndim != 3:
        raise ValueError(f"lp must be [runs, steps, regions], got shape {lp.shape}")
    n_runs, n_steps, n_regions = lp.shape
    if n_runs < 1 or n_steps < 1 or n_regions < 2:
        raise ValueError(f"lp needs >= 1 run, >= 1 step and >= 2 regions, got shape {lp.shape}")
    if not np.all(np.isfinite(lp)):
        raise ValueError("lp contains NaN or inf")
    names = ([f"R{k + 1}" for k in range(n_regions)] if region_names is None
             else [str(n) for n in region_names])
    if len(names) != n_regions:
        raise ValueError(f"{len(names)} region names for {n_regions} regions")
    first, last = cfg.lp_window
    if first >= n_steps:
        raise ValueError(f"lp_window {cfg.lp_window} starts after the last step {n_steps - 1}")
    last = min(last, n_steps - 1)
    smoothed = smooth(lp, cfg.smooth_window, axis=1)

    source = smoothed if cfg.kruskal_smoothed else lp
    pooled = [source[:, first:last + 1, k].ravel() for k in range(n_regions)]
    if np.ptp(np.concatenate(pooled)) == 0:
        h, p, degenerate = 0.0, 1.0, True
    else:
        kw = sps.kruskal(*pooled)
        h, p, degenerate = float(kw.statistic), float(kw.pvalue), False
    kruskal = {"H": h, "df": n_regions - 1, "p": p, "stars": stars(p),
               "n_per_region": int(pooled[0].size), "smoothed": cfg.kruskal_smoothed,
               "degenerate": degenerate}
    mean_lp = [float(v.mean()) for v in pooled]
    ranking = [{"region": names[k], "index": int(k), "mean_lp": mean_lp[k]}
               for k in sorted(range(n_regions), key=lambda k: -mean_lp[k])]

    pts = _default_points(first, last, cfg.n_points) if points is None else [int(t) for t in
                                                                             points]
    bad = [t for t in pts if not 0 <= t < n_steps]
    if bad:
        raise ValueError(f"points out of range [0, {n_steps}): {bad}")
    point_rows = []
    for t in pts:
        values = smoothed[:, t, :]
        med = np.median(values, axis=0)
        pairs = []
        for i, j in _pairs(n_regions):
            mw = sps.mannwhitneyu(values[:, i], values[:, j], alternative="two-sided")
            greater = None if med[i] == med[j] else names[i] if med[i] > med[j] else names[j]
            pairs.append({"a": names[i], "b": names[j], "U": float(mw.statistic),
                          "p": float(mw.pvalue), "stars": stars(mw.pvalue), "greater": greater})
        point_rows.append({"t": t, "medians": {n: float(m) for n, m in zip(names, med,
                                                                           strict=True)},
                           "pairs": pairs})
    return {"regions": names, "window": [first, last], "kruskal": kruskal, "ranking": ranking,
            "points": point_rows}


# --------------------------------------------------------------------------------------------
# Tables


def summary_table(finals: Mapping[str, np.ndarray]) -> list[dict]:
    """Rows {method, mean, std, n} in the input order; std is the sample standard deviation
    (ddof = 1), None when n < 2. Raises ValueError for an empty or non-finite group."""
    rows = []
    for method, values in finals.items():
        v = np.asarray(values, dtype=np.float64).ravel()
        if v.size == 0:
            raise ValueError(f"method {method!r} has no values")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"method {method!r} contains NaN or inf")
        rows.append({"method": str(method), "mean": float(v.mean()),
                     "std": float(v.std(ddof=1)) if v.size > 1 else None, "n": int(v.size)})
    return rows


def format_table_markdown(rows: list[dict], pairwise: list[dict] | dict | None = None,
                          reference: str | None = None, float_format: str = ".6g") -> str:
    """Markdown table of `summary_table` rows: method | mean | std (ddof=1) | n, plus, when
    pairwise (the pairwise rows of `compare_groups`, or its whole result) is given, a column
    "mean - mean(reference)" with that difference and the pair's significance stars, e.g.
    "-0.00236***" (as the paper's Appendix tables). reference defaults to the first row's
    method; its own cell and pairs missing from pairwise show "-"."""
    if isinstance(pairwise, dict):
        pairwise = pairwise["pairwise"]
    if pairwise is not None and reference is None:
        reference = rows[0]["method"]

    def num(v):
        return "-" if v is None else format(v, float_format)

    header = ["method", "mean", "std (ddof=1)", "n"]
    align = ["---", "---:", "---:", "---:"]
    if pairwise is not None:
        header.append(f"mean - mean({reference})")
        align.append("---:")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    for row in rows:
        cells = [row["method"], num(row["mean"]), num(row["std"]), str(row["n"])]
        if pairwise is not None:
            cell = "-"
            for pr in pairwise:
                if row["method"] != reference and {pr["a"], pr["b"]} == {row["method"],
                                                                         reference}:
                    diff = pr["mean_diff"] if pr["a"] == row["method"] else -pr["mean_diff"]
                    cell = f"{format(diff, '+' + float_format)}{pr['stars']}"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
