"""The candidates' world in traceable JAX (mjx_sim.live_world): proposals in the paper's
ranges, depth images equal to the host renderer's, rollouts dispatched by object type."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_sim import actions, candidates, live_world, scene


def test_traced_proposals_stay_in_the_papers_ranges(configs):
    c = jax.jit(lambda key: live_world.propose(key, 3000, configs))(jax.random.key(0))
    c = candidates.Candidates(*(np.asarray(a) for a in c))
    o = configs.scene.objects
    assert set(c.object_type.tolist()) == {0, 1, 2} and set(c.gripper.tolist()) == {0, 1, 2}
    for t, name in enumerate(scene.OBJECT_TYPES):
        v = c.value[c.object_type == t]
        lo, hi = candidates.value_range(o, name)
        assert lo <= v.min() and v.max() <= hi and len(np.unique(v)) == len(v)  # continuous
        assert v.min() < lo + 0.01 * (hi - lo) and v.max() > hi - 0.01 * (hi - lo)
    lo, hi = configs.action.r_path_range
    assert lo <= c.r_path.min() and c.r_path.max() <= hi
    assert 0 <= c.phi_path.min() and c.phi_path.max() <= 2 * np.pi
    assert np.std(c.noise[:, :2]) == pytest.approx(configs.dataset.noise_xy, rel=0.05)
    assert np.std(c.noise[:, 2]) == pytest.approx(configs.dataset.noise_yaw, rel=0.05)
    a = np.asarray(live_world.action(jax.tree.map(jnp.asarray, c)))
    np.testing.assert_array_equal(a, actions.action_vector(c.r_path, c.phi_path, c.gripper))
    other = live_world.propose(jax.random.key(1), 3000, configs)
    assert not np.array_equal(np.asarray(other.value), c.value)


def test_traced_depth_images_equal_the_host_renderers(configs):
    """Every type's object at any value, as `candidates.render` draws it (float32 poses: the
    cup's turned geoms within 1e-6 m)."""
    c = live_world.propose(jax.random.key(2), 96, configs)
    images = np.asarray(jax.jit(live_world.make_renderer(configs))(c))
    host = candidates.render(configs, candidates.Candidates(*(np.asarray(a) for a in c)))
    types = np.asarray(c.object_type)
    assert images.shape == host.shape and len(set(types.tolist())) == 3
    for t in range(3):
        diff = np.abs(images[types == t] - host[types == t]).max()
        assert diff < (1e-6 if scene.OBJECT_TYPES[t] == "cup" else 1e-7), (t, diff)
    # the type and the value are seen (two radii closer than a pixel may draw alike)
    assert len(np.unique(images.reshape(len(images), -1), axis=0)) > 0.9 * len(images)


def _branch(t):
    def run(x):
        return {"type": jnp.full(x["a"].shape[:1], t, jnp.int32),
                "a": x["a"] * (t + 1.0), "b": x["b"] + jnp.float32(t), "n": jnp.ones_like(x["a"])}
    return run


@pytest.mark.parametrize("n,chunk", [(40, 8), (37, 5), (10, 16), (12, 1)])
def test_dispatch_by_type_runs_each_active_item_through_its_types_branch(n, chunk):
    rng = np.random.default_rng(n)
    fn = jax.jit(lambda t, a, items: live_world.dispatch_by_type(
        t, a, items, [_branch(0), _branch(1), _branch(2)], min(chunk, n)))
    for trial in range(4):
        types = rng.integers(0, 3, n)
        if trial == 0:
            types[:] = 2  # one type alone: its run spans every chunk
        active = rng.uniform(size=n) < (1.0 if trial == 1 else 0.7)
        a = rng.normal(size=n).astype(np.float32)
        b = rng.normal(size=(n, 2)).astype(np.float32)
        out = jax.tree.map(np.asarray, fn(jnp.asarray(types), jnp.asarray(active),
                                          {"a": jnp.asarray(a), "b": jnp.asarray(b)}))
        np.testing.assert_array_equal(out["type"], np.where(active, types, 0))
        scale = (types + 1).astype(np.float32)
        np.testing.assert_array_equal(out["a"], np.where(active, a * scale, 0))
        np.testing.assert_array_equal(out["b"], np.where(active[:, None],
                                                         b + types[:, None].astype(np.float32), 0))


def test_dispatch_evaluates_the_active_items_and_at_most_two_chunks_more():
    """Counting evaluations: a branch call reports its chunk through a callback; the number
    of items evaluated is the active count plus the padding of each type's last chunk."""
    seen = []

    def counting(t):
        def run(x):
            jax.debug.callback(lambda: seen.append(t))
            return _branch(t)(x)
        return run

    n, chunk = 60, 8
    rng = np.random.default_rng(3)
    types = rng.integers(0, 3, n)
    active = rng.uniform(size=n) < 0.8
    # jitted, as the simulator runs it: one program (eagerly, every operation compiles alone)
    jax.block_until_ready(jax.jit(lambda ty, act, items: live_world.dispatch_by_type(
        ty, act, items, [counting(t) for t in range(3)], chunk))(
        jnp.asarray(types), jnp.asarray(active), {"a": jnp.zeros(n), "b": jnp.zeros((n, 2))}))
    counts = np.bincount(types[active], minlength=3)
    assert sorted(seen) == sorted(t for t in range(3) for _ in range(-(-counts[t] // chunk)))
    assert len(seen) * chunk <= active.sum() + 2 * chunk


@pytest.mark.slow  # about 2 min on 2 cores: three MJX rollouts compiled in one program
def test_traced_simulator_gives_each_candidate_its_own_types_model_and_size(configs):
    """A short action whose hand passes wide of the object: every object stays where its plan
    put it, which holds only if each candidate ran on its own type's model at its own size (a
    sphere rests on its radius, a cylinder on half its height; another type's or size's model
    would drop or lift it). Inactive candidates read zeros, not valid."""
    import dataclasses

    short = dataclasses.replace(configs.action, reach_time=0.04, enclose_time=0.0,
                                withdraw_time=0.04, settle_time=0.04, slow_descent=0.0,
                                slow_lift=0.0)
    cfgs = dataclasses.replace(configs, action=short)
    c = live_world.propose(jax.random.key(1), 14, cfgs)
    # the extremes of the radius ranges, where a wrong size shows most
    lo, hi = (np.array([candidates.value_range(cfgs.scene.objects, t)[i] if t != "cup" else 1.0
                        for t in scene.OBJECT_TYPES]) for i in (0, 1))
    types = np.asarray(c.object_type)
    value = np.where(np.arange(14) % 2, hi[types], lo[types]).astype(np.float32)
    value = np.where(types == 0, np.asarray(c.value), value)
    # a path that passes wide of every object (checked in C MuJoCo)
    c = c._replace(value=jnp.asarray(value), r_path=jnp.full(14, 0.31),
                   phi_path=jnp.full(14, 3.0))
    active = np.arange(14) % 5 != 4
    outcome, lifted, valid = jax.tree.map(np.asarray, jax.jit(
        live_world.make_simulator(cfgs, chunk=4))(c, jnp.asarray(active)))
    assert len(set(types[active].tolist())) == 3
    assert valid[active].all() and not lifted.any()
    assert np.abs(outcome[active, :3]).max() < 2e-3
    np.testing.assert_allclose(outcome[active, 4], 1.0, atol=1e-4)  # cos(dyaw): no turn
    assert not valid[~active].any() and not outcome[~active].any()
    with pytest.raises(ValueError, match="chunk must be"):
        live_world.make_simulator(cfgs, chunk=0)
