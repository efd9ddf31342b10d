"""The elliptic cones' Newton Hessian by blocks (`mjx_sim.mjx_solver`) against MJX's dense
assembly, on states of real cup interactions recorded from C MuJoCo."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_sim import dataset, mjx_contacts, mjx_solver, physics, recorded_states, rollout, scene

mjx = rollout.mjx
BATCH = 96  # states checked at once (larger cup batches stalled in jaxlib 0.10's batched
# CPU Cholesky on 2 cores; docs/usage.md)


@pytest.fixture(scope="module")
def cup_states():
    """(MjModel, BATCH states of two cup interactions, the v3 scene: elliptic cones)."""
    cfg = dataset.StageConfigs()
    assert physics.get(physics.DEFAULT).scene.cone == "elliptic"
    m = mujoco.MjModel.from_xml_string(scene.scene_xml(cfg.scene, "cup"))
    states, _, _ = recorded_states.c_states(m, cfg, "cup", 2, 5, np.random.default_rng(3))
    pick = np.linspace(0, len(states[0]) - 1, BATCH).astype(int)  # the whole move
    return m, tuple(a[pick] for a in states)


def _context(blocks: bool):
    """jit(vmap(state -> MJX's solver context at the state's smooth acceleration)): the
    constraint's Hessian is assembled by `_update_gradient` in Context.create."""
    from mujoco.mjx._src import forward, solver

    def one(mx, qpos, qvel, ctrl, act, warm):
        d = mjx.make_data(mx).replace(qpos=qpos, qvel=qvel, ctrl=ctrl, act=act,
                                      qacc_warmstart=warm)
        with mjx_contacts.unique_contacts(), mjx_solver.block_cone_hessian(blocks):
            for stage in (forward.fwd_position, forward.fwd_velocity, forward.fwd_actuation,
                          forward.fwd_acceleration):
                d = stage(mx, d)
            ctx = solver.Context.create(mx, d.replace(qacc=d.qacc_smooth))
        return ctx.Mgrad, ctx.grad, jnp.abs(ctx.h).max()

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0)))


@pytest.mark.slow  # two compiles of a cup's forward pass: about 40 s on 2 cores
def test_block_hessian_gives_mjxs_newton_direction(cup_states):
    """Same context in, the same preconditioned gradient out, to float32 rounding, on states
    where cone blocks are present (a grasp's sliding contacts)."""
    m, states = cup_states
    mx = mjx.put_model(m)
    dense_mgrad, dense_grad, h_max = _context(False)(mx, *states)
    block_mgrad, block_grad, _ = _context(True)(mx, *states)
    dense_mgrad, block_mgrad = np.asarray(dense_mgrad), np.asarray(block_mgrad)
    np.testing.assert_array_equal(np.asarray(dense_grad), np.asarray(block_grad))
    with_cones = np.asarray(h_max) > 0
    assert with_cones.sum() >= 10, "no state with a contact in its cone's middle zone"
    scale = np.abs(dense_mgrad).max(axis=1, keepdims=True) + 1e-12
    rel = np.abs(block_mgrad - dense_mgrad) / scale
    assert rel.max() < 1e-3, rel.max()
    assert np.median(rel[with_cones]) < 1e-5


def test_block_cone_hessian_restores_mjxs_function():
    from mujoco.mjx._src import solver

    original = solver._update_gradient
    with mjx_solver.block_cone_hessian():
        assert solver._update_gradient is not original
        with mjx_solver.block_cone_hessian():  # re-entered: the same replacement
            inner = solver._update_gradient
        assert solver._update_gradient is inner
    assert solver._update_gradient is original
    with mjx_solver.block_cone_hessian(False):
        assert solver._update_gradient is original


def test_block_cone_hessian_without_mjxs_function_is_a_clear_error(monkeypatch):
    from mujoco.mjx._src import solver

    monkeypatch.delattr(solver, "_update_gradient")
    with pytest.raises(RuntimeError, match="block_hessian=False"):
        with mjx_solver.block_cone_hessian():
            pass
    with mjx_solver.block_cone_hessian(False):  # switched off: nothing needed
        pass
