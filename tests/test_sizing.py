"""mjx_sim.sizing: the traced model of an object of any radius equals MuJoCo's compiled one."""

import contextlib
import io

import jax
import mujoco
import numpy as np
import pytest

from mjx_sim import dataset as dataset_mod
from mjx_sim import scene, sizing

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

# read by MuJoCo's visualiser only (mjx never touches them), kept at the reference's values
VISUAL = {".stat.extent", ".stat.center", ".stat.meansize", ".light_poscom0"}
CONVEX = "._impl.mesh_convex"


@pytest.fixture(scope="module")
def scene_cfg():
    return dataset_mod.StageConfigs().scene


def _leaves(model):
    return {jax.tree_util.keystr(p): np.asarray(v)
            for p, v in jax.tree_util.tree_flatten_with_path(model)[0]}


def _rows(a, decimals=6):
    return sorted(map(tuple, np.round(np.asarray(a, np.float64), decimals).tolist()))


def _faces(convex):
    """Each face as (its normal, its distinct vertices), order-free."""
    out = []
    for normal, face in zip(np.asarray(convex.face_normal), np.asarray(convex.face), strict=True):
        out.append((tuple(np.round(normal, 5)), tuple(_rows(np.unique(face, axis=0)))))
    return sorted(out)


def _edges(convex):
    v = np.asarray(convex.vert, np.float64)
    return sorted(tuple(sorted([tuple(np.round(v[i], 6)), tuple(np.round(v[j], 6))]))
                  for i, j in np.asarray(convex.edge))


@pytest.mark.parametrize("object_type", sizing.SIZED_TYPES)
def test_sized_model_equals_mjspec_compiled(scene_cfg, object_type):
    _, sized = sizing.make_sizer(scene_cfg, object_type)
    sized = jax.jit(sized)
    lo, hi = {"cylinder": scene_cfg.objects.cylinder_radius_range,
              "sphere": scene_cfg.objects.sphere_radius_range}[object_type]
    rng = np.random.default_rng(3)
    for r in [lo, hi, *rng.uniform(lo, hi, 3)]:
        spec = mujoco.MjSpec.from_string(scene.scene_xml(scene_cfg, object_type, float(r)))
        compiled = spec.compile()
        want, got = _leaves(mjx.put_model(compiled)), _leaves(sized(r))
        assert want.keys() == got.keys()
        body = compiled.body("object").id
        mass, inertia = scene.object_mass_inertia(scene_cfg.objects, object_type, r)
        np.testing.assert_allclose(compiled.body_mass[body], mass, rtol=1e-12)
        np.testing.assert_allclose(compiled.body_inertia[body], inertia, rtol=1e-12)
        for k in want:
            if k in VISUAL or k.startswith(CONVEX):
                continue
            assert want[k].shape == got[k].shape, k
            if want[k].dtype.kind == "f":
                np.testing.assert_allclose(got[k], want[k], rtol=2e-6, atol=1e-9, err_msg=k)
            else:
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        for a, b in zip(mjx.put_model(compiled)._impl.mesh_convex, sized(r)._impl.mesh_convex,
                        strict=True):
            assert _rows(a.vert) == _rows(b.vert)
            assert _faces(a) == _faces(b)
            assert _edges(a) == _edges(b)


def test_sized_model_traces_under_vmap(scene_cfg):
    _, sized = sizing.make_sizer(scene_cfg, "sphere")
    radii = np.array([0.03, 0.05, 0.075], np.float32)
    masses = jax.jit(jax.vmap(lambda r: sized(r).body_mass))(radii)
    want = scene.object_mass_inertia(scene_cfg.objects, "sphere", radii)[0]
    body = sizing.make_sizer(scene_cfg, "sphere")[0].body("object").id
    np.testing.assert_allclose(masses[:, body], want, rtol=1e-6)


def test_the_cup_has_no_size(scene_cfg):
    with pytest.raises(ValueError, match="only"):
        sizing.make_sizer(scene_cfg, "cup")


@pytest.mark.slow
def test_sized_sphere_feels_the_same_forces_as_the_compiled_one(scene_cfg):
    """Forward dynamics at the instant the fingers first touch a sphere off the grid: the
    sized model's accelerations are the compiled model's. (A cylinder's table contacts are 4 of
    its 20 bottom vertices, picked in the hull's vertex order, which MuJoCo's hull numbering
    varies with the radius: equally valid supports, different contact points.)"""
    from mjx_sim import rollout

    configs = dataset_mod.StageConfigs()
    _, sized = sizing.make_sizer(scene_cfg, "sphere")
    r = 0.0463
    compiled = mujoco.MjSpec.from_string(scene.scene_xml(scene_cfg, "sphere", r)).compile()
    args = rollout.plan_inputs(scene_cfg.objects, "sphere", np.array([r]), np.array([0]),
                               np.zeros((1, 3), np.float32), np.array([0.28]),
                               np.array([1.0]), np.array([2]))
    plan = jax.tree.map(lambda a: a[0], rollout.row_planner(configs.scene, configs.action)(*args))
    d = mujoco.MjData(compiled)
    d.qpos[:] = plan.qpos0
    d.ctrl[:] = np.r_[plan.qpos0[:6], [plan.finger_open] * 2]
    substeps = int(round(configs.action.control_dt / scene_cfg.timestep))
    for target in plan.arm_targets:
        d.ctrl[:6] = target
        mujoco.mj_step(compiled, d, nstep=substeps)
        if d.ncon and rollout.contact_pair_mask(compiled, d.contact.geom[:d.ncon]).any():
            break
    else:
        pytest.fail("the hand never touched the sphere")
    forward = jax.jit(mjx.forward)
    qacc = []
    for model in (sized(r), mjx.put_model(compiled)):
        data = mjx.make_data(model).replace(qpos=d.qpos.astype(np.float32),
                                            qvel=d.qvel.astype(np.float32),
                                            ctrl=d.ctrl.astype(np.float32))
        qacc.append(np.asarray(forward(model, data).qacc))
    assert np.abs(qacc[1]).max() > 1.0  # the contact pushes: a real test of the forces
    np.testing.assert_allclose(qacc[0], qacc[1], atol=1e-4 * np.abs(qacc[1]).max())
