"""Interactions off the grid (mjx_sim.candidates): drawn in the paper's ranges, rendered and
simulated as the dataset renders and simulates its grid."""

import dataclasses

import numpy as np
import pytest

from mjx_sim import actions, candidates, dataset, devices, scene

TINY = dataset.DatasetConfig(n_object_values=2, n_path_radii=2, n_directions=2, engine="c",
                             seed=4)


@pytest.fixture(scope="module")
def tiny(configs):
    cfgs = dataclasses.replace(configs, dataset=TINY)
    return cfgs, dataset.generate(cfgs, progress=False, log=None)


def grid_candidates(cfgs, data, rows):
    """The dataset rows as candidates, with the grid's exact (float64) values."""
    values = {t: scene.object_size_values(cfgs.scene.objects, t, TINY.n_object_values)
              for t in scene.OBJECT_TYPES}
    exact = np.array([values[scene.OBJECT_TYPES[t]][i]
                      for t, i in zip(data.object_type[rows], data.object_index[rows],
                                      strict=True)])
    r_grid = np.linspace(*cfgs.action.r_path_range, TINY.n_path_radii)
    r_path = r_grid[np.argmin(np.abs(data.action[rows, 0, None] - r_grid[None]), axis=1)]
    step = 2 * np.pi / TINY.n_directions
    return candidates.Candidates(data.object_type[rows].astype(int), exact, data.noise[rows],
                                 r_path, np.round(data.action[rows, 1] / step) * step,
                                 data.gripper[rows])


def test_proposals_stay_in_the_papers_ranges(configs):
    c = candidates.propose(np.random.default_rng(0), 3000, configs)
    o = configs.scene.objects
    assert set(c.object_type.tolist()) == {0, 1, 2} and set(c.gripper.tolist()) == {0, 1, 2}
    for t, name in enumerate(scene.OBJECT_TYPES):
        v = c.value[c.object_type == t]
        lo, hi = candidates.value_range(o, name)
        assert lo <= v.min() and v.max() < hi and len(np.unique(v)) == len(v)  # continuous
    assert configs.action.r_path_range[0] <= c.r_path.min() <= c.r_path.max() <= 0.31
    assert 0 <= c.phi_path.min() and c.phi_path.max() < 2 * np.pi
    assert np.std(c.noise[:, :2]) == pytest.approx(configs.dataset.noise_xy, rel=0.05)
    assert np.std(c.noise[:, 2]) == pytest.approx(configs.dataset.noise_yaw, rel=0.05)
    a = c.action()
    assert a.shape == (3000, 5) and np.all(a[:, 2:].sum(axis=1) == 1)
    np.testing.assert_array_equal(a, actions.action_vector(c.r_path, c.phi_path, c.gripper))
    again = candidates.propose(np.random.default_rng(0), 3000, configs)
    for x, y in zip(c, again, strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="n must be"):
        candidates.propose(np.random.default_rng(0), -1, configs)



