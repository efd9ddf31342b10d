"""The intrinsic-motivation engine on small synthetic pools (same shapes as the real data)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from im import learning_progress as lp
from im import local_models
from im.config import ExplorationConfig
from im.exploration import (
    RegionTestRows,
    eval_set,
    evaluation_rows,
    evaluation_width,
    make_explorer,
    model_io,
    region_test_counts,
    run_many,
    weighted_mse,
    window_setting,
)
from im.synthetic import IN_DIM as IN
from im.synthetic import OUT_DIM as OUT
from im.synthetic import TOY_CONFIG as CFG
from im.synthetic import TOY_ROWS as N


@pytest.fixture(scope="module")
def pool(toy_pool):
    return toy_pool


@pytest.fixture(scope="module")
def explorer():
    return make_explorer(CFG, IN, OUT)


@pytest.fixture(scope="module")
def run(explorer):
    return jax.jit(explorer.run)


def test_learning_progress_hand_computed():
    theta = 2
    errors = jnp.array([10.0, 8.0, 6.0, 5.0, 4.0, 0, 0, 0])
    # count 5: gamma(4) = mean(e2..e4) = 5; gamma(2) = mean(e0..e2) = 8; LP = 8 - 5 = 3
    assert float(lp.learning_progress(errors, 5, theta)) == pytest.approx(3.0)
    # count 3: gamma(2) = 8, gamma(0) = e0 = 10 (window clipped at cycle 0): LP = 2
    assert float(lp.learning_progress(errors, 3, theta)) == pytest.approx(2.0)
    assert float(lp.learning_progress(errors, 1, theta)) == 0.0  # one cycle: no progress yet
    assert float(lp.learning_progress(errors, 0, theta)) == 0.0
    rising = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert float(lp.learning_progress(rising, 5, theta)) < 0  # getting worse: negative


def test_epsilon_zero_takes_highest_lp():
    values = jnp.array([0.1, 0.5, -0.2, 0.3])
    keys = jax.random.split(jax.random.key(0), 200)
    picks = jax.vmap(lambda k: lp.select_region(k, values, jnp.ones(4, bool), 0.0))(keys)
    assert set(np.asarray(picks).tolist()) == {1}
    tied = jnp.array([0.5, 0.5, -0.2, 0.3])  # ties broken by the key, both get picked
    picks = jax.vmap(lambda k: lp.select_region(k, tied, jnp.ones(4, bool), 0.0))(keys)
    assert set(np.asarray(picks).tolist()) == {0, 1}
    avail = jnp.array([True, False, True, True])  # exhausted regions are skipped
    picks = jax.vmap(lambda k: lp.select_region(k, values, avail, 0.0))(keys)
    assert set(np.asarray(picks).tolist()) == {3}


def test_epsilon_one_is_uniform():
    values = jnp.array([0.1, 0.5, -0.2, 0.3, 0.0])
    keys = jax.random.split(jax.random.key(1), 5000)
    picks = np.asarray(jax.vmap(lambda k: lp.select_region(k, values, jnp.ones(5, bool), 1.0))(
        keys))
    counts = np.bincount(picks, minlength=5)
    chi2 = ((counts - 1000) ** 2 / 1000).sum()
    assert chi2 < 18.5  # chi-square, 4 dof, p = 0.001


def test_masked_update_leaves_other_regions_unchanged(pool):
    x, y, region, _ = pool
    init, _, _, train = local_models.make_local_models(CFG, IN, OUT)
    params, opt = jax.jit(init)(jax.random.key(0))
    buffer = jnp.arange(CFG.buffer_size, dtype=jnp.int32)
    new_params, new_opt = jax.jit(train, static_argnums=8)(params, opt, 2, x, y, buffer, 40,
                                                           jax.random.key(1), 2)
    for r in range(CFG.n_regions):
        same = jax.tree.map(lambda a, b, r=r: bool(jnp.array_equal(a[r], b[r])), params,
                            new_params)
        assert all(jax.tree.leaves(same)) == (r != 2)
        same_opt = jax.tree.map(lambda a, b, r=r: bool(jnp.array_equal(a[r], b[r])), opt,
                                new_opt)
        assert all(jax.tree.leaves(same_opt)) == (r != 2)


def test_weighted_mse_formula():
    # two regions: n = (3, 1) test points, psi = (2, 10) per-output MSE with 2 outputs
    sse = jnp.array([3 * 2 * 2.0, 1 * 2 * 10.0])
    got = float(weighted_mse(sse, jnp.array([3, 1]), 2))
    assert got == pytest.approx((3 * 2.0 + 1 * 10.0) / 4)
    region = jnp.array([0, 0, 1, 1, 1])
    test = jnp.array([True, False, True, True, False])
    np.testing.assert_array_equal(region_test_counts(region, test, 3), [1, 2, 0])


def test_toy_problem_error_falls_and_bookkeeping(run, pool):
    _, _, region, test = pool
    state, rec, initial = run(jax.random.key(0), *pool)
    mse = np.asarray(rec.mse)
    assert mse[-1] < 0.8 * float(initial)
    assert np.all(np.asarray(rec.n_new) == CFG.k)
    used = CFG.n_regions * CFG.initial_samples + CFG.k * np.arange(1, CFG.steps + 1)
    np.testing.assert_array_equal(np.asarray(rec.n_used), used)
    seen = np.asarray(state.seen)
    assert not (seen & np.asarray(test)).any()  # test rows are never sampled
    assert seen.sum() == used[-1]
    # buffers hold each region's own rows, no duplicates
    for r in range(CFG.n_regions):
        rows = np.asarray(state.buffer[r, : state.count[r]])
        assert len(set(rows.tolist())) == len(rows)
        assert np.all(np.asarray(region)[rows] == r)


@pytest.mark.slow
def test_relu_and_linear_runs_share_one_program_and_keep_their_results(run, pool):
    """The activation is a run input (the hidden units' leak): a ReLU program given leak 1 runs
    the linear models bit for bit, and the ReLU with leak 0 is nn.relu's value and gradient."""
    from experiments.pipeline import program_config

    linear = dataclasses.replace(CFG, activation="linear")
    assert program_config(linear) == program_config(CFG)
    fused = dataclasses.replace(CFG, train_kernel="fused")
    assert program_config(dataclasses.replace(fused, activation="linear")) != program_config(fused)
    key = jax.random.key(5)
    _, shared, _ = run(key, *pool, None, None, None, None, jnp.float32(1.0))
    _, own, _ = jax.jit(make_explorer(linear, IN, OUT).run)(key, *pool)
    _, relu, _ = run(key, *pool)
    for a, b in zip(jax.tree.leaves(shared), jax.tree.leaves(own), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(shared.mse, relu.mse)

    module = local_models.LocalModel(8, OUT)
    x = jax.random.normal(jax.random.key(1), (32, IN))
    params = jax.jit(module.init)(jax.random.key(2), x)

    def by_relu(p):
        d0, d1 = p["params"]["Dense_0"], p["params"]["Dense_1"]
        return jax.nn.relu(x @ d0["kernel"] + d0["bias"]) @ d1["kernel"] + d1["bias"]

    def by_leak(p):
        return module.apply(p, x, 0.0)

    # jitted, as the exploration runs them (eagerly, every operation compiles alone)
    np.testing.assert_array_equal(jax.jit(by_leak)(params), jax.jit(by_relu)(params))
    grads = [jax.jit(jax.grad(lambda p, f=f: jnp.sum(f(p) ** 2)))(params)
             for f in (by_leak, by_relu)]
    for a, b in zip(*map(jax.tree.leaves, grads), strict=True):
        np.testing.assert_array_equal(a, b)


def test_same_key_same_run_other_key_other_run(run, pool):
    _, a, _ = run(jax.random.key(3), *pool)
    _, b, _ = run(jax.random.key(3), *pool)
    _, c, _ = run(jax.random.key(4), *pool)
    np.testing.assert_array_equal(np.asarray(a.mse), np.asarray(b.mse))
    assert not np.array_equal(np.asarray(a.region), np.asarray(c.region))


def test_scan_equals_python_loop(explorer, run, pool):
    x, y, region, test = pool
    state, rec, _ = run(jax.random.key(5), *pool)
    s = jax.jit(explorer.init)(jax.random.key(5), x, y, region, test)
    step = jax.jit(explorer.step)
    n_test = region_test_counts(region, test, CFG.n_regions)
    regions, mses = [], []
    for _ in range(CFG.steps):
        s, r = step(s, x, y, region, test, n_test)
        regions.append(int(r.region))
        mses.append(float(r.mse))
    assert regions == np.asarray(rec.region).tolist()
    np.testing.assert_allclose(mses, np.asarray(rec.mse), rtol=1e-5)


@pytest.mark.slow  # about 7 s
def test_vmap_over_runs_matches_single_runs(run, pool):
    keys = jax.random.split(jax.random.key(7), 3)
    batched = jax.jit(jax.vmap(run, in_axes=(0, None, None, None, None)))(keys, *pool)[1]
    for i in range(3):
        single = run(keys[i], *pool)[1]
        np.testing.assert_array_equal(np.asarray(batched.region[i]), np.asarray(single.region))
        np.testing.assert_allclose(np.asarray(batched.mse[i]), np.asarray(single.mse),
                                   rtol=1e-4)


def test_vmap_batches_each_loop_body_of_a_run_once(explorer, pool, batch_jaxpr_counts):
    """The exploration state and the initial training's carry are made functions of the run's
    key (`devices.batched_as`): vmapped over runs as `run_many` vmaps it (every run input
    batched), each loop body of the run is batched once, not again for each carry leaf it
    finds batched on the way (the fixpoint of JAX's scan and while batching rules). Tracing
    only: JAX's batching of jaxprs counted per jaxpr."""
    counts = batch_jaxpr_counts
    inputs, targets, labels, tests = pool
    runs = 3
    region = np.tile(np.asarray(labels, np.int32), (runs, 1))
    test = np.tile(np.asarray(tests, bool), (runs, 1))
    rows = evaluation_rows(test, regions=region, n_regions=CFG.region_slots)
    per_run = (jax.random.split(jax.random.key(0), runs), region, test,
               np.full(runs, CFG.epsilon, np.float32), rows, np.full(runs, CFG.theta, np.int32),
               np.zeros(runs, np.float32),
               np.tile(window_setting(CFG), (runs, 1)))

    def one(key, region, test, epsilon, rows, theta, leak, window):
        return explorer.run(key, inputs, targets, region, test, epsilon, rows, theta, None,
                            leak, None, window)

    jax.eval_shape(jax.vmap(one), *per_run)
    # the step's scan body, the initial training's loop and the minibatch loops inside them
    bodies = {size: n for (_, size), n in counts.items() if size > 100}
    assert bodies and set(bodies.values()) == {1}, sorted(counts.items(), key=lambda kv: -kv[0][1])


@pytest.mark.slow  # about 20 s
def test_epsilon_as_run_input_equals_epsilon_in_config(run, pool):
    """epsilon is traced (one compile serves every rate): passing it equals building the
    explorer with it, and run_many takes one rate per run."""
    key = jax.random.key(11)
    given = run(key, *pool, 1.0)[1]
    built = jax.jit(make_explorer(dataclasses.replace(CFG, epsilon=1.0), IN, OUT).run)(
        key, *pool)[1]
    for a, b in zip(jax.tree.leaves(given), jax.tree.leaves(built), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    default = run(key, *pool)[1]
    assert not np.array_equal(np.asarray(default.region), np.asarray(given.region))
    x, y, region, test = pool
    keys = jnp.stack([key, key])
    both = run_many(make_explorer(CFG, IN, OUT), keys, x, y, jnp.stack([region, region]),
                    jnp.stack([test, test]), epsilons=jnp.array([CFG.epsilon, 1.0]))[1]
    np.testing.assert_array_equal(both.region[0], np.asarray(default.region))
    np.testing.assert_array_equal(both.region[1], np.asarray(given.region))
    with pytest.raises(ValueError, match="epsilons must have shape"):
        run_many(make_explorer(CFG, IN, OUT), keys, x, y, jnp.stack([region, region]),
                 jnp.stack([test, test]), epsilons=jnp.array([0.3]))


def _run_matches_the_masked_pool(run, pool, key, rows):
    """run with test_rows=rows chooses the same regions as the whole pool under the test mask,
    with the same MSEs (initial and per step) to float32 rounding. Returns the masked run."""
    masked = run(key, *pool)
    other = run(key, *pool, None, jnp.asarray(rows))
    np.testing.assert_array_equal(np.asarray(masked[1].region), np.asarray(other[1].region))
    np.testing.assert_allclose(np.asarray(masked[1].mse), np.asarray(other[1].mse), rtol=1e-5)
    np.testing.assert_allclose(float(masked[2]), float(other[2]), rtol=1e-5)
    return masked


def test_evaluating_gathered_test_rows_equals_the_masked_pool(run, pool):
    x, y, region, test = pool
    rows = evaluation_rows(np.asarray(test)[None], multiple=64)[0]
    assert len(rows) % 64 == 0 and (rows >= 0).sum() == int(test.sum())
    assert np.all(np.asarray(test)[rows[rows >= 0]]) and np.all(rows[(rows >= 0).sum():] == -1)
    _run_matches_the_masked_pool(run, pool, jax.random.key(12), rows)


@pytest.mark.slow  # about 9 s; the gathered-rows test above stays in the fast tier
def test_evaluating_test_rows_by_region_equals_the_masked_pool(explorer, run, pool):
    """[n_regions, M_r] rows: each step evaluates only the updated region's test rows, with the
    same choices and MSE as the masked pool (scan, and init/step given the rows directly)."""
    x, y, region, test = pool
    rows = evaluation_rows(np.asarray(test)[None], multiple=64, regions=np.asarray(region)[None],
                           n_regions=CFG.n_regions)[0]
    assert rows.shape[0] == CFG.n_regions and rows.shape[1] % 64 == 0
    for r in range(CFG.n_regions):
        want = np.flatnonzero(np.asarray(test) & (np.asarray(region) == r))
        np.testing.assert_array_equal(rows[r, : len(want)], want)
        assert np.all(rows[r, len(want):] == -1)
    key = jax.random.key(12)
    masked = _run_matches_the_masked_pool(run, pool, key, rows)
    # the step-by-step entry points take the rows as an evaluation form too
    ev = eval_set(x, y, region, test, jnp.asarray(rows))
    assert isinstance(ev, RegionTestRows)
    s = jax.jit(lambda k: explorer.init(k, x, y, region, test, None, ev))(key)
    step = jax.jit(lambda s: explorer.step(s, x, y, region, test,
                                           region_test_counts(region, test, CFG.n_regions), ev))
    for t in range(3):
        s, rec = step(s)
        assert int(rec.region) == int(masked[1].region[t])
        np.testing.assert_allclose(float(rec.mse), float(masked[1].mse[t]), rtol=1e-5)
    with pytest.raises(ValueError, match="by region"):
        run(key, *pool, None, jnp.asarray(rows[:2]))  # not one row list per region


def test_a_region_evaluated_in_blocks_past_wide_padding_equals_one_pass(pool):
    """eval_block: a step's region rows padded to the run's whole test count (the sweep's
    width) and evaluated in blocks of 16, as many as the region fills, give the one-pass
    choices and MSEs on rows padded only to the largest region (to float32 rounding)."""
    x, y, region, test = pool
    tests, labels = np.asarray(test)[None], np.asarray(region)[None]
    tight = evaluation_rows(tests, multiple=1, regions=labels, n_regions=CFG.n_regions)[0]
    wide = evaluation_rows(tests, regions=labels, n_regions=CFG.n_regions,
                           width=evaluation_width(tests))[0]
    assert wide.shape[1] > 2 * tight.shape[1] and tight.shape[1] > 16
    cfg = dataclasses.replace(CFG, steps=4)
    key = jax.random.key(3)
    outs = [jax.jit(make_explorer(dataclasses.replace(cfg, eval_block=block), IN, OUT).run)(
        key, x, y, region, test, None, jnp.asarray(rows))
        for block, rows in ((None, tight), (16, wide))]
    np.testing.assert_array_equal(np.asarray(outs[0][1].region), np.asarray(outs[1][1].region))
    np.testing.assert_allclose(np.asarray(outs[0][1].mse), np.asarray(outs[1][1].mse),
                               rtol=1e-5)
    np.testing.assert_allclose(float(outs[0][2]), float(outs[1][2]), rtol=1e-5)
    with pytest.raises(ValueError, match="eval_block"):
        ExplorationConfig(eval_block=0)


def test_evaluation_rows_by_region_hand_made():
    tests = np.array([[1, 1, 0, 1, 1, 0, 1],
                      [0, 1, 1, 1, 0, 0, 0]], bool)
    regions = np.array([[0, 2, 0, 0, 1, 2, 2],
                        [1, 0, 2, 0, 1, 1, 0]])
    rows = evaluation_rows(tests, multiple=1, regions=regions, n_regions=4)
    assert rows.dtype == np.int32 and rows.shape == (2, 4, 2)  # most: run 0 regions 0 and 2
    np.testing.assert_array_equal(rows[0], [[0, 3], [4, -1], [1, 6], [-1, -1]])
    # region 1 of run 1 has rows but no test rows; region 3 has no rows at all
    np.testing.assert_array_equal(rows[1], [[1, 3], [-1, -1], [2, -1], [-1, -1]])
    # rounded up to `multiple`, but never past the pool size N = 7
    assert evaluation_rows(tests, multiple=3, regions=regions, n_regions=4).shape == (2, 4, 3)
    padded = evaluation_rows(tests, multiple=512, regions=regions, n_regions=4)
    assert padded.shape == (2, 4, 7)
    np.testing.assert_array_equal(padded[:, :, :2], rows)
    assert np.all(padded[:, :, 2:] == -1)
    # no test rows at all: one padded column
    none = evaluation_rows(np.zeros_like(tests), multiple=4, regions=regions, n_regions=3)
    assert none.shape == (2, 3, 4) and np.all(none == -1)
    # the flat form is unchanged
    np.testing.assert_array_equal(evaluation_rows(tests, multiple=1),
                                  [[0, 1, 3, 4, 6], [1, 2, 3, -1, -1]])
    # a width found over more runs: each subset of them gets that shape, the same rows
    for multiple in (1, 3):
        width = evaluation_width(tests, multiple, regions=regions, n_regions=4)
        assert width == evaluation_rows(tests, multiple, regions, 4).shape[-1]
        assert evaluation_width(tests[1:], multiple, regions[1:], 4) <= width
        np.testing.assert_array_equal(
            evaluation_rows(tests[1:], multiple, regions[1:], 4, width=width), rows[1:, :, :width]
            if multiple == 1 else evaluation_rows(tests, multiple, regions, 4)[1:])
    assert evaluation_width(tests, 1) == 5 == evaluation_rows(tests, 1).shape[-1]
    assert evaluation_rows(tests[1:], 1, width=5).shape == (1, 5)
    with pytest.raises(ValueError, match="less than the 2 test rows"):
        evaluation_rows(tests, 1, regions, 4, width=1)
    with pytest.raises(ValueError, match="both regions and n_regions"):
        evaluation_rows(tests, regions=regions)
    with pytest.raises(ValueError, match="both regions and n_regions"):
        evaluation_rows(tests, n_regions=4)
    with pytest.raises(ValueError, match="shape of tests"):
        evaluation_rows(tests, regions=regions[:, :5], n_regions=4)
    with pytest.raises(ValueError, match="must lie in"):
        evaluation_rows(tests, regions=regions, n_regions=2)  # label 2 has test rows


def test_padding_with_empty_regions_changes_nothing(run, pool):
    """A 4-region run in a 6-region program (regions 4 and 5 empty, never available) draws and
    learns exactly as in the 4-region program, so region counts can share one batch."""
    key = jax.random.key(13)
    small = run(key, *pool)
    padded_explorer = make_explorer(dataclasses.replace(CFG, n_regions=6), IN, OUT)
    big = jax.jit(padded_explorer.run)(key, *pool)
    np.testing.assert_array_equal(np.asarray(small[1].region), np.asarray(big[1].region))
    np.testing.assert_allclose(np.asarray(small[1].mse), np.asarray(big[1].mse), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(small[1].lp), np.asarray(big[1].lp)[:, :4],
                               rtol=1e-4, atol=1e-7)
    assert np.all(np.asarray(big[1].lp)[:, 4:] == 0) and np.all(np.asarray(big[0].count)[4:] == 0)


@pytest.mark.slow  # about 8 s
def test_exhausted_region_is_handled(pool):
    """A region with fewer rows than it is asked for runs out; the run carries on."""
    x, y, region, test = pool
    small = jnp.where(jnp.arange(N) < 30, 3, jnp.minimum(region, 2))  # region 3: 30 rows
    cfg = dataclasses.replace(CFG, epsilon=1.0)
    explorable = int(jnp.sum((small == 3) & ~test))
    assert CFG.initial_samples < explorable <= CFG.initial_samples + CFG.k  # one pick empties it
    run = jax.jit(jax.vmap(make_explorer(cfg, IN, OUT).run, in_axes=(0, None, None, None, None)))
    state, rec, _ = run(jax.random.split(jax.random.key(0), 4), x, y, small, test)
    picked = (np.asarray(rec.region) == 3).any(axis=1)
    assert picked.any()  # the exhausted path is exercised
    # everything it had once picked, and no more; the initial samples otherwise
    np.testing.assert_array_equal(np.asarray(state.count[:, 3]),
                                  np.where(picked, explorable, CFG.initial_samples))
    assert np.isfinite(np.asarray(rec.mse)).all()
    assert np.all(np.asarray(rec.n_new) <= CFG.k)
    # once empty it is never chosen again
    assert np.all((np.asarray(rec.region) == 3).sum(axis=1) <= 1)


@pytest.mark.parametrize("kwargs", [dict(epsilon=1.5), dict(epsilon=-0.1), dict(theta=0),
                                    dict(k=0), dict(steps=0), dict(activation="tanh"),
                                    dict(model="sideways"), dict(optimizer="lbfgs"),
                                    dict(learning_rate=0.0), dict(n_regions=0)])
def test_bad_config(kwargs):
    with pytest.raises(ValueError):
        ExplorationConfig(**kwargs)


@pytest.mark.slow  # about 20 s
def test_chunked_runs_equal_one_batch(explorer, pool):
    x, y, region, test = pool
    keys = jax.random.split(jax.random.key(9), 3)
    regions = jnp.stack([region, (region + 1) % CFG.n_regions, region])
    tests = jnp.stack([test, test, ~test & (jnp.arange(N) % 5 == 0)])
    whole = run_many(explorer, keys, x, y, regions, tests)
    chunked = run_many(explorer, keys, x, y, regions, tests, chunk=2)
    np.testing.assert_array_equal(np.asarray(whole[1].region), np.asarray(chunked[1].region))
    np.testing.assert_allclose(np.asarray(whole[1].mse), np.asarray(chunked[1].mse), rtol=1e-5)
    assert whole[1].mse.shape == (3, CFG.steps)


def test_model_io_forward_and_inverse():
    codes, act, out = jnp.ones((4, 8)), 2 * jnp.ones((4, 5)), 3 * jnp.ones((4, 5))
    x, y = model_io(CFG, codes, act, out)
    assert x.shape == (4, 13) and float(x[0, -1]) == 2.0 and float(y[0, 0]) == 3.0
    x, y = model_io(dataclasses.replace(CFG, model="inverse"), codes, act, out)
    assert x.shape == (4, 13) and float(x[0, -1]) == 3.0 and float(y[0, 0]) == 2.0
    # host arrays stay on the host (an eager join on the device compiles per shape)
    x, y = model_io(CFG, *(np.asarray(a) for a in (codes, act, out)))
    assert isinstance(x, np.ndarray) and x.shape == (4, 13) and float(x[0, -1]) == 2.0


def test_adam_matches_optax_adam():
    """The reciprocal-form Adam (bit-identical across device counts) is optax.adam's update."""
    import optax

    from im.minibatch import adam

    rng = np.random.default_rng(3)
    params = {"w": jnp.asarray(rng.normal(size=(13, 8)), jnp.float32),
              "b": jnp.zeros(8, jnp.float32)}
    ours, ref = adam(1e-3), optax.adam(1e-3)
    s_ours, s_ref = ours.init(params), ref.init(params)
    # jitted, as training runs them: one program each (eagerly, every operation compiles alone)
    update_ours, update_ref = jax.jit(ours.update), jax.jit(ref.update)
    p_ours = p_ref = params
    for i in range(30):
        g = jax.tree.map(lambda a, i=i: jnp.sin(a * (i + 1)) + 0.1 * a, p_ref)
        u_ours, s_ours = update_ours(g, s_ours)
        u_ref, s_ref = update_ref(g, s_ref)
        p_ours, p_ref = optax.apply_updates(p_ours, u_ours), optax.apply_updates(p_ref, u_ref)
        for k in params:
            np.testing.assert_allclose(u_ours[k], u_ref[k], rtol=1e-5, atol=1e-10)
    assert int(s_ours.count) == 30
    for k in params:
        np.testing.assert_allclose(p_ours[k], p_ref[k], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(s_ours.nu[k], s_ref[0].nu[k], rtol=1e-5, atol=1e-12)


@pytest.mark.slow  # about 7 s
def test_minibatches_per_iteration_trains_identically(run, pool):
    """Several minibatch updates per loop iteration (the last ones of a pass masked out) train
    exactly as one per iteration: the same parameters and records, bit for bit."""
    key = jax.random.key(21)
    one = run(key, *pool)
    three = jax.jit(make_explorer(dataclasses.replace(CFG, minibatches_per_iteration=3), IN,
                                  OUT).run)(key, *pool)
    for name, a, b in zip(("params", "records"), (one[0].params, one[1]),
                          (three[0].params, three[1]), strict=True):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    with pytest.raises(ValueError, match="minibatches_per_iteration"):
        ExplorationConfig(minibatches_per_iteration=0)


def test_minibatch_updates_follow_the_region_choices_by_hand():
    """Two runs, 3 steps, initial 4 samples, k 2, batch 3, 2 epochs: a pick of a region
    trains on 4 + 2 x (its picks so far) rows, ceil(rows / 3) minibatches an epoch."""
    import dataclasses

    from im.config import ExplorationConfig
    from im.exploration import minibatch_updates

    cfg = dataclasses.replace(ExplorationConfig(), n_regions=3, initial_samples=4, k=2,
                              batch_size=3, epochs=2, max_batches_per_epoch=None,
                              minibatches_per_iteration=2)
    region = np.array([[0, 0, 0], [1, 2, 1]])
    # run 0: 6, 8, 10 rows -> 2, 3, 4 batches; run 1: 6, 6, 8 rows -> 2, 2, 3 batches
    per_run, sequential, iterations = minibatch_updates(cfg, region)
    assert per_run.tolist() == [2 * 9, 2 * 7]
    assert sequential == 2 * (2 + 3 + 4) and iterations == 2 * (1 + 2 + 2)
    capped = minibatch_updates(dataclasses.replace(cfg, max_batches_per_epoch=2), region)
    assert capped[0].tolist() == [12, 12] and capped[1] == 12
