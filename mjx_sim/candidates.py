"""Interactions off the grid: objects of any size in the paper's ranges and any action, drawn,
rendered and simulated one batch at a time (the live exploration's world).

A candidate is (object type, object value, placement noise, r_path, phi_path, gripper state);
the value is the cup's yaw in [0, 2 pi) or the cylinder's or sphere's radius in its range
(`scene.ObjectConfig`), continuous rather than one of the grid's `n_object_values`. Rendering
changes the rendered geom's size in one compiled depth renderer per object type (no model is
compiled per size). Simulation runs on either engine: C MuJoCo compiles one MjModel per
candidate size, so MuJoCo computes each object's mass and inertia from its own geometry; MJX
runs one compiled program per object type whose model is a function of the radius
(`mjx_sim.sizing`, equal to the compiled model of that radius).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import mujoco
import numpy as np

from mjx_sim import actions, camera, devices, rollout, scene, sizing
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


def level_units(levels: int, xp=np):
    """[levels] the midpoints of `levels` equal bins of [0, 1): where a type's value range is
    cut into object levels (`LiveConfig.object_levels`)."""
    return (xp.arange(levels) + 0.5) / levels


def object_level(object_type, value, objects: scene.ObjectConfig, levels: int, xp=np):
    """The level (index into `level_units(levels)` of its type's range) each object value lies
    on: an object drawn on the levels is found again exactly (the levels are 1 / levels of
    the range apart, float32 rounding some 1e-7 of it); a value off them, at the nearest.
    object_type, value: [n]; numpy, or jax.numpy traced (xp)."""
    lo, hi = (xp.asarray([value_range(objects, t)[i] for t in scene.OBJECT_TYPES])
              for i in (0, 1))
    unit = (value - lo[object_type]) / (hi[object_type] - lo[object_type])
    return xp.clip(xp.round(unit * levels - 0.5), 0, levels - 1).astype(xp.int32)


def propose(rng: np.random.Generator, n: int, configs: dataset_mod.StageConfigs,
            levels: int = 0) -> Candidates:
    """n candidates drawn uniformly from the paper's continuous ranges: object type, its value,
    r_path, phi_path in [0, 2 pi) and gripper state; placement noise as in the dataset.
    levels: 0, the value anywhere in its range; L > 0, on one of L levels of it drawn
    uniformly (`level_units`)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    objects, cfg = configs.scene.objects, configs.dataset
    types = rng.integers(0, len(scene.OBJECT_TYPES), n)
    unit = level_units(levels)[rng.integers(0, levels, n)] if levels else rng.uniform(size=n)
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


def object_owner(n: int, objects: int) -> np.ndarray:
    """[n] the candidate whose object candidate j has when n candidates share `objects`
    objects (`share_objects`): j % objects, so the first `objects` hold them all."""
    return np.arange(n) % objects


def share_objects(cands: Candidates, objects: int) -> Candidates:
    """The candidates with candidate j's object (type, value, placement noise) replaced by that
    of candidate `object_owner(n, objects)[j]`, the actions unchanged: `objects` distinct
    objects among the n, so only the first `objects` need rendering and encoding. 0 or n: every
    candidate keeps its own. Works on numpy and (traced) jax arrays alike."""
    n = len(cands.r_path)
    if objects < 0:
        raise ValueError(f"objects must be >= 0, got {objects}")
    if objects in (0, n) or n == 0:
        return cands
    idx = object_owner(n, objects)
    return cands._replace(object_type=cands.object_type[idx], value=cands.value[idx],
                          noise=cands.noise[idx])


_yaw_quats = jax.jit(rollout.yaw_quat)


# MuJoCo's own quaternion arithmetic (engine_util_spatial.c), operation for operation, so that
# poses computed for many yaws at once equal mj_kinematics' bit for bit (tested); xp is numpy on
# the host or jax.numpy traced (`mjx_sim.live_world`), the same operations in either
def _normalize4(q, xp=np):
    norm = xp.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
    scale = xp.abs(norm - 1) > mujoco.mjMINVAL  # mju_normalize4 leaves near-unit ones alone
    return xp.where(scale[:, None], q * (1 / norm)[:, None], q)


def _quat2mat(q, xp=np):
    q0, q1, q2, q3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    q00, q01, q02, q03 = q0 * q0, q0 * q1, q0 * q2, q0 * q3
    q11, q12, q13, q22, q23, q33 = q1 * q1, q1 * q2, q1 * q3, q2 * q2, q2 * q3, q3 * q3
    mat = xp.stack([q00 + q11 - q22 - q33, 2 * (q12 - q03), 2 * (q13 + q02),
                    2 * (q12 + q03), q00 - q11 + q22 - q33, 2 * (q23 - q01),
                    2 * (q13 - q02), 2 * (q23 + q01), q00 - q11 - q22 + q33], axis=1)
    identity = (q0 == 1) & (q1 == 0) & (q2 == 0) & (q3 == 0)
    return xp.where(identity[:, None], xp.eye(3, dtype=mat.dtype).ravel(), mat)


def _mul_quat(a, b, xp=np):
    return xp.stack([a[:, 0] * b[0] - a[:, 1] * b[1] - a[:, 2] * b[2] - a[:, 3] * b[3],
                     a[:, 0] * b[1] + a[:, 1] * b[0] + a[:, 2] * b[3] - a[:, 3] * b[2],
                     a[:, 0] * b[2] - a[:, 1] * b[3] + a[:, 2] * b[0] + a[:, 3] * b[1],
                     a[:, 0] * b[3] + a[:, 1] * b[2] - a[:, 2] * b[1] + a[:, 3] * b[0]], axis=1)


def cup_geom_poses(model: mujoco.MjModel, geoms, body_pos, quats, xp=np):
    """(geom_xpos [n, g, 3], geom_xmat [n, g, 9]) of the object's geoms with its free joint at
    body_pos and each of quats [n, 4], as mj_kinematics computes them (in quats' precision)."""
    same = mujoco.mjtSameFrame
    none, body, bodyrot = (int(f) for f in (same.mjSAMEFRAME_NONE, same.mjSAMEFRAME_BODY,
                                            same.mjSAMEFRAME_BODYROT))
    xquat = _normalize4(quats, xp)
    xmat = _quat2mat(xquat, xp)
    n = quats.shape[0]
    pos, mat = [], []
    for g in geoms:
        frame = int(model.geom_sameframe[g])
        if frame == body:
            pos.append(xp.broadcast_to(body_pos, (n, 3)))
            mat.append(xmat)
            continue
        if frame not in (none, bodyrot):
            raise ValueError(f"geom {g}: frame {frame} is not modelled here")
        p = model.geom_pos[g]
        pos.append(xp.stack([xmat[:, 3 * i] * p[0] + xmat[:, 3 * i + 1] * p[1]
                             + xmat[:, 3 * i + 2] * p[2] for i in range(3)], axis=1) + body_pos)
        mat.append(xmat if frame == bodyrot
                   else _quat2mat(_mul_quat(xquat, model.geom_quat[g], xp), xp))
    return xp.stack(pos, axis=1), xp.stack(mat, axis=1)


class TypeScene(NamedTuple):
    """One object type's scene at one forward pass, what its renderers move per value."""

    model: mujoco.MjModel
    geom_xpos: np.ndarray  # [ngeom, 3]
    geom_xmat: np.ndarray  # [ngeom, 9]
    object_geoms: np.ndarray  # the object body's geoms
    body_pos: np.ndarray  # [3] the object body's frame
    offset: np.ndarray  # the object geoms' heights above the body frame (0 for the sphere)
    sized: int | None  # the geom that takes the radius (the sphere, or the cylinder's exact one)


@functools.lru_cache(maxsize=8)
def type_scene(configs: dataset_mod.StageConfigs, object_type: str) -> TypeScene:
    lo, hi = value_range(configs.scene.objects, object_type)
    radius = None if object_type == "cup" else (lo + hi) / 2
    model = mujoco.MjModel.from_xml_string(scene.scene_xml(configs.scene, object_type, radius))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    body = model.body("object").id
    obj = np.flatnonzero(model.geom_bodyid == body)
    sized = None
    if object_type != "cup":  # the geom the camera sees: the exact cylinder, or the sphere
        sized = model.geom("obj_visual" if object_type == "cylinder"
                           and configs.scene.objects.cylinder_collider == "mesh"
                           else "obj_body").id
    return TypeScene(model, data.geom_xpos.copy(), data.geom_xmat.copy(), obj,
                     data.xpos[body].copy(), data.geom_xpos[obj, 2] - data.xpos[body, 2], sized)


@functools.lru_cache(maxsize=8)
def _type_renderer(configs: dataset_mod.StageConfigs, object_type: str):
    """(jitted vmapped renderer, poses(values) -> (geom_xpos, geom_xmat, geom_size) [n, ...])
    of one object type.

    The poses are the scene's at one forward pass, with the object's geoms moved as its value
    moves them: the cup's turned to its yaw (the quaternion as the dataset sets it, through
    `cup_geom_poses`: mj_kinematics' arithmetic, vectorised); the sphere's raised to rest on
    their radius; the sized geom (the sphere, or the cylinder's exact visual) takes the
    radius."""
    ts = type_scene(configs, object_type)
    model, obj = ts.model, ts.object_geoms

    def poses(values):
        v = np.asarray(values, np.float64)
        n = len(v)
        xpos = np.repeat(ts.geom_xpos[None], n, axis=0)
        xmat = np.repeat(ts.geom_xmat[None], n, axis=0)
        size = np.repeat(model.geom_size[None], n, axis=0)
        if object_type == "cup":
            # float32, as the dataset sets the cup's yaw; one compiled program per bucket
            padded = devices.pad_rows(v.astype(np.float32), devices.bucket(n, 8))
            quats = np.asarray(_yaw_quats(padded))[:n]
            xpos[:, obj], xmat[:, obj] = cup_geom_poses(model, obj, ts.body_pos,
                                                         quats.astype(np.float64))
        else:
            rest = np.broadcast_to(scene.object_rest_height(configs.scene.objects,
                                                            object_type, v), v.shape)
            xpos[:, obj, 2] = rest[:, None] + ts.offset
            size[:, ts.sized, 0] = v
        return xpos, xmat, size

    render = jax.jit(jax.vmap(camera.make_depth_renderer(model, configs.camera)))
    return render, poses


# objects per renderer call: every call renders this many (padded), so each type's renderer
# compiles once whatever a step's count of candidates of that type
RENDER_CHUNK = 32


def render(configs: dataset_mod.StageConfigs, cands: Candidates) -> np.ndarray:
    """Depth images [n, H, W] of each candidate's object at its nominal pose (no placement
    noise), as the dataset renders its grid objects, in calls of RENDER_CHUNK objects of a
    type."""
    n = len(cands.value)
    out = np.zeros((n, configs.camera.height, configs.camera.width), np.float32)
    for t, name in enumerate(scene.OBJECT_TYPES):
        fn, poses = _type_renderer(configs, name)
        of_type = np.flatnonzero(cands.object_type == t)
        for start in range(0, len(of_type), RENDER_CHUNK):
            idx = of_type[start:start + RENDER_CHUNK]
            padded = devices.pad_rows(cands.value[idx], RENDER_CHUNK)
            out[idx] = np.asarray(fn(*poses(padded)))[:len(idx)]
    return out


ENGINES = ("c", "mjx")
# MJX compiles once per batch length (seconds each): eighths of a power of two keep both the
# number of lengths and the padding small when a step's count per type varies a little
MJX_BUCKET_STEPS = 8


@functools.lru_cache(maxsize=8)
def _mjx_engine(configs: dataset_mod.StageConfigs, object_type: str):
    """One object type's MJX engine, its model a function of the plan's radius (the cup: its
    one model)."""
    if object_type == "cup":
        models, sized = dataset_mod.object_models(configs, "cup", np.zeros(1)), None
    else:
        reference, sized = sizing.make_sizer(configs.scene, object_type)
        models = [reference]
    return rollout.make_mjx_engine(models, configs.scene, configs.action,
                                   rollout_cfg=configs.rollout, sized=sized)


def simulate(configs: dataset_mod.StageConfigs, cands: Candidates, engine: str = "c"):
    """Simulate the candidates. Returns (outcome [n, 5], lifted [n], valid [n]) as
    `rollout.outcomes` does for the dataset.

    engine: "c", C MuJoCo with one compiled model per candidate size; or "mjx", one jitted
    program per object type for every size (`sizing`), each type's batch padded to a
    `devices.bucket(n, MJX_BUCKET_STEPS)` length. Every type's plans are computed in one batch
    by the process's shared `rollout.row_planner`, and only the candidates simulated.
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    n = len(cands.value)
    types = np.asarray(cands.object_type)
    order, inputs = [], []
    for t, name in enumerate(scene.OBJECT_TYPES):
        idx = np.flatnonzero(types == t)
        if len(idx):
            order.append((name, idx))
            inputs.append(rollout.plan_inputs(
                configs.scene.objects, name, np.asarray(cands.value, np.float64)[idx],
                np.arange(len(idx)), np.asarray(cands.noise, np.float32)[idx],
                np.asarray(cands.r_path)[idx], np.asarray(cands.phi_path)[idx],
                np.asarray(cands.gripper)[idx]))
    if not order:
        raise ValueError("no candidates to simulate")
    args = [np.concatenate([a[j] for a in inputs]) for j in range(len(inputs[0]))]
    plans = rollout.row_planner(configs.scene, configs.action)(*args)
    sim, start = {}, 0
    for name, idx in order:
        stop = start + len(idx)
        plan = jax.tree.map(lambda a, s=start, e=stop: a[s:e], plans)
        start = stop
        if engine == "c":
            values = np.asarray(cands.value, np.float64)[idx]
            # models compiled for these sizes alone, used once: a worker pool would start
            # (and stop) for every step
            run = rollout.make_c_engine(dataset_mod.object_models(configs, name, values),
                                        configs.scene, configs.action,
                                        rollout_cfg=configs.rollout, processes=False)
            res = run(plan)
        else:
            size = devices.bucket(len(idx), MJX_BUCKET_STEPS)
            padded = jax.tree.map(lambda a, size=size: devices.pad_rows(a, size), plan)
            res = devices.unpad(jax.tree.map(np.asarray, _mjx_engine(configs, name)(padded)),
                                len(idx))
        for k in dataset_mod.SIM_FIELDS:
            v = np.asarray(getattr(res, k))
            if k not in sim:
                sim[k] = np.zeros((n, *v.shape[1:]), v.dtype)
            sim[k][idx] = v
    return rollout.outcomes(rollout.Result(**sim), configs.rollout)
