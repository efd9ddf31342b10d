"""The reach-and-enclose path: geometry of the semicircle, timing, tool orientation."""

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_sim import actions

CENTRE = np.array([0.75, 0.0])


@pytest.mark.parametrize("phi", [0.0, 1.0, np.pi, 5.5])
def test_semicircle_geometry(phi):
    cfg = actions.ActionConfig()
    r = 0.3
    theta = jnp.linspace(0, np.pi, 101)
    pts = np.stack([np.asarray(actions.semicircle(CENTRE, r, phi, t, cfg.z_low)) for t in theta])
    u = np.array([np.cos(phi), np.sin(phi), 0.0])
    # start and end at the same height z_low + r, displaced by +r u and -r u
    np.testing.assert_allclose(pts[0], [*(CENTRE + r * u[:2]), cfg.z_low + r], atol=1e-6)
    np.testing.assert_allclose(pts[-1], [*(CENTRE - r * u[:2]), cfg.z_low + r], atol=1e-6)
    # the lowest point is halfway, on the object's axis, at the clearance height
    assert np.argmin(pts[:, 2]) == 50
    np.testing.assert_allclose(pts[50], [*CENTRE, cfg.z_low], atol=1e-6)
    # every point is r from the circle's centre, in the vertical plane through the axis along u
    centre3 = np.array([*CENTRE, cfg.z_low + r])
    np.testing.assert_allclose(np.linalg.norm(pts - centre3, axis=1), r, atol=1e-6)
    normal = np.cross(u, [0, 0, 1])
    np.testing.assert_allclose((pts - centre3) @ normal, 0.0, atol=1e-6)
    assert np.all(pts[:, 2] <= cfg.z_low + r + 1e-6)


def test_tool_path_timing():
    cfg = actions.ActionConfig()
    pos, rot = actions.tool_path(cfg, CENTRE, 0.28, 0.7)
    pos = np.asarray(pos)
    assert pos.shape == (cfg.n_ticks + 1, 3) and rot.shape == (cfg.n_ticks + 1, 3, 3)
    dt = cfg.control_dt
    lowest = int(round(cfg.reach_time / dt))
    rise = int(round((cfg.reach_time + cfg.enclose_time) / dt))
    end = int(round((cfg.reach_time + cfg.enclose_time + cfg.withdraw_time) / dt))
    np.testing.assert_allclose(pos[lowest:rise + 1], np.tile([*CENTRE, cfg.z_low], (rise - lowest
                                                                                  + 1, 1)),
                               atol=1e-6)  # the pause at the object
    # arrives at the end point (float32 time rounding at the arrival tick) and holds it
    np.testing.assert_allclose(pos[end], pos[-1], atol=1e-4)
    assert np.allclose(pos[end + 1:], pos[-1], atol=1e-6)
    speeds = np.linalg.norm(np.diff(pos, axis=0), axis=1) / dt
    assert speeds[0] < 0.01 and speeds[lowest - 1] < 0.02  # starts and arrives at rest


def test_tool_rotation_is_a_rotation_with_pitched_fingers():
    pitch = np.deg2rad(40.0)
    for phi in (0.0, 2.0, 4.0):
        rot = np.asarray(actions.tool_rotation(phi, pitch))
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)
        u = np.array([np.cos(phi), np.sin(phi), 0.0])
        z = rot[:, 2]
        assert z @ -u == pytest.approx(np.cos(pitch), abs=1e-6)  # fingers point along -u ...
        assert z[2] == pytest.approx(-np.sin(pitch), abs=1e-6)  # ... pitched down
        assert rot[2, 0] == pytest.approx(0.0, abs=1e-6)  # closing axis is horizontal
        assert rot[:, 0] @ u == pytest.approx(0.0, abs=1e-6)  # and across the approach


def test_action_vector():
    a = actions.action_vector([0.26, 0.3], [0.0, 1.5], [0, 2])
    np.testing.assert_allclose(a, [[0.26, 0.0, 1, 0, 0], [0.3, 1.5, 0, 0, 1]], atol=1e-7)


@pytest.mark.parametrize("kwargs", [dict(r_path_range=(0.3, 0.2)), dict(reach_time=0.0),
                                    dict(control_dt=-1.0), dict(settle_time=-0.1)])
def test_bad_action_config(kwargs):
    with pytest.raises(ValueError):
        actions.ActionConfig(**kwargs)
