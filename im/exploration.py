"""The intrinsically motivated exploration of one run as a pure function: init, then `lax.scan`.

A run sees a pool of interactions (model inputs and targets), a region label per interaction,
and a test mask: test interactions are never sampled and only serve the evaluation. Growing
per-region data live in fixed-shape index buffers [n_regions, initial_samples + steps * k], so
that shapes are static under jit; `make_explorer(...)` returns functions to vmap over runs and
methods.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from im import learning_progress as lp_mod
from im import local_models, minibatch
from im import region_adaptation as adapt_mod
from im.config import ExplorationConfig
from im.region_adaptation import RegionModel
from latent.clustering import ClusterParams
from mjx_sim import devices as devices_mod


@struct.dataclass
class RegionState:
    """Regions that adapt (cfg.regions_mode "adaptive"; see im.region_adaptation)."""

    labels: jax.Array  # [N] int32: each pool interaction's current region
    clusters: ClusterParams  # the run's mixture, [K] slots
    active: jax.Array  # [K] bool: slots holding a region
    log: jax.Array  # [L] int32: pool rows in the order the run saw them
    log_count: jax.Array  # rows logged
    splits: jax.Array  # splits so far
    relabelled: jax.Array  # share of seen rows the latest refit moved (0 until the next step)
    split: jax.Array  # region the latest refit split (-1: none; reset by the next step)


@struct.dataclass
class ExplorationState:
    params: dict  # stacked local models, leading axis = region
    opt_state: tuple
    buffer: jax.Array  # [R, cap] int32: pool rows each region has learnt from
    count: jax.Array  # [R] filled buffer slots
    seen: jax.Array  # [N] bool: pool rows already sampled
    errors: jax.Array  # [R, steps] e_n per update cycle
    cycles: jax.Array  # [R] update cycles recorded
    lp: jax.Array  # [R] learning progress
    test_sse: jax.Array  # [R] summed squared error of each region's model on its test rows
    epsilon: jax.Array  # the run's exploration rate (an input, so one compile serves all rates)
    # the local models' hidden slope below zero (0 ReLU, 1 linear), an input like epsilon
    leak: jax.Array
    key: jax.Array
    theta: jax.Array  # int32: the LP window, an input like epsilon (it changes if it adapts)
    trend: jax.Array  # [theta_trend] the overall error of the latest steps, newest last
    trend_count: jax.Array  # steps recorded in trend (may exceed its length)
    # int32 [3]: (adaptive 0/1, theta_min, theta_max), an input like theta, so that fixed and
    # adaptive windows share one program (`window_setting`)
    window: jax.Array
    regions: RegionState | None = None  # adaptive regions only
    # [E, R] each region's test SSE under E other labellings of the test rows (`Scoring`)
    also_sse: jax.Array | None = None


@struct.dataclass
class StepRecord:
    """What one exploration step leaves behind (stacked over steps by the scan)."""

    region: jax.Array  # selected region
    lp: jax.Array  # [R] learning progress after the step
    error: jax.Array  # [R] latest e_n of each region
    mse: jax.Array  # weighted test MSE (paper eqs. 3-4) after the step
    n_new: jax.Array  # interactions sampled this step (< k when the region ran out)
    n_used: jax.Array  # interactions used so far, all regions
    theta: jax.Array | None = None  # the LP window after the step (constant unless it adapts)
    # adaptive regions only: interactions per region after the step [K], and what the refit
    # just before the step did (share of seen rows relabelled; region split, -1 none; both
    # 0 / -1 on steps that follow no refit)
    sizes: jax.Array | None = None
    relabelled: jax.Array | None = None
    split: jax.Array | None = None
    also_mse: jax.Array | None = None  # [E] the weighted test MSE under each `Scoring` labelling


def weighted_mse(test_sse, n_test, out_dim):
    """Eqs. 3-4: sum_i n_i psi_i / sum_i n_i with psi_i the mean squared error of region i.

    With psi_i = SSE_i / (n_i * out_dim) this is the mean over all test points of their own
    region model's squared error.
    """
    return jnp.sum(test_sse) / (jnp.maximum(jnp.sum(n_test), 1) * out_dim)


def region_test_counts(region, test, n_regions):
    """n_i of eq. 3: test interactions per region."""
    return jax.ops.segment_sum(test.astype(jnp.int32), region, num_segments=n_regions)


class EvalSet(NamedTuple):
    """The rows the weighted MSE is computed on: inputs, targets, region and a mask of the rows
    that count. Either the whole pool with the test mask, or only the test rows (gathered once
    per run, ~5x less work and memory per step with a 20% test split)."""

    inputs: jax.Array
    targets: jax.Array
    region: jax.Array
    mask: jax.Array


class RegionTestRows(NamedTuple):
    """The alternative evaluation form: [n_regions, M_r] int32 pool rows of each region's test
    rows, padded with -1 (see `evaluation_rows(..., regions=, n_regions=)`). A step retrains one
    region, so only that region's M_r rows are evaluated, not every test row."""

    rows: jax.Array


class Scoring(NamedTuple):
    """E other labellings of a run's test rows to score its models by as well, each step (the
    weighted MSE as if each test row belonged to its region under that labelling), for runs
    that would differ from this one only in how they are scored: labels [E, N] (equal to the
    run's own on the explorable rows; only test rows are scored), rows [E, n_regions, M_r]
    (`evaluation_rows` of each labelling), n_test [E, n_regions] (`region_test_counts`)."""

    labels: jax.Array
    rows: jax.Array
    n_test: jax.Array


