"""UR10 kinematics: the JAX DH chain equals MuJoCo's body chain; IK reaches every path pose."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_sim import actions, kinematics, scene


@pytest.fixture(scope="module")
def arm_model(configs):
    return mujoco.MjModel.from_xml_string(scene.scene_xml(configs.scene, "sphere", 0.05))


def test_forward_kinematics_matches_mujoco(arm_model, configs):
    d = mujoco.MjData(arm_model)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (5, 6)):
        d.qpos[:6] = q
        mujoco.mj_kinematics(arm_model, d)
        pos, rot = kinematics.forward(jnp.asarray(q), jnp.asarray(configs.scene.base_pos),
                                      jnp.asarray(configs.scene.gripper.tcp_offset))
        np.testing.assert_allclose(pos, d.site("tcp").xpos, atol=1e-6)
        np.testing.assert_allclose(rot, d.site("tcp").xmat.reshape(3, 3), atol=1e-6)


def test_ur10_dh_link_lengths(arm_model):
    """Upper arm and forearm lengths are Universal Robots' a2, a3 (0.612 m, 0.5723 m)."""
    d = mujoco.MjData(arm_model)
    mujoco.mj_kinematics(arm_model, d)
    upper = np.linalg.norm(d.body("link3").xpos - d.body("link2").xpos)
    fore = np.linalg.norm(d.body("link4").xpos - d.body("link3").xpos)
    assert upper == pytest.approx(0.612, abs=1e-6)
    assert fore == pytest.approx(0.5723, abs=1e-6)


def _frame_heights(q, base):
    t = jnp.eye(4).at[:3, 3].set(base)
    zs = []
    for i in range(6):
        t = t @ kinematics.dh_transform(q[i], kinematics.UR10_DH_D[i], kinematics.UR10_DH_A[i],
                                        kinematics.UR10_DH_ALPHA[i])
        zs.append(t[2, 3])
    return jnp.stack(zs)


def test_ik_reaches_whole_paths(configs):
    """Every pose of 16 paths (extreme radii, all around) is reached: position to 1e-5 m,
    orientation to 0.1 deg, joints inside +-2 pi, and no arm joint below the table."""
    cfg, acfg = configs.scene, configs.action
    solve = kinematics.make_ik_solver(cfg.base_pos, cfg.gripper.tcp_offset)
    base = jnp.asarray(cfg.base_pos)
    tcp = jnp.asarray(cfg.gripper.tcp_offset)

    def one(r, phi):
        pos, rot = actions.tool_path(acfg, jnp.asarray(cfg.object_xy), r, phi)
        qs, errs = solve(pos, rot)
        fk_pos, fk_rot = jax.vmap(lambda q: kinematics.forward(q, base, tcp))(qs)
        cos = (jnp.einsum("tij,tij->t", fk_rot, rot) - 1) / 2
        return qs, jnp.abs(fk_pos - pos).max(), jnp.arccos(jnp.clip(cos, -1, 1)).max(), \
            jax.vmap(lambda q: _frame_heights(q, base))(qs)[:, 1:].min()

    r = jnp.repeat(jnp.asarray(acfg.r_path_range, jnp.float32), 8)
    phi = jnp.tile(jnp.linspace(0, 2 * np.pi, 8, endpoint=False), 2)
    qs, pos_err, ang_err, min_z = jax.jit(jax.vmap(one))(r, phi)
    assert float(pos_err.max()) < 1e-5
    assert float(np.rad2deg(ang_err.max())) < 0.1
    assert float(jnp.abs(qs).max()) < 2 * np.pi
    assert float(min_z.min()) > 0.05
