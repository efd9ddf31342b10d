"""Interactions off the grid: objects of any size in the paper's ranges and any action, drawn,
rendered and simulated one batch at a time (the live exploration's world).

A candidate is (object type, object value, placement noise, r_path, phi_path, gripper state);
the value is the cup's yaw in [0, 2 pi) or the cylinder's or sphere's radius in its range
(`scene.ObjectConfig`), continuous rather than one of the grid's `n_object_values`. Rendering
changes the rendered geom's size in one compiled depth renderer per object type (no model is
compiled per size); simulation compiles one MjModel per candidate size, so MuJoCo computes each
object's mass and inertia from its own geometry.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import mujoco
import numpy as np

from mjx_sim import actions, camera, devices, rollout, scene
from mjx_sim import dataset as dataset_mod


class Candidates(NamedTuple):
    """A batch of n interactions to render or simulate (numpy arrays)."""

    object_type: np.ndarray  # [n] int, index into scene.OBJECT_TYPES
    value: np.ndarray  # [n] float: cup yaw (rad) or radius (m)
    noise: np.ndarray  # [n, 3] placement perturbation (dx, dy, dyaw)
    r_path: np.ndarray  # [n] m
    phi_path: np.ndarray  # [n] rad
    gripper: np.ndarray  # [n] int, index into actions.GRIPPER_STATES

    def action(self) -> np.ndarray:
        """[n, 5] the dataset's action vector (r_path, phi_path, gripper one-hot)."""
        return actions.action_vector(self.r_path, self.phi_path, self.gripper)

    def take(self, idx) -> Candidates:
        return Candidates(*(np.asarray(a)[idx] for a in self))


def value_range(objects: scene.ObjectConfig, object_type: str) -> tuple[float, float]:
    """The range a type's value is drawn from: [0, 2 pi) for the cup's yaw, else its radii."""
    if object_type == "cup":
        return 0.0, 2 * np.pi
    return {"cylinder": objects.cylinder_radius_range,
            "sphere": objects.sphere_radius_range}[object_type]