def eval_set(inputs, targets, region, test, test_rows=None) -> EvalSet | RegionTestRows:
    """test_rows: None (evaluate the whole pool under the mask), [M] int32 row indices of the
    test rows, or [n_regions, M_r] row indices by region, padded with -1 (see
    `evaluation_rows`). The form is chosen by test_rows.ndim (static)."""
    if test_rows is None:
        return EvalSet(inputs, targets, region, test)
    if test_rows.ndim == 2:
        return RegionTestRows(jnp.asarray(test_rows, jnp.int32))
    if test_rows.ndim != 1:
        raise ValueError(f"test_rows must be [M] or [n_regions, M_r], got {test_rows.shape}")
    valid = test_rows >= 0
    rows = jnp.maximum(test_rows, 0)
    return EvalSet(inputs[rows], targets[rows], region[rows], valid & test[rows])


def evaluation_width(tests, multiple: int = 512, regions=None,
                     n_regions: int | None = None) -> int:
    """The M (regions None) or M_r that `evaluation_rows` gives these runs, found without
    building the rows: pass it as `width` to calls over subsets of them."""
    tests = np.asarray(tests, bool)
    if regions is None:
        most = int(tests.sum(axis=1).max(initial=0))
    else:
        regions = np.asarray(regions)
        most = max((int(np.bincount(reg[t], minlength=n_regions).max(initial=0))
                    for t, reg in zip(tests, regions, strict=True)), default=0)
    return _round_up(most, multiple, tests.shape[1])