def test_proposals_on_object_levels_lie_on_them_and_are_found_again(configs):
    """LiveConfig.object_levels: each value one of its type's levels (the midpoints of equal
    bins of its range), and `object_level` recovers the level drawn, from numpy's float64
    and from the traced proposals' float32 alike."""
    import jax
    import jax.numpy as jnp

    from mjx_sim import live_world

    levels, o = 8, configs.scene.objects
    c = candidates.propose(np.random.default_rng(0), 600, configs, levels)
    traced = candidates.Candidates(*(np.asarray(a) for a in jax.jit(
        lambda key: live_world.propose(key, 600, configs, levels))(jax.random.key(0))))
    for cands, rtol in ((c, 0.0), (traced, 3e-7)):  # the traced values: float32 arithmetic
        found = candidates.object_level(cands.object_type, cands.value, o, levels)
        for t, name in enumerate(scene.OBJECT_TYPES):
            lo, hi = candidates.value_range(o, name)
            of_type = cands.object_type == t
            lattice = lo + (hi - lo) * candidates.level_units(levels)
            np.testing.assert_allclose(cands.value[of_type], lattice[found[of_type]], rtol=rtol)
            assert set(found[of_type].tolist()) == set(range(levels))  # every level drawn
        jitted = jax.jit(lambda t, v: candidates.object_level(t, v, o, levels, jnp))(
            cands.object_type, cands.value)
        np.testing.assert_array_equal(np.asarray(jitted), found)
    # a value between two levels is given the nearest
    lo, hi = candidates.value_range(o, "sphere")
    t = scene.OBJECT_TYPES.index("sphere")
    near = lo + (hi - lo) * np.array([0.0, 0.24 / levels, 1.49 / levels, 1.0])
    assert candidates.object_level(np.full(4, t), near, o, levels).tolist() == [0, 0, 1, 7]
    with pytest.raises(ValueError, match="levels must be >= 0"):
        candidates.propose(np.random.default_rng(0), 3, configs, -2)


def test_shared_objects_repeat_the_first_ones_and_keep_every_action(configs):
    import jax
    import jax.numpy as jnp

    c = candidates.propose(np.random.default_rng(1), 12, configs)
    s = candidates.share_objects(c, 5)
    for j in range(12):  # candidate j has candidate j % 5's object, its own action
        for f in ("object_type", "value", "noise"):
            np.testing.assert_array_equal(getattr(s, f)[j], getattr(c, f)[j % 5])
    np.testing.assert_array_equal(s.action(), c.action())
    assert len({(t, v) for t, v in zip(s.object_type, s.value, strict=True)}) == 5
    for keep in (0, 12):  # every candidate its own object
        assert all(x is y for x, y in zip(candidates.share_objects(c, keep), c, strict=True))
    traced = jax.jit(lambda c: candidates.share_objects(c, 5))(
        candidates.Candidates(*(jnp.asarray(a) for a in c)))
    for x, y in zip(traced, s, strict=True):  # jax holds the float64 values as float32
        np.testing.assert_array_equal(np.asarray(x), np.asarray(jnp.asarray(y)))
    with pytest.raises(ValueError, match="objects must be >= 0"):
        candidates.share_objects(c, -1)


@pytest.mark.slow  # about 15 s: a tiny grid, then its rows again as candidates
def test_grid_values_render_and_simulate_as_the_dataset(tiny):
    cfgs, data = tiny
    # one row per distinct object: its rendered image is the dataset's, pixel for pixel
    first = np.unique(data.image_index, return_index=True)[1]
    c = grid_candidates(cfgs, data, first)
    np.testing.assert_array_equal(candidates.render(cfgs, c), data.images[data.image_index[first]])
    # every row simulated again from its candidate: the dataset's outcome
    rows = np.arange(len(data.valid))
    outcome, lifted, valid = candidates.simulate(cfgs, grid_candidates(cfgs, data, rows))
    np.testing.assert_array_equal(valid, data.valid)
    np.testing.assert_array_equal(lifted, data.lifted)
    np.testing.assert_allclose(outcome[valid], data.outcome[valid], atol=1e-5)


@pytest.mark.slow  # about 6 s
def test_off_grid_sizes_render_and_simulate(configs):
    """Radii between the grid's: a larger sphere or cylinder covers more pixels, every
    candidate simulates to a finite outcome."""
    cfgs = dataclasses.replace(configs, dataset=TINY)
    radii = np.array([0.031, 0.052, 0.074])
    n = len(radii)
    for t in (1, 2):  # cylinder, sphere
        c = candidates.Candidates(np.full(n, t), radii, np.zeros((n, 3), np.float32),
                                  np.full(n, 0.28), np.zeros(n), np.full(n, 2))
        img = candidates.render(cfgs, c)
        # the table is the farthest surface the camera sees; the object is nearer
        covered = (img < img.max(axis=(1, 2), keepdims=True) - 1e-3).sum(axis=(1, 2))
        assert np.all(np.diff(covered) > 0), covered
        outcome, _, valid = candidates.simulate(cfgs, c)
        assert valid.all() and np.isfinite(outcome).all()


