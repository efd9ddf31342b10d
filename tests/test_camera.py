"""Tests for mjx_sim.camera: compare with C MuJoCo's ray casting and with closed-form depths.

Renderers are compiled once per module (fixtures) since jit compilation dominates the runtime.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_sim.camera import (
    CameraConfig,
    camera_rays,
    make_depth_renderer,
    make_ray_distance_renderer,
    rendered_geoms,
)

CAM_X, CAM_Y, CAM_Z = CameraConfig().position

# Every supported type, some tilted, a finite tilted plane, plus geoms the camera must not see: a
# transparent sphere (mj_ray skips it too) and a group-1 "robot" box hovering over the scene.
SCENE_XML = """
<mujoco>
  <asset><material name="grey" rgba=".5 .5 .5 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05"/>
    <geom name="tray" type="plane" size="0.08 0.05 0.01" pos="0.45 0.2 0.03" euler="10 0 0"/>
    <body name="ball" pos="0.6 0.12 0.05">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.05" material="grey"/>
    </body>
    <geom name="can" type="cylinder" size="0.04 0.075" pos="0.75 -0.12 0.075"/>
    <geom name="lying_can" type="cylinder" size="0.03 0.06" pos="0.45 -0.15 0.03"
          euler="90 0 30"/>
    <geom name="pill" type="capsule" size="0.03 0.07" pos="0.85 0.15 0.05" euler="0 70 20"/>
    <geom name="brick" type="box" size="0.05 0.03 0.02" pos="0.58 -0.02 0.06" euler="20 30 40"/>
    <geom name="egg" type="ellipsoid" size="0.04 0.03 0.02" pos="0.8 0.0 0.05" euler="0 30 0"/>
    <geom name="ghost" type="sphere" size="0.05" pos="0.65 0.25 0.1" rgba="1 0 0 0"/>
    <geom name="robot" type="box" group="1" size="0.1 0.1 0.02" pos="0.75 0 0.4"/>
  </worldbody>
</mujoco>
"""

# One geom of each solid type, all axis-aligned; scenes place one under the camera, park the rest.
ANALYTIC_XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05"/>
    <geom name="ball" type="sphere" size="0.05"/>
    <geom name="can" type="cylinder" size="0.03 0.06"/>
    <geom name="brick" type="box" size="0.04 0.03 0.025"/>
    <geom name="pill" type="capsule" size="0.02 0.03"/>
  </worldbody>
</mujoco>
"""
PARKED = np.array([5.0, 5.0, 0.1])  # far outside the field of view
SMALL = CameraConfig(width=33, height=33)  # odd size: the centre pixel's ray is the optical axis


def mujoco_ray_distances(m, d, cfg: CameraConfig, groups=None):
    """C MuJoCo's mj_multiRay on the camera's rays, misses mapped to far: (dist[H, W], geomid)."""
    origin, dirs = camera_rays(cfg)
    geomgroup = np.zeros(mujoco.mjNGROUP, np.uint8)
    geomgroup[list(cfg.geomgroups if groups is None else groups)] = 1
    nray = cfg.height * cfg.width
    geomid = np.zeros(nray, np.int32)
    dist = np.zeros(nray, np.float64)
    vec = np.ascontiguousarray(dirs.reshape(-1), dtype=np.float64)
    mujoco.mj_multiRay(m, d, origin, vec, geomgroup, 1, -1, geomid, dist, None, nray, 1e10)
    dist = np.where(dist < 0, cfg.far, np.minimum(dist, cfg.far))
    return dist.reshape(cfg.height, cfg.width), geomid.reshape(cfg.height, cfg.width)