def propose(rng: np.random.Generator, n: int, configs: dataset_mod.StageConfigs) -> Candidates:
    """n candidates drawn uniformly from the paper's continuous ranges: object type, its value,
    r_path, phi_path in [0, 2 pi) and gripper state; placement noise as in the dataset."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    objects, cfg = configs.scene.objects, configs.dataset
    types = rng.integers(0, len(scene.OBJECT_TYPES), n)
    unit = rng.uniform(size=n)
    value = np.zeros(n)
    for t, name in enumerate(scene.OBJECT_TYPES):
        lo, hi = value_range(objects, name)
        value[types == t] = lo + (hi - lo) * unit[types == t]
    noise = np.concatenate([rng.normal(0.0, cfg.noise_xy, (n, 2)),
                            rng.normal(0.0, cfg.noise_yaw, (n, 1))], axis=1)
    lo, hi = configs.action.r_path_range
    return Candidates(object_type=types, value=value, noise=noise.astype(np.float32),
                      r_path=rng.uniform(lo, hi, n), phi_path=rng.uniform(0.0, 2 * np.pi, n),
                      gripper=rng.integers(0, len(actions.GRIPPER_STATES), n))


@functools.lru_cache(maxsize=8)
def _type_renderer(configs: dataset_mod.StageConfigs, object_type: str):
    """(model, jitted vmapped renderer, id of the geom whose size is the value, object qpos
    address) of one object type."""
    lo, hi = value_range(configs.scene.objects, object_type)
    radius = None if object_type == "cup" else (lo + hi) / 2
    model = mujoco.MjModel.from_xml_string(scene.scene_xml(configs.scene, object_type, radius))
    sized = None
    if object_type != "cup":  # the geom the camera sees: the exact cylinder, or the sphere
        sized = model.geom("obj_visual" if object_type == "cylinder"
                           and configs.scene.objects.cylinder_collider == "mesh"
                           else "obj_body").id
    render = jax.jit(jax.vmap(camera.make_depth_renderer(model, configs.camera)))
    return model, render, sized, model.joint("object").qposadr[0]


MIN_BUCKET = 16


def bucket(n: int) -> int:
    """The padded batch length for n items: the next power of two, at least MIN_BUCKET (few
    shapes, few compiles)."""
    return max(1 << max(int(n) - 1, 0).bit_length(), MIN_BUCKET)


def _pad(a, size: int):
    """a with its first row repeated up to `size` rows."""
    a = np.asarray(a)
    return np.concatenate([a, np.repeat(a[:1], size - len(a), axis=0)]) if len(a) < size else a


def render(configs: dataset_mod.StageConfigs, cands: Candidates) -> np.ndarray:
    """Depth images [n, H, W] of each candidate's object at its nominal pose (no placement
    noise), as the dataset renders its grid objects. Each type's batch is padded to a
    `bucket` length (few shapes, few compiles)."""
    n = len(cands.value)
    out = np.zeros((n, configs.camera.height, configs.camera.width), np.float32)
    for t, name in enumerate(scene.OBJECT_TYPES):
        idx = np.flatnonzero(cands.object_type == t)
        if not len(idx):
            continue
        model, fn, sized, qadr = _type_renderer(configs, name)
        data = mujoco.MjData(model)
        xpos, xmat, size = [], [], []
        for v in cands.value[idx]:
            if name == "cup":
                data.qpos[qadr + 3:qadr + 7] = np.asarray(rollout.yaw_quat(v))
            else:
                data.qpos[qadr + 2] = scene.object_rest_height(configs.scene.objects, name, v)
            mujoco.mj_forward(model, data)
            s = model.geom_size.copy()
            if sized is not None:
                s[sized, 0] = v
            xpos.append(data.geom_xpos.copy())
            xmat.append(data.geom_xmat.copy())
            size.append(s)
        m = bucket(len(idx))
        out[idx] = np.asarray(fn(*(_pad(np.stack(a), m) for a in (xpos, xmat, size))))[:len(idx)]
    return out


@functools.lru_cache(maxsize=8)
def _planner(configs: dataset_mod.StageConfigs):
    return jax.jit(jax.vmap(rollout.make_planner(configs.scene, configs.action)))


def simulate(configs: dataset_mod.StageConfigs, cands: Candidates):
    """Simulate the candidates with C MuJoCo, one model per candidate size. Returns (outcome
    [n, 5], lifted [n], valid [n]) as `rollout.outcomes` does for the dataset. Each type's
    plans are computed in a batch padded to `bucket(n)` (one compiled planner for every call
    of the same size), and only the candidates simulated."""
    n = len(cands.value)
    planner = _planner(configs)
    sim = {}
    for t, name in enumerate(scene.OBJECT_TYPES):
        idx = np.flatnonzero(np.asarray(cands.object_type) == t)
        if not len(idx):
            continue
        values = np.asarray(cands.value, np.float64)[idx]
        models = dataset_mod.object_models(configs, name, values)
        engine = rollout.make_c_engine(models, configs.scene, configs.action,
                                       rollout_cfg=configs.rollout)
        m = bucket(n)
        args = rollout.plan_inputs(
            configs.scene.objects, name, _pad(values, m), _pad(np.arange(len(idx)), m),
            _pad(np.asarray(cands.noise, np.float32)[idx], m),
            _pad(np.asarray(cands.r_path)[idx], m), _pad(np.asarray(cands.phi_path)[idx], m),
            _pad(np.asarray(cands.gripper)[idx], m))
        plan = devices.unpad(jax.tree.map(np.asarray, planner(*args)), len(idx))
        res = engine(plan)
        for k in dataset_mod.SIM_FIELDS:
            v = np.asarray(getattr(res, k))
            if k not in sim:
                sim[k] = np.zeros((n, *v.shape[1:]), v.dtype)
            sim[k][idx] = v
    return rollout.outcomes(rollout.Result(**sim), configs.rollout)