def test_buckets_are_few_and_pad_little():
    for steps in (1, 8):
        sizes = {devices.bucket(n, steps) for n in range(1, 4097)}
        for n in range(1, 4097):
            b = devices.bucket(n, steps)
            assert b >= n and b % devices.MIN_BUCKET == 0
            if steps == 8 and n >= 8 * devices.MIN_BUCKET:
                assert b - n < 2 * n / 8
        assert len(sizes) <= (9 if steps == 1 else 28)


@pytest.mark.slow  # about a minute: two MJX engines compiled on the CPU
def test_mjx_engine_simulates_each_candidate_at_its_own_size(configs, monkeypatch):
    """A short action whose hand never reaches the object: every object stays where it was put. A
    sphere rests on its radius only if its collision geometry has that radius (the sized
    model's, not the reference's 0.0525 m); both engines agree; results keep the candidates'
    order through the per-type batches and their padding."""
    from mjx_sim import rollout

    short = dataclasses.replace(configs.action, reach_time=0.04, enclose_time=0.0,
                                withdraw_time=0.04, settle_time=0.04, slow_descent=0.0,
                                slow_lift=0.0)
    cfgs = dataclasses.replace(configs, action=short)
    radii = np.array([0.031, 0.072, 0.02, 0.046])
    types = np.array([2, 2, 1, 2])  # sphere, sphere, cylinder, sphere
    c = candidates.Candidates(types, radii, np.zeros((4, 3), np.float32), np.full(4, 0.31),
                              np.array([3.0, 3.0, 2.5, 3.0]), np.array([2, 0, 0, 2]))
    seen = {}
    real = rollout.outcomes

    def spy(result, cfg):
        seen[len(seen)] = result
        return real(result, cfg)

    monkeypatch.setattr(rollout, "outcomes", spy)
    out = {e: candidates.simulate(cfgs, c, e) for e in ("c", "mjx")}
    res = {e: seen[i] for i, e in enumerate(("c", "mjx"))}
    for e in out:
        outcome, lifted, valid = out[e]
        assert valid.all() and not lifted.any()
        z0, z = res[e].object_qpos0[:, 2], res[e].object_qpos[:, 2]
        np.testing.assert_allclose(z0, np.where(types == 2, radii, 0.075), atol=1e-6)
        np.testing.assert_allclose(z, z0, atol=2e-3, err_msg=e)
        assert np.abs(outcome[:, :3]).max() < 2e-3
    np.testing.assert_allclose(res["mjx"].object_qpos, res["c"].object_qpos, atol=1e-3)
    with pytest.raises(ValueError, match="engine must be one of"):
        candidates.simulate(cfgs, c, "warp")


def test_cup_poses_equal_mujocos_kinematics_bit_for_bit(configs):
    import mujoco

    from mjx_sim import rollout

    model = mujoco.MjModel.from_xml_string(scene.scene_xml(configs.scene, "cup"))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    body = model.body("object").id
    geoms = np.flatnonzero(model.geom_bodyid == body)
    yaws = np.random.default_rng(5).uniform(0, 2 * np.pi, 300).astype(np.float32)
    quats = np.asarray(rollout.yaw_quat(yaws), np.float64)
    xpos, xmat = candidates.cup_geom_poses(model, geoms, data.xpos[body].copy(), quats)
    qadr = model.joint("object").qposadr[0]
    for i, q in enumerate(quats):
        data.qpos[qadr + 3:qadr + 7] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_array_equal(xpos[i], data.geom_xpos[geoms])
        np.testing.assert_array_equal(xmat[i], data.geom_xmat[geoms])