def scene_inputs(m, d):
    return d.geom_xpos.copy(), d.geom_xmat.copy(), m.geom_size.copy()


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(SCENE_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


@pytest.fixture(scope="module")
def analytic():
    """(model, jitted z-depth renderer, jitted vmapped renderer, scene builder) at 33x33."""
    m = mujoco.MjModel.from_xml_string(ANALYTIC_XML)
    render = make_depth_renderer(m, SMALL)

    def place(**positions):
        """Inputs with the named geoms at the given positions and every other non-plane parked."""
        xpos = np.tile(PARKED, (m.ngeom, 1))
        xpos[0] = 0.0
        for name, pos in positions.items():
            xpos[m.geom(name).id] = pos
        xmat = np.tile(np.eye(3).reshape(9), (m.ngeom, 1))
        return xpos, xmat, m.geom_size.copy()

    return m, jax.jit(render), jax.jit(jax.vmap(render)), place


def test_matches_mj_multi_ray_full_resolution(scene):
    """Ray distances at the default 128x128 agree with mj_multiRay in every pixel."""
    m, d = scene
    cfg = CameraConfig()
    ours = np.asarray(jax.jit(make_ray_distance_renderer(m, cfg))(*scene_inputs(m, d)))
    ref, geomid = mujoco_ray_distances(m, d, cfg)
    assert np.isfinite(ours).all()
    assert np.abs(ours - ref).max() <= 1e-3
    # The scene must actually exercise every rendered geom, and never the invisible ones.
    hit = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in np.unique(geomid)}
    assert hit == {"floor", "tray", "ball", "can", "lying_can", "pill", "brick", "egg"}

    # mj_ray, one ray at a time, on the first pixel showing each geom.
    origin, dirs = camera_rays(cfg)
    geomgroup = np.array([1, 0, 0, 0, 0, 0], np.uint8)
    for g in np.unique(geomid):
        i, j = np.argwhere(geomid == g)[0]
        found = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(m, d, origin, dirs[i, j].copy(), geomgroup, 1, -1, found)
        assert found[0] == g
        assert abs(ours[i, j] - dist) <= 1e-3


def test_z_depth_matches_mujoco_non_square_moved_camera(scene):
    """z-depth = ray distance * cos(angle to the axis), for a non-square image and other pose."""
    m, d = scene
    cfg = CameraConfig(width=40, height=24, fovy_deg=60.0, position=(0.62, 0.03, 0.6))
    ours = np.asarray(jax.jit(make_depth_renderer(m, cfg))(*scene_inputs(m, d)))
    ref, _ = mujoco_ray_distances(m, d, cfg)
    _, dirs = camera_rays(cfg)
    ref = np.minimum(ref * -dirs[..., 2], cfg.far)
    assert np.abs(ours - ref).max() <= 1e-3


def test_geomgroups_select_rendered_geoms(scene):
    """The group-1 box is invisible by default and occludes the centre when group 1 is on."""
    m, d = scene
    default_cfg = CameraConfig(width=32, height=32)
    default = np.asarray(jax.jit(make_ray_distance_renderer(m, default_cfg))(*scene_inputs(m, d)))
    cfg = CameraConfig(width=32, height=32, geomgroups=(0, 1))
    ours = np.asarray(jax.jit(make_ray_distance_renderer(m, cfg))(*scene_inputs(m, d)))
    ref, _ = mujoco_ray_distances(m, d, cfg)
    assert np.abs(ours - ref).max() <= 1e-3
    box_top = 0.4 + 0.02
    centre = slice(14, 18)
    assert np.all(ours[centre, centre] < CAM_Z - box_top + 1e-3)  # near the box's top face
    assert np.all(default[centre, centre] > CAM_Z - box_top + 0.05)  # seen through it


@pytest.mark.parametrize(
    ("geom", "top"),
    [("ball", 2 * 0.05), ("can", 2 * 0.06), ("brick", 2 * 0.025), ("pill", 2 * (0.03 + 0.02))],
)
def test_centre_depth_of_object_resting_on_plane(analytic, geom, top):
    """An object resting on the floor under the camera reads camera height minus its height."""
    m, render, _, place = analytic
    centre_z = top / 2
    depth = np.asarray(render(*place(**{geom: (CAM_X, CAM_Y, centre_z)})))
    assert depth[16, 16] == pytest.approx(CAM_Z - top, abs=1e-4)
    assert depth.min() == pytest.approx(CAM_Z - top, abs=1e-4)  # nothing is nearer than the top


def test_empty_scene_reads_camera_height(analytic):
    """z-depth of the floor plane z = 0 is the camera height in every pixel."""
    _, render, _, place = analytic
    depth = np.asarray(render(*place()))
    np.testing.assert_allclose(depth, CAM_Z, atol=1e-5)


def test_image_orientation(analytic):
    """Image up is world +x, image right is world -y."""
    _, render, _, place = analytic
    ahead = np.asarray(render(*place(ball=(CAM_X + 0.15, CAM_Y, 0.05))))
    right = np.asarray(render(*place(ball=(CAM_X, CAM_Y - 0.15, 0.05))))
    i, j = np.unravel_index(np.argmin(ahead), ahead.shape)
    assert i < 16 and j == 16
    i, j = np.unravel_index(np.argmin(right), right.shape)
    assert i == 16 and j > 16