def _round_up(n: int, multiple: int, cap: int) -> int:
    return min(max(-(-max(n, 1) // multiple) * multiple, 1), cap)


def evaluation_rows(tests, multiple: int = 512, regions=None, n_regions: int | None = None,
                    width: int | None = None):
    """Indices of each run's test rows, padded with -1, for `Explorer.run(test_rows=)`.

    regions None: [runs, M] int32, M the largest test count rounded up to `multiple` (at most
    N), so that runs with slightly different splits share one shape.
    regions [runs, N] int labels and n_regions given: [runs, n_regions, M_r] int32, each run's
    test rows of each region (ascending); M_r is the largest count over runs and regions,
    rounded up the same way. A region without test rows is all -1.
    width: M (or M_r) itself instead, at least the largest count (`evaluation_width` of a
    larger set of runs, so that calls over parts of it share one shape).
    """
    tests = np.asarray(tests, bool)
    if tests.ndim != 2:
        raise ValueError(f"tests must be [runs, N], got shape {tests.shape}")
    if (regions is None) != (n_regions is None):
        raise ValueError("evaluation_rows: give both regions and n_regions, or neither")
    if regions is None:  # the flat form: all test rows as one region's
        return evaluation_rows(tests, multiple, np.zeros(tests.shape, np.int32), 1,
                               width)[:, 0]
    regions = np.asarray(regions)
    if regions.shape != tests.shape or not np.issubdtype(regions.dtype, np.integer):
        raise ValueError(f"regions ({regions.dtype} {regions.shape}) must be int labels of the "
                         f"shape of tests {tests.shape}, [runs, N]")
    n_regions = int(n_regions)
    if n_regions < 1:
        raise ValueError(f"n_regions must be >= 1, got {n_regions}")
    labels = regions[tests]
    if labels.size and (labels.min() < 0 or labels.max() >= n_regions):
        # a test row outside 0..n_regions-1 would silently drop out of the weighted MSE
        raise ValueError(f"test rows' region labels must lie in [0, {n_regions}), got "
                         f"[{labels.min()}, {labels.max()}]")
    per_run = []
    for t, reg in zip(tests, regions, strict=True):
        idx = np.flatnonzero(t)  # ascending; a stable sort by label keeps that within a region
        per_run.append(np.split(idx[np.argsort(reg[idx], kind="stable")],
                                np.cumsum(np.bincount(reg[idx], minlength=n_regions))[:-1]))
    most = max((len(a) for run in per_run for a in run), default=0)
    if width is None:
        width = _round_up(most, multiple, tests.shape[1])
    elif width < most:
        raise ValueError(f"width {width} is less than the {most} test rows of a region")
    out = np.full((tests.shape[0], n_regions, width), -1, np.int32)
    for i, run in enumerate(per_run):
        for r, idx in enumerate(run):
            out[i, r, : len(idx)] = idx
    return out


class Explorer(NamedTuple):
    """init(key, inputs, targets, region, test, epsilon=None, evaluation=None, theta=None,
      regions=None, leak=None, also=None, window=None) -> state;
    step(state, inputs, targets, region, test, n_test, evaluation=None, also=None) ->
      (state, StepRecord);
    run(key, inputs[N, in], targets[N, out], region[N], test[N], epsilon=None, test_rows=None,
      theta=None, regions=None, leak=None, also=None, window=None) -> (final state, StepRecord
      stacked over steps, MSE after the initial training; with `also`, that and the [E] MSEs
      under its labellings). regions: the run's RegionModel, for adaptive regions (which then take
      test_rows [M] or None). also: a `Scoring`, test rows [n_regions, M_r] only.
    epsilon None: cfg.epsilon; theta None: cfg.theta (the adaptive window's start); leak None:
    cfg.activation's (`local_models.LEAKS`); window None: cfg's `window_setting` (whether the
    window adapts, and its bounds). All four are traced, not compiled in, so runs of different
    rates, windows (fixed or adaptive) or activations can share one program and one batch.
    test_rows (see `evaluation_rows`): [M] evaluate on the gathered test rows only instead of
    the whole pool under the mask, or [n_regions, M_r] on the updated region's test rows only
    (same value either way). evaluation: an EvalSet or a RegionTestRows (see `eval_set`); None:
    the whole pool under the mask."""

    init: callable
    step: callable
    run: callable
    cfg: ExplorationConfig
    # a step in two halves, for a caller that finds the new interactions itself (live
    # exploration): choose(state, available [K]) -> (region, keys); learn(state, region, keys,
    # rows [k], valid [k], inputs, targets, region labels, test, n_test, evaluation=None,
    # filed=None) -> (state, StepRecord). step = choose, sample the pool, learn.
    choose: callable = None
    learn: callable = None
    # predict(params of one region, x [..., in], leak=None) -> [..., out]
    predict: callable = None


def make_explorer(cfg: ExplorationConfig, in_dim: int, out_dim: int) -> Explorer:
    """The exploration of one run; vmap `run` over runs and methods, jit it whole."""
    n_regions, cap = cfg.region_slots, cfg.buffer_size
    init_models, predict, sq_error, train = local_models.make_local_models(
        dataclasses.replace(cfg, n_regions=n_regions), in_dim, out_dim)
    adaptive_regions = cfg.adaptive_regions

    def sample(key, avail, k):
        """k rows of `avail` without replacement (fewer if fewer exist): (rows[k], valid[k]);
        the valid rows come first."""
        scores = jnp.where(avail, jax.random.uniform(key, avail.shape), -1.0)
        vals, rows = jax.lax.top_k(scores, k)
        return rows.astype(jnp.int32), vals >= 0

    def region_test_sse(params, r, ev, inputs, targets, region, test, leak):
        """Summed squared error of region r's model on region r's test rows."""
        if not isinstance(ev, RegionTestRows):
            return masked_sse(params, r, ev, leak)
        # only region r's M_r rows, gathered like a run's test rows, not every test row: the
        # other regions' models and so their SSE did not change. The region and test masks
        # still apply, so the value is the masked pool's even for rows that do not match the
        # labels.
        rows, block = ev.rows[r], cfg.eval_block
        if block is None or rows.shape[0] <= block:
            return masked_sse(params, r, eval_set(inputs, targets, region, test, rows), leak)
        # blocks up to the last row that is not padding (-1), however wide the padding
        rows = jnp.pad(rows, (0, -rows.shape[0] % block), constant_values=-1)
        used = jnp.max(jnp.where(rows >= 0, jnp.arange(1, rows.shape[0] + 1), 0))

        def add_block(i, sse):
            part = jax.lax.dynamic_slice_in_dim(rows, i * block, block)
            return sse + masked_sse(params, r, eval_set(inputs, targets, region, test, part),
                                    leak)

        return jax.lax.fori_loop(0, (used + block - 1) // block, add_block,
                                 jnp.zeros((), inputs.dtype))

    def masked_sse(params, r, ev: EvalSet, leak):
        err = sq_error(minibatch.take(params, r), ev.inputs, ev.targets, leak) * out_dim
        return jnp.sum(jnp.where(ev.mask & (ev.region == r), err, 0.0))

    def also_region_sse(params, r, also: Scoring, inputs, targets, test, leak):
        """[E] region r's test SSE under each of `also`'s labellings (a Python loop: E is
        small, and each is then the very computation a run scored that way makes)."""
        return jnp.stack([region_test_sse(params, r, RegionTestRows(also.rows[e]), inputs,
                                          targets, also.labels[e], test, leak)
                          for e in range(also.labels.shape[0])])

    def also_mse(also_sse, also: Scoring):
        return jnp.stack([weighted_mse(also_sse[e], also.n_test[e], out_dim)
                          for e in range(also.labels.shape[0])])

    def check(ev):
        if isinstance(ev, RegionTestRows) and ev.rows.shape[0] != n_regions:
            raise ValueError(f"test rows by region must be [{n_regions}, M_r], got "
                             f"{ev.rows.shape}")
        if isinstance(ev, RegionTestRows) and adaptive_regions:
            raise ValueError("adaptive regions evaluate on the test rows as one set ([M] or "
                             "the whole pool): their regions change")
        return ev

    def log_rows(rs: RegionState, rows, valid):
        """rs with the valid rows (a prefix of rows) appended to its log."""
        slot = jnp.where(valid, rs.log_count + jnp.arange(rows.shape[0]), cfg.log_size)
        return rs.replace(log=rs.log.at[slot].set(rows, mode="drop"),
                          log_count=rs.log_count + jnp.sum(valid).astype(jnp.int32))

    def init(key, inputs, targets, region, test, epsilon=None, evaluation=None, theta=None,
             regions: RegionModel | None = None, leak=None, also: Scoring | None = None,
             window=None):
        ev = check(eval_set(inputs, targets, region, test) if evaluation is None else evaluation)
        if also is not None and adaptive_regions:
            raise ValueError("adaptive regions relabel the test rows: no other scoring")
        epsilon = jnp.asarray(cfg.epsilon if epsilon is None else epsilon, inputs.dtype)
        theta = jnp.asarray(cfg.theta if theta is None else theta, jnp.int32)
        window = jnp.asarray(window_setting(cfg) if window is None else window, jnp.int32)
        leak = jnp.asarray(local_models.LEAKS[cfg.activation] if leak is None else leak,
                           inputs.dtype)
        if adaptive_regions and regions is None:
            raise ValueError("adaptive regions need the run's RegionModel (regions=)")
        rs = None
        if adaptive_regions:
            rs = RegionState(labels=region.astype(jnp.int32), clusters=regions.clusters,
                             active=regions.active, log=jnp.zeros((cfg.log_size,), jnp.int32),
                             log_count=jnp.zeros((), jnp.int32),
                             splits=jnp.zeros((), jnp.int32),
                             relabelled=jnp.zeros((), inputs.dtype),
                             split=jnp.full((), -1, jnp.int32))
        # the initial loop's carry and the state returned made functions of the run's key:
        # under vmap batched from the start, so each loop body is batched once
        # (`devices.batched_as`)
        flag = jax.random.key_data(key)[0] >= 0
        # every region's draws come from fold_in(., r), so regions 0..k-1 of a run padded with
        # empty regions (a k-region run in a program for more) draw exactly what they would
        # unpadded
        key, k_models, k_regions = jax.random.split(key, 3)
        params, opt_state = init_models(k_models)
        explorable = ~test

        def initial_set(r, carry):
            """Region r's first interactions and its model's first training."""
            params, opt_state, buffer, count, seen, sse, rs, also_sse = carry
            k_sample, k_train = jax.random.split(jax.random.fold_in(k_regions, r))
            rows, valid = sample(k_sample, explorable & (region == r), cfg.initial_samples)
            n = jnp.sum(valid).astype(jnp.int32)
            buffer = jax.lax.dynamic_update_slice(buffer, jnp.where(valid, rows, 0)[None],
                                                  (r, 0))
            count = count.at[r].set(n)
            seen = seen.at[jnp.where(valid, rows, region.shape[0])].set(True, mode="drop")
            if rs is not None:
                rs = log_rows(rs, rows, valid)
            params, opt_state = train(params, opt_state, r, inputs, targets, buffer[r], n,
                                      k_train, cfg.initial_epochs, leak)
            sse = sse.at[r].set(region_test_sse(params, r, ev, inputs, targets, region, test,
                                                leak))
            if also is not None:
                also_sse = also_sse.at[:, r].set(also_region_sse(params, r, also, inputs,
                                                                 targets, test, leak))
            return params, opt_state, buffer, count, seen, sse, rs, also_sse

        # a loop, not an unrolled Python for: the training is compiled once, not once per
        # region (each copy costs seconds of compile)
        also_sse = (None if also is None else
                    jnp.zeros((also.labels.shape[0], n_regions), inputs.dtype))
        params, opt_state, buffer, count, seen, sse, rs, also_sse = jax.lax.fori_loop(
            0, n_regions, initial_set, devices_mod.batched_as(
                (params, opt_state, jnp.full((n_regions, cap), 0, jnp.int32),
                 jnp.zeros((n_regions,), jnp.int32), jnp.zeros(region.shape, bool),
                 jnp.zeros((n_regions,), inputs.dtype), rs, also_sse), flag))
        return devices_mod.batched_as(ExplorationState(
            params=params, opt_state=opt_state, buffer=buffer, count=count, seen=seen,
            errors=jnp.zeros((n_regions, cfg.steps), inputs.dtype),
            cycles=jnp.zeros((n_regions,), jnp.int32), lp=jnp.zeros((n_regions,), inputs.dtype),
            test_sse=sse, epsilon=epsilon, key=key, theta=theta,
            trend=jnp.zeros((cfg.theta_trend,), inputs.dtype),
            trend_count=jnp.zeros((), jnp.int32), window=window, regions=rs, leak=leak,
            also_sse=also_sse), flag)

    def choose(s: ExplorationState, available):
        """The step's region among the `available` ones [K] (learning progress, epsilon-greedy)
        and the step's keys: (region, (next key, sampling key, training key))."""
        key, k_select, k_sample, k_train = jax.random.split(s.key, 4)
        return lp_mod.select_region(k_select, s.lp, available, s.epsilon), (key, k_sample,
                                                                            k_train)

    def step(s: ExplorationState, inputs, targets, region, test, n_test, evaluation=None,
             also: Scoring | None = None):
        """One exploration step. With adaptive regions the state's labels are the regions
        (`region` is ignored) and `evaluation` must carry them (see `run`). also: the
        Scoring the state was initialised with."""
        if s.regions is not None:
            region = s.regions.labels
        avail_rows = ~test & ~s.seen
        available = jax.ops.segment_sum(avail_rows.astype(jnp.int32), region,
                                        num_segments=n_regions) > 0
        r, keys = choose(s, available)
        rows, valid = sample(keys[1], avail_rows & (region == r), cfg.k)
        return learn(s, r, keys, rows, valid, inputs, targets, region, test, n_test, evaluation,
                     also=also)

    def learn(s: ExplorationState, r, keys, rows, valid, inputs, targets, region, test, n_test,
              evaluation=None, filed=None, also: Scoring | None = None):
        """The rest of a step once region r's new interactions are known: rows [k] of inputs
        (valid ones first) are measured with region r's model (e_n), filed into the buffers of
        their regions, and region r's model trains. filed None: every row is region r's (the
        pool's draw); else [k] the region each row falls in (live exploration, where a row
        routed to r may belong elsewhere)."""
        ev = check(eval_set(inputs, targets, region, test) if evaluation is None else evaluation)
        rs = s.regions
        key, _, k_train = keys
        n_new = jnp.sum(valid).astype(jnp.int32)
        active = n_new > 0
        # e_n: error on the fresh interactions before learning from them
        err_rows = sq_error(minibatch.take(s.params, r), inputs[rows], targets[rows], s.leak)
        e = jnp.sum(jnp.where(valid, err_rows, 0.0)) / jnp.maximum(n_new, 1)
        if filed is None:
            slot = jnp.where(valid, s.count[r] + jnp.arange(cfg.k), cap)
            buffer = s.buffer.at[r, slot].set(rows, mode="drop")
            count = s.count.at[r].add(n_new)
        else:  # each row after those of its region earlier in the batch
            j = jnp.arange(cfg.k)
            earlier = (filed[None, :] == filed[:, None]) & valid[None, :] & (j[None] < j[:, None])
            slot = jnp.where(valid, s.count[filed] + jnp.sum(earlier, axis=1), cap)
            buffer = s.buffer.at[filed, slot].set(rows, mode="drop")
            count = s.count + jax.ops.segment_sum(valid.astype(jnp.int32), filed,
                                                  num_segments=n_regions)
        seen = s.seen.at[jnp.where(valid, rows, region.shape[0])].set(True, mode="drop")
        # a step without new data trains on nothing (count 0: no minibatches) rather than for 0
        # epochs, so that the epoch loop's trip count stays static: on a GPU a loop of known
        # trip count does not read its predicate back to the host every iteration
        params, opt_state = train(s.params, s.opt_state, r, inputs, targets, buffer[r],
                                  jnp.where(active, count[r], 0), k_train, cfg.epochs, s.leak)
        cyc = s.cycles[r]
        errors = s.errors.at[r, jnp.where(active, cyc, cfg.steps)].set(e, mode="drop")
        cycles = s.cycles.at[r].add(active.astype(jnp.int32))
        latest = errors[jnp.arange(n_regions), jnp.maximum(cycles - 1, 0)]
        # both windows' updates, the run's own kept: a fixed window's run computes what a
        # program of fixed windows alone would, its window and trend left as they were
        adaptive = s.window[0] > 0
        trained = cycles > 0
        overall = jnp.sum(jnp.where(trained, latest, 0.0)) / jnp.maximum(jnp.sum(trained), 1)
        moved = adaptive & active
        trend = jnp.where(moved, jnp.concatenate([s.trend[1:], overall[None]]), s.trend)
        trend_count = s.trend_count + moved.astype(jnp.int32)
        theta = jnp.where(moved, lp_mod.adapt_window(
            s.theta, lp_mod.trend_slope(trend, trend_count), s.window[1], s.window[2]), s.theta)
        lp = jnp.where(adaptive,
                       jax.vmap(lp_mod.learning_progress, in_axes=(0, 0, None))(errors, cycles,
                                                                                 theta),
                       s.lp.at[r].set(lp_mod.learning_progress(errors[r], cycles[r], s.theta)))
        sse = s.test_sse.at[r].set(region_test_sse(params, r, ev, inputs, targets, region,
                                                     test, s.leak))
        extra = {}
        also_sse = s.also_sse
        if also is not None:
            also_sse = also_sse.at[:, r].set(also_region_sse(params, r, also, inputs, targets,
                                                             test, s.leak))
            extra["also_mse"] = also_mse(also_sse, also)
        if rs is not None:
            extra.update(sizes=count, relabelled=rs.relabelled, split=rs.split)
            rs = log_rows(rs, rows, valid).replace(relabelled=jnp.zeros_like(rs.relabelled),
                                                   split=jnp.full_like(rs.split, -1))
        new = ExplorationState(params=params, opt_state=opt_state, buffer=buffer, count=count,
                               seen=seen, errors=errors, cycles=cycles, lp=lp, test_sse=sse,
                               epsilon=s.epsilon, key=key, theta=theta, trend=trend,
                               trend_count=trend_count, window=s.window, regions=rs,
                               leak=s.leak,
                               also_sse=also_sse)
        record = StepRecord(region=r, lp=lp, error=latest,
                            mse=weighted_mse(sse, n_test, out_dim), n_new=n_new,
                            n_used=jnp.sum(count), theta=theta, **extra)
        return new, record

    def adapt_regions(s: ExplorationState, model: RegionModel, inputs, targets, test,
                      ev_of) -> ExplorationState:
        """The refit and split between two steps (module docstring of im.region_adaptation);
        the models of split regions are copied to their children, every region's buffer is
        rebuilt from the log and every region's test SSE recomputed."""
        rs = s.regions
        logged = (jnp.arange(cfg.log_size) < rs.log_count).astype(inputs.dtype)
        points = model.points[rs.log]
        clusters = adapt_mod.refit(rs.clusters, rs.active, points, logged,
                                   cfg.refit_iterations, cfg.refit_reg_covar)
        seen_labels = adapt_mod.assign(clusters, rs.active, points)
        sizes = jax.ops.segment_sum(logged, seen_labels, num_segments=n_regions)
        eligible = ((sizes >= cfg.split_min_points) & (s.lp <= cfg.split_lp)
                    & (rs.splits < cfg.max_splits))
        choice = adapt_mod.choose_split(clusters, rs.active, points, logged, seen_labels,
                                        eligible, model.dim, cfg.refit_iterations,
                                        cfg.refit_reg_covar, cfg.split_bic)
        labels = adapt_mod.assign(choice.clusters, choice.active, model.points)
        # RandomIM's regions are no mixture's: they stay as they are
        labels = jnp.where(model.adapt, labels, rs.labels)
        clusters = jax.tree.map(lambda a, b: jnp.where(model.adapt, a, b), choice.clusters,
                                rs.clusters)
        active = jnp.where(model.adapt, choice.active, rs.active)
        split = jnp.where(model.adapt, choice.region, -1)
        parent, child, did = jnp.maximum(split, 0), choice.slot, split >= 0

        def inherit(tree):  # the child slot starts as a copy of its parent
            return jax.tree.map(lambda a: jnp.where(did, a.at[child].set(a[parent]), a), tree)

        params, opt_state = inherit(s.params), inherit(s.opt_state)
        errors, cycles, lp = inherit(s.errors), inherit(s.cycles), inherit(s.lp)
        buffer, count = adapt_mod.buffers_from_log(rs.log, rs.log_count, labels, n_regions, cap)
        moved = jnp.sum(logged * (labels[rs.log] != rs.labels[rs.log])) / jnp.maximum(
            jnp.sum(logged), 1.0)
        rs = rs.replace(labels=labels, clusters=clusters, active=active,
                        splits=rs.splits + did.astype(jnp.int32), relabelled=moved,
                        split=split.astype(jnp.int32))
        s = s.replace(params=params, opt_state=opt_state, errors=errors, cycles=cycles, lp=lp,
                      buffer=buffer, count=count, regions=rs)
        ev = ev_of(s)
        sse = jnp.stack([region_test_sse(params, r, ev, inputs, targets, labels, test, s.leak)
                         for r in range(n_regions)])
        return s.replace(test_sse=sse)

    def run(key, inputs, targets, region, test, epsilon=None, test_rows=None, theta=None,
            regions: RegionModel | None = None, leak=None, also: Scoring | None = None,
            window=None):
        region = region.astype(jnp.int32)
        n_test = region_test_counts(region, test, n_regions)
        ev = eval_set(inputs, targets, region, test, test_rows)
        if also is not None and not isinstance(ev, RegionTestRows):
            raise ValueError("another scoring needs test rows by region, [n_regions, M_r]")
        s = init(key, inputs, targets, region, test, epsilon, ev, theta, regions, leak, also,
                 window)
        initial_mse = weighted_mse(s.test_sse, n_test, out_dim)
        if also is not None:
            initial_mse = (initial_mse, also_mse(s.also_sse, also))
        if not adaptive_regions:
            s, records = jax.lax.scan(
                lambda s, _: step(s, inputs, targets, region, test, n_test, ev, also), s, None,
                length=cfg.steps)
            return s, records, initial_mse

        def ev_of(s):  # the evaluation under the state's current regions
            if test_rows is None:
                return ev._replace(region=s.regions.labels)
            return ev._replace(region=s.regions.labels[jnp.maximum(test_rows, 0)])

        period_len = cfg.refit_period
        n_periods = -(-cfg.steps // period_len)

        def one_step(s, t):
            new, record = step(s, inputs, targets, region, test, n_test, ev_of(s))
            if cfg.steps % period_len:  # the last period's steps past cfg.steps change nothing
                new = jax.tree.map(lambda a, b: jnp.where(t < cfg.steps, a, b), new, s)
            return new, record

        def period(s, i):  # refit_period steps, then the regions adapt (not after the last)
            s, records = jax.lax.scan(one_step, s, i * period_len + jnp.arange(period_len))
            adapted = adapt_regions(s, regions, inputs, targets, test, ev_of)
            last = (i + 1) * period_len >= cfg.steps
            return jax.tree.map(lambda a, b: jnp.where(last, b, a), adapted, s), records

        # one scan of periods, so the step is compiled once
        s, records = jax.lax.scan(period, s, jnp.arange(n_periods))
        records = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[:cfg.steps], records)
        return s, records, initial_mse

    return Explorer(init=init, step=step, run=run, cfg=cfg, choose=choose, learn=learn,
                    predict=predict)


def window_setting(cfg: ExplorationConfig) -> np.ndarray:
    """A run's LP window setting as the program takes it: int32 [3] (1 if cfg's window adapts
    else 0, theta_min, theta_max); the window's start is the run's theta."""
    return np.array([cfg.theta_mode == "adaptive", cfg.theta_min, cfg.theta_max], np.int32)


def model_io(cfg: ExplorationConfig, object_codes, actions, outcomes):
    """(inputs, targets) of the local models: forward [I_enc, A] -> O, inverse [I_enc, O] -> A.
    Host arrays are joined on the host (numpy in, numpy out): eagerly on a device, the join
    would compile a program for every shape."""
    arrays = (object_codes, actions, outcomes)
    xp = np if all(isinstance(a, np.ndarray) for a in arrays) else jnp
    if cfg.model == "forward":
        return xp.concatenate([object_codes, actions], axis=-1), outcomes
    return xp.concatenate([object_codes, outcomes], axis=-1), actions


def minibatch_updates(cfg: ExplorationConfig, region) -> tuple[np.ndarray, int, int]:
    """(each run's minibatch updates [R], sequential updates, training-loop iterations) that
    runs' recorded region choices (region [R, T]) imply: a step trains the chosen region's
    model for cfg.epochs over its initial samples plus k rows a pick (`max_batches_per_epoch`
    minibatches at most). Under vmap each step's loop runs as long as its longest run, so a
    batch performs sum over steps of max over runs (sequential); SGD's updates depend on each
    other, so this count bounds its run time from below on any device, and sequential over the
    largest run's own count is what lock-step costs. Iterations: the same with
    cfg.minibatches_per_iteration updates an iteration. The first training of each region
    (init) is not counted."""
    region = np.asarray(region)
    runs, steps = region.shape
    # adaptive regions' splits may take slots past n_regions
    picks = np.zeros((runs, max(cfg.n_regions, int(region.max(initial=0)) + 1)), np.int64)
    sequential = iterations = 0
    per_run = np.zeros(runs, np.int64)
    for t in range(steps):
        picks[np.arange(runs), region[:, t]] += 1
        count = cfg.initial_samples + cfg.k * picks[np.arange(runs), region[:, t]]
        batches = -(-count // cfg.batch_size)
        if cfg.max_batches_per_epoch is not None:
            batches = np.minimum(batches, cfg.max_batches_per_epoch)
        sequential += int(batches.max()) * cfg.epochs
        per_run += batches * cfg.epochs
        iterations += int(-(-batches.max() // cfg.minibatches_per_iteration)) * cfg.epochs
    return per_run, sequential, iterations


def run_many(explorer: Explorer, keys, inputs, targets, regions, tests, chunk: int | None = None,
             devices=None, epsilons=None, thetas=None, region_models: RegionModel | None = None,
             leaks=None, eval_width: int | None = None, also_regions=None,
             compile_only: bool = False, windows=None):
    """Runs vmapped over a leading run axis of keys, regions, tests, epsilons, thetas, leaks and
    region_models (shared pool), in chunks of `chunk` runs so that a batch that would not fit on
    the device is split; one compile. epsilons: [R] exploration rates, thetas: [R] LP windows,
    leaks: [R] the local models' hidden slopes (None: the explorer's cfg.epsilon, cfg.theta,
    cfg.activation's leak for all); windows: [R, 3] LP window settings (`window_setting`; None:
    the explorer cfg's for all). region_models: each run's
    RegionModel (leaves with a leading run axis), needed by adaptive regions only.
    eval_width: the test rows' padded length (`evaluation_width` of a set of runs these are
    part of; None: these runs' own), so that calls over parts of one set share one shape.
    also_regions: [R, E, N] int labels, each run's E other labellings of its test rows to score
    it by as well (`Scoring`; frozen regions only); the third output is then (initial MSE [R],
    initial MSEs under them [R, E]) and the records' also_mse [R, T, E].
    compile_only: compile the program of these arguments' shapes and return None (nothing
    run); a later call of the same shapes then neither traces nor compiles.

    The run axis of each chunk is sharded over `devices` (None: all of `jax.devices()`) on a
    1-D mesh with axis "runs"; the pool (inputs, targets) is replicated. A chunk is rounded up to
    a multiple of the device count, padded by repeating its first run, and the padding dropped,
    so any number of runs works. Results are bit-identical to one device's whenever each device
    holds as many runs as the one device did (tests/test_sharding.py; this rests on
    `minibatch.adam`): XLA's float32 rounding depends on a device's share of runs at wider
    models, which is why the sweep's chunk counts runs per device.
    """
    mesh = devices_mod.runs_mesh(devices)
    n = keys.shape[0]
    if epsilons is None:
        epsilons = jnp.full((n,), explorer.cfg.epsilon, inputs.dtype)
    epsilons = jnp.asarray(epsilons, inputs.dtype)
    if epsilons.shape != (n,):
        raise ValueError(f"epsilons must have shape ({n},), got {epsilons.shape}")
    thetas = jnp.asarray(jnp.full((n,), explorer.cfg.theta) if thetas is None else thetas,
                         jnp.int32)
    if thetas.shape != (n,):
        raise ValueError(f"thetas must have shape ({n},), got {thetas.shape}")
    leaks = jnp.asarray(jnp.full((n,), local_models.LEAKS[explorer.cfg.activation])
                        if leaks is None else leaks, inputs.dtype)
    if leaks.shape != (n,):
        raise ValueError(f"leaks must have shape ({n},), got {leaks.shape}")
    windows = jnp.asarray(np.tile(window_setting(explorer.cfg), (n, 1)) if windows is None
                          else windows, jnp.int32)
    if windows.shape != (n, 3):
        raise ValueError(f"windows must have shape ({n}, 3), got {windows.shape}")
    if explorer.cfg.adaptive_regions:
        if region_models is None:
            raise ValueError("adaptive regions need region_models (each run's RegionModel)")
        if region_models.adapt.shape != (n,):
            raise ValueError(f"region_models must have a leading run axis of {n}, got "
                             f"{region_models.adapt.shape}")
        # jax arrays: a multi-process jit refuses numpy inputs with a sharding of several hosts
        region_models = jax.device_put(region_models)
        # regions change: each run's test rows as one set, [runs, M]
        test_rows = jax.device_put(evaluation_rows(tests, width=eval_width))
    else:
        region_models = None
        # evaluate each step on the updated region's test rows only: [runs, n_regions, M_r]
        test_rows = jax.device_put(evaluation_rows(tests, regions=np.asarray(regions),
                                                   n_regions=explorer.cfg.region_slots,
                                                   width=eval_width))
    also = None
    if also_regions is not None:
        also = jax.device_put(_scorings(also_regions, tests, explorer.cfg.region_slots,
                                        eval_width, explorer.cfg.adaptive_regions))
    chunk = n if chunk is None else max(1, min(chunk, n))
    chunk = devices_mod.padded_size(chunk, mesh.size)  # every device gets chunk / size runs
    fn = _sharded_run(explorer.run, mesh)
    outs = []
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        batch = (keys[sl], regions[sl], tests[sl], epsilons[sl], test_rows[sl], thetas[sl],
                 jax.tree.map(lambda a, sl=sl: a[sl], region_models), leaks[sl],
                 jax.tree.map(lambda a, sl=sl: a[sl], also), windows[sl])
        m = batch[0].shape[0]
        # keep one shape, one compile: pad the chunk by repeating its first run
        padded = devices_mod.pad_batch(batch, chunk)
        k, r, t = padded[:3]
        if compile_only:  # every chunk has this one shape
            fn.lower(k, inputs, targets, r, t, *padded[3:]).compile()
            return None
        outs.append(devices_mod.unpad(fn(k, inputs, targets, r, t, *padded[3:]), m))
    out = outs[0] if len(outs) == 1 else jax.tree.map(lambda *a: jnp.concatenate(a), *outs)
    return devices_mod.gather_to_host(out)


def _scorings(also_regions, tests, n_regions: int, width, adaptive: bool) -> Scoring:
    """Every run's Scoring ([R, E, ...] leaves, numpy) from its other labellings [R, E, N]."""
    if adaptive:
        raise ValueError("adaptive regions relabel the test rows: no other scoring")
    labels = np.asarray(also_regions)
    tests = np.asarray(tests, bool)
    if labels.ndim != 3 or labels.shape[0] != tests.shape[0] or labels.shape[2:] != \
            tests.shape[1:] or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"also_regions must be int labels [runs, E, N] = [{tests.shape[0]}, "
                         f"E, {tests.shape[1]}], got {labels.dtype} {labels.shape}")
    labels = labels.astype(np.int32)
    if width is None:
        width = max(evaluation_width(tests, regions=labels[:, e], n_regions=n_regions)
                    for e in range(labels.shape[1]))
    rows = np.stack([evaluation_rows(tests, regions=labels[:, e], n_regions=n_regions,
                                     width=width) for e in range(labels.shape[1])], axis=1)
    n_test = np.stack([[np.bincount(lab[t], minlength=n_regions) for lab in run]
                       for run, t in zip(labels, tests, strict=True)]).astype(np.int32)
    return Scoring(labels, rows, n_test)


@functools.lru_cache(maxsize=16)
def _sharded_run(run, mesh):
    """jit(shard_map(vmap(run))) per (explorer, mesh): repeated run_many calls reuse the compile.
    Axis 0 of keys, regions, tests, epsilons, test rows (by region too), thetas, region
    models, leaks, other scorings and window settings is the run axis."""
    return devices_mod.jit_sharded_vmap(run, mesh,
                                        in_axes=(0, None, None, 0, 0, 0, 0, 0, 0, 0, 0, 0))


def region_model(points, clusters: ClusterParams, n_slots: int, dim: int | None = None,
                 adapt: bool = True, reg_covar: float = ExplorationConfig.refit_reg_covar
                 ) -> RegionModel:
    """One run's RegionModel from its points [N, d] and fitted mixture ([K] components,
    numpy or JAX), padded to n_slots region slots and to `dim` >= d dimensions (None: d). The
    padding components are inactive. Padded dimensions are zeros with variance reg_covar (the
    refit's covariance floor, cfg.refit_reg_covar), as a refit leaves them, so that every
    component adds the same constant to a point's log-density before and after refits."""
    points = np.asarray(points, np.float32)
    n, d = points.shape
    dim = d if dim is None else dim
    k = np.asarray(clusters.means).shape[0]
    if dim < d or n_slots < k:
        raise ValueError(f"cannot pad {k} components in {d} dimensions to {n_slots} slots, "
                         f"{dim} dimensions")
    pc = np.zeros((n_slots, dim, dim), np.float32)
    pc[:] = np.eye(dim, dtype=np.float32)
    pc[:k, :d, :d] = np.asarray(clusters.precisions_cholesky, np.float32)
    means = np.zeros((n_slots, dim), np.float32)
    means[:k, :d] = np.asarray(clusters.means, np.float32)
    logw = np.full((n_slots,), -np.inf, np.float32)
    logw[:k] = np.asarray(clusters.log_weights, np.float32)
    pc[:, d:, d:] = np.eye(dim - d, dtype=np.float32) / np.sqrt(np.float32(reg_covar))
    padded = np.zeros((n, dim), np.float32)
    padded[:, :d] = points
    return RegionModel(points=padded, clusters=ClusterParams(logw, means, pc),
                       active=np.arange(n_slots) < k, dim=np.int32(d), adapt=np.bool_(adapt))


def make_learn_new_rows(explorer: Explorer, n_regions: int):
    """learn_one(state, r, keys, rows [k], valid [k], x, y, reg, test, test_rows, x_new [k],
    y_new [k], filed [k]) -> (state, record, x, y, reg): one run's new interactions (live
    exploration's, simulated during the step) written at `rows` of its arrays (the valid ones;
    valid rows first) and filed under their regions, then `Explorer.learn`."""

    def learn_one(s, r, kk, rows, valid, x, y, reg, t, trows, x_new, y_new, filed):
        keep = valid[:, None]
        x = x.at[rows].set(jnp.where(keep, x_new, x[rows]))
        y = y.at[rows].set(jnp.where(keep, y_new, y[rows]))
        reg = reg.at[rows].set(jnp.where(valid, filed, reg[rows]))
        s, rec = explorer.learn(s, r, kk, rows, valid, x, y, reg, t,
                                region_test_counts(reg, t, n_regions),
                                eval_set(x, y, reg, t, trows), filed=jnp.where(valid, filed, 0))
        return s, rec, x, y, reg

    return learn_one