def test_far_and_miss(analytic):
    """Rays hitting nothing read far: look up from below the floor (planes are one-sided)."""
    m = analytic[0]
    cfg = CameraConfig(width=8, height=8, position=(0.0, 0.0, -1.0), far=1.5)
    _, _, _, place = analytic
    depth = np.asarray(jax.jit(make_depth_renderer(m, cfg))(*place()))
    np.testing.assert_array_equal(depth, np.float32(1.5))


def test_vmap_matches_single_calls(analytic):
    """A vmapped batch of 3 scenes (different positions and sizes) equals 3 single calls."""
    m, render, render_batch, place = analytic
    scenes = [
        place(ball=(0.6, 0.05, 0.05), can=(0.7, -0.1, 0.06)),
        place(brick=(0.65, 0.0, 0.025), pill=(0.5, 0.1, 0.05)),
        place(ball=(0.7, -0.05, 0.05), brick=(0.55, 0.1, 0.025)),
    ]
    xpos, xmat, size = (np.stack(x) for x in zip(*scenes, strict=True))
    size[2, m.geom("ball").id, 0] = 0.08  # per-scene sizes are inputs too
    batch = np.asarray(render_batch(jnp.asarray(xpos), jnp.asarray(xmat), jnp.asarray(size)))
    assert batch.shape == (3, SMALL.height, SMALL.width)
    for k in range(3):
        np.testing.assert_allclose(batch[k], render(xpos[k], xmat[k], size[k]), atol=1e-6)
    assert not np.allclose(batch[0], batch[1])


def test_camera_rays_geometry():
    cfg = CameraConfig(width=5, height=3, fovy_deg=60.0)
    origin, dirs = camera_rays(cfg)
    np.testing.assert_array_equal(origin, cfg.position)
    assert dirs.shape == (3, 5, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    np.testing.assert_allclose(dirs[1, 2], [0.0, 0.0, -1.0], atol=1e-12)
    # Top-row ray through a pixel centre: tan(angle) = tan(fovy / 2) * (H - 1) / H, towards +x.
    angle = math.atan(math.tan(math.radians(30.0)) * 2 / 3)
    np.testing.assert_allclose(dirs[0, 2], [math.sin(angle), 0.0, -math.cos(angle)], atol=1e-12)
    assert dirs[1, 4, 1] < 0 and dirs[1, 0, 1] > 0  # image right is world -y


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"height": -3},
        {"width": 2.5},
        {"fovy_deg": 0.0},
        {"fovy_deg": 180.0},
        {"far": 0.0},
        {"far": float("inf")},
        {"position": (0.0, 0.0)},
        {"geomgroups": ()},
        {"geomgroups": (6,)},
    ],
)
def test_bad_config_raises(kwargs):
    with pytest.raises(ValueError, match="CameraConfig"):
        CameraConfig(**kwargs)


@pytest.mark.parametrize(
    "asset",
    [
        '<mesh name="a" vertex="0 0 0 .1 0 0 0 .1 0 0 0 .1"/>',
        '<hfield name="a" nrow="2" ncol="2" size="1 1 .1 .1"/>',
    ],
)
def test_unsupported_geom_type_raises(asset):
    kind = "mesh" if "mesh" in asset else "hfield"

    def model(group):
        xml = f"""<mujoco><asset>{asset}</asset><worldbody>
            <geom type="plane" size="1 1 .1"/>
            <geom name="odd" type="{kind}" {kind}="a" group="{group}"/>
            </worldbody></mujoco>"""
        return mujoco.MjModel.from_xml_string(xml)

    with pytest.raises(ValueError, match=f"'odd'.*mjGEOM_{kind.upper()}"):
        make_depth_renderer(model(0), SMALL)
    assert list(rendered_geoms(model(2), SMALL)) == [int(mujoco.mjtGeom.mjGEOM_PLANE)]


def test_bad_input_shape_raises(analytic):
    m, _, _, place = analytic
    render = make_depth_renderer(m, SMALL)
    xpos, xmat, size = place()
    with pytest.raises(ValueError, match="geom_xpos"):
        render(xpos[:-1], xmat, size)
    with pytest.raises(ValueError, match="geom_xmat"):
        render(xpos, xmat[:, :4], size)
