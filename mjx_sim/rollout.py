"""Rolling out interactions: the shared plan, the MJX engine (jit + vmap + scan) and the C engine.

Both engines run the same control law on the same MJCF: every `control_dt` the arm's position
actuators get the next inverse-kinematics joint target, and the fingers are driven to the gripper
state's opening until the gripper touches the object, after which (a latched reflex) they are driven
closed with limited force. Contact is checked at the end of each control tick, from the contacts
the last physics step found.

Read-out: with `RolloutConfig.rest_speed` None the final pose is read at the end of the settle
time; otherwise at the first tick after the move at which the object has been at rest (linear
speed below rest_speed, angular below rest_spin) for rest_hold seconds, or at the end of the
settle time (the bound) if it never comes to rest. MJX runs every interaction to the bound and
latches the read-out; the C engine stops there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import threading
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# MJX prints two lines to stdout when its optional Warp backend is not installed (it is not
# used here)
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from mjx_sim import actions, c_engine, kinematics, mjx_contacts, mjx_solver, scene, xla_flags
from mjx_sim import devices as devices_mod
from mjx_sim.c_engine import contact_pair_mask  # noqa: F401 (rollout's API)


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Outcome bookkeeping and validity checks.

    lift_height: an object counts as lifted when it ends this much higher than it started (m).
    max_speed: a faster object (m/s) at any tick end marks an explosion; the hand moves < 1 m/s.
    max_spin: likewise for the object's angular speed (rad/s); thin cylinders roll at ~30.
    max_travel: an object further than this from where it started is invalid (m).
    min_height: an object whose frame ends below this height fell through the table (m).
    rest_speed, rest_spin, rest_hold: the rest check of the read-out (m/s, rad/s, s); None: read
      at the end of the fixed settle time.
    """

    lift_height: float = 0.05
    max_speed: float = 5.0
    max_spin: float = 300.0
    max_travel: float = 1.5
    min_height: float = -0.01
    rest_speed: float | None = dataclasses.field(default=None,
                                                 metadata={"omit_when_default": True})
    rest_spin: float = dataclasses.field(default=0.1, metadata={"omit_when_default": True})
    rest_hold: float = dataclasses.field(default=0.1, metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.rest_speed is not None and self.rest_speed <= 0:
            raise ValueError(f"rest_speed must be None or > 0, got {self.rest_speed}")
        if self.rest_spin <= 0 or self.rest_hold < 0:
            raise ValueError("rest_spin must be > 0 and rest_hold >= 0")


@struct.dataclass
class Plan:
    """Everything an engine needs for a batch of interactions (leading axis = interaction)."""

    variant: jax.Array  # int32 index of the object size variant (model)
    radius: jax.Array  # the object's radius (m); an engine built with a sizer takes its model
    qpos0: jax.Array  # [nq] initial state: arm on the path start, fingers open, object placed
    arm_targets: jax.Array  # [n_ticks, 6] joint targets, one per control tick
    finger_open: jax.Array  # opening of the gripper state (half gap, m)
    ik_error: jax.Array  # worst IK pose residual along the path (m)


@struct.dataclass
class Result:
    """What an engine returns per interaction."""

    object_qpos0: jax.Array  # [7] object pose before the action
    object_qpos: jax.Array  # [7] object pose at the end
    touched: jax.Array  # bool: the reflex fired
    max_speed: jax.Array  # largest object speed (m/s) seen at a tick end
    max_spin: jax.Array  # largest object angular speed (rad/s) seen at a tick end
    final_qpos: jax.Array  # [nq] the whole scene at the read-out (arm, fingers, object)
    object_qvel: jax.Array  # [6] object velocity (linear, angular; world frame) at the read-out
    contact_speed: jax.Array  # tool point speed (m/s) over the tick of first contact; nan if none
    settle_s: jax.Array  # read-out time after the end of the move (s)


def yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], axis=-1)


def make_arm_planner(scene_cfg: scene.SceneConfig, action_cfg: actions.ActionConfig,
                     ik_cfg: kinematics.IKConfig | None = None):
    """Returns arm_path(r_path, phi_path) -> (q [n_ticks + 1, 6], err [n_ticks + 1]): the joint
    path of one action's tool path and its IK residuals. It depends on the action alone (the
    semicircle is centred on the nominal object position), not on the object or its noise."""
    solve = kinematics.make_ik_solver(scene_cfg.base_pos, scene_cfg.gripper.tcp_offset,
                                      ik_cfg or kinematics.IKConfig())
    centre = jnp.asarray(scene_cfg.object_xy, jnp.float32)

    def arm_path(r_path, phi_path):
        return solve(*actions.tool_path(action_cfg, centre, r_path, phi_path))

    return arm_path


def make_placement(scene_cfg: scene.SceneConfig):
    """Returns place(q, err, variant, object_type, radius, yaw, noise_xy, gripper) -> Plan: one
    interaction's plan from its arm's joint path (`make_arm_planner`) and its object."""
    half_gaps = jnp.asarray(scene_cfg.gripper.half_gaps, jnp.float32)
    centre = jnp.asarray(scene_cfg.object_xy, jnp.float32)
    # resting heights of the upright objects (the sphere's depends on its radius)
    upright_heights = jnp.asarray([scene.object_rest_height(scene_cfg.objects, t, 0.0)
                                   for t in scene.OBJECT_TYPES], jnp.float32)

    def place(qs, errs, variant, object_type, radius, yaw, noise_xy, gripper):
        rest_z = jnp.where(object_type == scene.OBJECT_TYPES.index("sphere"), radius,
                           upright_heights[object_type])
        obj = jnp.concatenate([centre + noise_xy, rest_z[None], yaw_quat(yaw)])
        g = half_gaps[gripper]
        qpos0 = jnp.concatenate([qs[0], jnp.stack([g, g]), obj])
        return Plan(variant=jnp.asarray(variant, jnp.int32), radius=radius, qpos0=qpos0,
                    arm_targets=qs[1:], finger_open=g, ik_error=errs.max())

    return place


def make_planner(scene_cfg: scene.SceneConfig, action_cfg: actions.ActionConfig,
                 ik_cfg: kinematics.IKConfig | None = None):
    """Returns plan(variant, object_type, radius, yaw, noise_xy, r_path, phi_path, gripper) -> Plan.

    One interaction's arguments; vmap it for a batch (or, on the host, `row_planner`, which
    solves each distinct action's path once). `radius` sets the object's resting height, `yaw`
    its orientation, `noise_xy` the placement perturbation ("simulation noise"). The semicircle
    is centred on the nominal object position, so noise misaligns hand and object.
    """
    arm_path, place = make_arm_planner(scene_cfg, action_cfg, ik_cfg), make_placement(scene_cfg)

    def plan(variant, object_type, radius, yaw, noise_xy, r_path, phi_path, gripper):
        qs, errs = arm_path(r_path, phi_path)
        return place(qs, errs, variant, object_type, radius, yaw, noise_xy, gripper)

    return plan


class RowPlanner:
    """plan(*plan_inputs(...)) -> Plan (numpy) for a batch of any length, equal to
    jit(vmap(make_planner(...))) on it bit for bit (tested): the arm's joint path is solved once
    per distinct (r_path, phi_path) of the batch, since it depends on the action alone (the
    grid has n_path_radii x n_directions of them: 432 for the paper's 46,656 rows), then each
    row's object is placed. Both parts run padded to `devices.bucket` lengths, each length
    compiled once per process and shared by every caller (`row_planner`); `compile_s` counts
    the seconds spent compiling."""

    def __init__(self, scene_cfg: scene.SceneConfig, action_cfg: actions.ActionConfig):
        # run once a batch, compiled while other batches may simulate: without autotuning
        self._arm = xla_flags.jit_untuned(jax.vmap(make_arm_planner(scene_cfg, action_cfg)))
        self._place = xla_flags.jit_untuned(jax.vmap(make_placement(scene_cfg)))
        self._compiled = {}
        self._lock = threading.Lock()
        self.compile_s = 0.0

    def _run(self, fn, *args):
        key = (fn, tuple((a.shape, a.dtype) for a in args))
        with self._lock:
            if key not in self._compiled:
                t0 = time.perf_counter()
                self._compiled[key] = fn.lower(*args).compile()
                self.compile_s += time.perf_counter() - t0
            exe = self._compiled[key]
        return exe(*args)

    def __call__(self, variant, object_type, radius, yaw, noise_xy, r_path, phi_path,
                 gripper) -> Plan:
        r_path, phi_path = np.asarray(r_path, np.float32), np.asarray(phi_path, np.float32)
        n = len(r_path)
        if n == 0:
            raise ValueError("no interactions to plan")
        # distinct by their bits (so 0.0 and -0.0 stay apart, as they would in the batch)
        bits = r_path.view(np.uint32).astype(np.uint64) << 32 | phi_path.view(np.uint32)
        _, first, inverse = np.unique(bits, return_index=True, return_inverse=True)
        m = devices_mod.bucket(len(first), 8)
        qs, errs = self._run(self._arm, devices_mod.pad_rows(r_path[first], m),
                             devices_mod.pad_rows(phi_path[first], m))
        qs, errs = np.asarray(qs)[inverse], np.asarray(errs)[inverse]
        m = devices_mod.bucket(n, 8)
        rows = (qs, errs, np.asarray(variant, np.int32), np.asarray(object_type, np.int32),
                np.asarray(radius, np.float32), np.asarray(yaw, np.float32),
                np.asarray(noise_xy, np.float32), np.asarray(gripper, np.int32))
        plan = self._run(self._place, *(devices_mod.pad_rows(a, m) for a in rows))
        return jax.tree.map(lambda a: np.asarray(a)[:n], plan)


@functools.lru_cache(maxsize=8)
def row_planner(scene_cfg: scene.SceneConfig, action_cfg: actions.ActionConfig) -> RowPlanner:
    """The process's one RowPlanner of a scene and action config (compiles shared by the
    dataset, the fidelity report's re-simulation and the live exploration)."""
    return RowPlanner(scene_cfg, action_cfg)


def plan_batch(planner, objects: scene.ObjectConfig, object_type: str, values, value_index,
               noise, r_path, phi_path, gripper) -> Plan:
    """Plans for a batch of interactions with one object type.

    planner: `row_planner(...)` or jit(vmap(make_planner(...))). values: the type's object
    values (cup yaws, else radii), one engine model each except for the cup, whose yaw is a
    pose; value_index [n] picks each interaction's value; noise [n, 3] = placement
    perturbation (dx, dy, dyaw).
    """
    return planner(*plan_inputs(objects, object_type, values, value_index, noise, r_path,
                                phi_path, gripper))


def plan_inputs(objects: scene.ObjectConfig, object_type: str, values, value_index, noise,
                r_path, phi_path, gripper) -> tuple:
    """The planner's arguments for `plan_batch` (apart, so that a caller can compile the
    planner ahead of time: `planner.lower(*plan_inputs(...)).compile()`)."""
    value_index = np.asarray(value_index)
    noise = np.asarray(noise, np.float32)
    n = len(value_index)
    value = np.asarray(values)[value_index]
    cup = object_type == "cup"
    radius = np.full(n, objects.cup_radius) if cup else value
    yaw = (value if cup else 0.0) + noise[:, 2]
    variant = np.zeros(n, np.int32) if cup else value_index.astype(np.int32)
    # numpy in the planner's dtypes: jnp.full and friends would compile a program per length
    return (variant, np.full(n, scene.OBJECT_TYPES.index(object_type), np.int32),
            np.asarray(radius, np.float32), np.asarray(yaw, np.float32),
            np.ascontiguousarray(noise[:, :2]), np.asarray(r_path, np.float32),
            np.asarray(phi_path, np.float32), np.asarray(gripper, np.int32))


def _stack_varying(models: list[mjx.Model]):
    """Stack the leaves that differ between size variants; share the rest."""
    leaves = [jax.tree.leaves(m) for m in models]
    treedef = jax.tree.structure(models[0])
    varying = [
        any(not np.array_equal(np.asarray(ls[i]), np.asarray(leaves[0][i])) for ls in leaves[1:])
        for i in range(len(leaves[0]))
    ]
    # stacked on the host, then put on the device with device_put, which compiles nothing
    # (jnp.stack and jnp.asarray compile a program per leaf shape)
    stacked = [jax.device_put(np.stack([np.asarray(ls[i]) for ls in leaves])) if v
               else leaves[0][i] for i, v in enumerate(varying)]
    return treedef, stacked, varying


def control(model: mujoco.MjModel, scene_cfg: scene.SceneConfig,
            action_cfg: actions.ActionConfig,
            rollout_cfg: RolloutConfig = RolloutConfig()) -> c_engine.Control:
    """The control law's constants and the read-out schedule of `model`'s scene, shared by both
    engines: substeps a tick, the fingers' close target and how far their target moves a tick
    once the reflex has fired (inf: all the way at once), the object's and the hand's
    addresses, the move's length in ticks and the rest check."""
    dt = action_cfg.control_dt
    jnt = model.joint("object")
    close_speed = scene_cfg.gripper.close_speed
    return c_engine.Control(
        substeps=int(round(dt / scene_cfg.timestep)), close=float(scene_cfg.gripper.close_target),
        step_close=float("inf") if close_speed is None else close_speed * dt,
        qadr=int(jnt.qposadr[0]), vadr=int(jnt.dofadr[0]), tcp=model.site("tcp").id, dt=dt,
        n_move=int(round((action_cfg.duration - action_cfg.settle_time) / dt)),
        check=rollout_cfg.rest_speed is not None,
        rest_speed=float(rollout_cfg.rest_speed or 0.0), rest_spin=float(rollout_cfg.rest_spin),
        hold_ticks=int(round(rollout_cfg.rest_hold / dt)))


def make_mjx_engine(variants: list[mujoco.MjModel], scene_cfg: scene.SceneConfig,
                    action_cfg: actions.ActionConfig, devices=None,
                    rollout_cfg: RolloutConfig = RolloutConfig(), sized=None,
                    unique_contacts: bool = True, block_hessian: bool = True):
    """Returns run(plan: Plan batch) -> Result batch, jitted, vmapped over interactions: the
    rollout of `make_mjx_rollout` (which see for variants, sized, unique_contacts and
    block_hessian).

    The interaction batch is split over `devices` (None: all of `jax.devices()`), padded inside
    the jitted function to a multiple of their count; any batch size works, one compile each.
    """
    run_one = make_mjx_rollout(variants, scene_cfg, action_cfg, rollout_cfg, sized,
                               unique_contacts, block_hessian)
    # Data parallel over devices: inside jit the batch is padded (repeating its first plan) to
    # a multiple of the device count, each device runs vmap(run_one) on its slice (shard_map),
    # the padding is dropped. Plans in and results out are replicated, so callers keep the
    # unsharded interface (`engine(plan)`, `engine.lower(plan).compile()`).
    return devices_mod.jit_sharded_batch(run_one, devices_mod.runs_mesh(devices))


def make_mjx_rollout(variants: list[mujoco.MjModel], scene_cfg: scene.SceneConfig,
                     action_cfg: actions.ActionConfig,
                     rollout_cfg: RolloutConfig = RolloutConfig(), sized=None,
                     unique_contacts: bool = True, block_hessian: bool = True):
    """Returns run_one(plan: Plan) -> Result: one interaction in MJX, pure JAX (vmap it).

    `variants` are the compiled models of one object type (one per size); they must share their
    structure. Fields that differ (sizes, masses, inertias, bounding radii) are gathered per
    interaction, so mass and inertia stay right for every size (see shared/notes/mjx.md).
    sized: instead, `sizing.make_sizer`'s function radius -> mjx.Model (variants: its reference
    model alone); each interaction's model is then that of its `Plan.radius`, any radius.
    unique_contacts: each contact point of a geom pair once, as C MuJoCo reports it
    (`mjx_contacts`); False: MJX's own colliders, which repeat contact points.
    block_hessian: the elliptic cones' Newton Hessian assembled from its blocks
    (`mjx_solver`: the same matrix, without MJX's dense nefc x nefc one); False: MJX's own.
    """
    if sized is not None and len(variants) != 1:
        raise ValueError("an engine with a sizer takes one model, the sizer's reference")
    mx = [mjx.put_model(m) for m in variants]
    treedef, stacked, varying = _stack_varying(mx)
    ro = control(variants[0], scene_cfg, action_cfg, rollout_cfg)
    substeps, close, step_close, tcp = ro.substeps, ro.close, ro.step_close, ro.tcp
    qadr, vadr = ro.qadr, ro.vadr
    # the static contact list (geom pairs, in MJX's order), read off MJX's grouping; where
    # the order is not static, off a collision pass (its compile: seconds an engine)
    geoms = mjx_contacts.contact_geoms(mx[0])
    if geoms is None:
        geoms = np.asarray(jax.jit(mjx.collision)(mx[0], mjx.make_data(mx[0]))._impl.contact.geom)
    pair_mask = jax.device_put(contact_pair_mask(variants[0], geoms))

    def model_of(p: Plan):
        if sized is not None:
            return sized(p.radius)
        return jax.tree.unflatten(
            treedef, [x[p.variant] if v else x for x, v in zip(stacked, varying, strict=True)])

    def run_one(p: Plan) -> Result:
        # MJX picks its colliders and solver functions while this traces
        with (mjx_contacts.unique_contacts(unique_contacts),
              mjx_solver.block_cone_hessian(block_hessian)):
            return _run_one(p)

    def _run_one(p: Plan) -> Result:
        m = model_of(p)
        d = mjx.make_data(m).replace(qpos=p.qpos0)
        d = d.replace(ctrl=jnp.concatenate([p.qpos0[:6], jnp.stack([p.finger_open] * 2)]))

        def substep(j, carry):
            d, first = carry
            d = mjx.step(m, d)
            # a step's forward pass computes the sites at the state it starts from: after the
            # first substep, the site where the tick began
            return d, jnp.where(j == 0, d.site_xpos[tcp], first)

        def tick(carry, xs):
            d, touched, vmax, contact_speed, still, read, finger = carry
            target, i = xs
            finger = jnp.where(touched, jnp.maximum(close, finger - step_close), finger)
            # the hand's site before the tick: the previous tick's last forward pass, as in C
            # MuJoCo; at the first tick the site at qpos0, from the first substep's forward
            # pass (a kinematics pass of its own before the scan would add a tenth to the
            # program traced and compiled)
            tcp_prev = d.site_xpos[tcp]
            d = d.replace(ctrl=jnp.concatenate([target, jnp.stack([finger, finger])]))
            d, tcp_first = jax.lax.fori_loop(0, substeps, substep, (d, tcp_prev))
            tcp_before = jnp.where(i == 0, tcp_first, tcp_prev)
            c = d._impl.contact
            hit = ~touched & jnp.any(pair_mask & (c.dist < 0))
            speed = jnp.linalg.norm(d.site_xpos[tcp] - tcp_before) / ro.dt
            contact_speed = jnp.where(hit, speed, contact_speed)
            touched = touched | hit
            v = d.qvel[vadr:vadr + 6]
            speeds = jnp.stack([jnp.linalg.norm(v[:3]), jnp.linalg.norm(v[3:])])
            # after the read-out the interaction is over: later ticks change nothing recorded
            done, (q_read, v_read, i_read) = read
            vmax = jnp.where(done, vmax, jnp.maximum(vmax, speeds))
            if ro.check:
                still = jnp.where((speeds[0] < ro.rest_speed) & (speeds[1] < ro.rest_spin),
                                  still + 1, 0)
                now = ~done & (i + 1 >= ro.n_move) & (still >= ro.hold_ticks)
            else:
                now = i == len(p.arm_targets) - 1
            read = (done | now, jax.tree.map(lambda new, old: jnp.where(now, new, old),
                                             (d.qpos, v, i), (q_read, v_read, i_read)))
            return (d, touched, vmax, contact_speed, still, read, finger), None

        zero = jnp.zeros((), d.qvel.dtype)
        read0 = (jnp.array(False), (d.qpos, d.qvel[vadr:vadr + 6], jnp.array(0)))
        init = (d, jnp.array(False), jnp.zeros(2, d.qvel.dtype), zero + jnp.nan, jnp.array(0),
                read0, p.finger_open)
        init = _per_interaction(init, p)
        ticks = jnp.arange(len(p.arm_targets))
        (d, touched, vmax, contact_speed, _, read, _), _ = jax.lax.scan(
            tick, init, (p.arm_targets, ticks))
        done, (q, v, i) = read
        # never at rest within the bound: read at its end
        q, v = jnp.where(done, q, d.qpos), jnp.where(done, v, d.qvel[vadr:vadr + 6])
        i = jnp.where(done, i, len(p.arm_targets) - 1)
        return Result(object_qpos0=p.qpos0[qadr:qadr + 7], object_qpos=q[qadr:qadr + 7],
                      touched=touched, max_speed=vmax[0], max_spin=vmax[1], final_qpos=q,
                      object_qvel=v, contact_speed=contact_speed,
                      settle_s=ro.settle_s(i).astype(d.qvel.dtype))

    return run_one


def _per_interaction(tree, p: Plan):
    """tree, every leaf made a function of the interaction's plan (`devices.batched_as`): under
    vmap every leaf is then batched, as the scan's carry becomes after a tick anyway, so vmap
    batches the tick loop's body once."""
    return devices_mod.batched_as(tree, p.variant >= 0)


def make_c_engine(variants: list[mujoco.MjModel], scene_cfg: scene.SceneConfig,
                  action_cfg: actions.ActionConfig, threads: int | None = None,
                  rollout_cfg: RolloutConfig = RolloutConfig(), processes: bool = True):
    """The same control law in C MuJoCo, one interaction per task over `threads` cores (None:
    all): on worker processes for batches of `c_engine.PROCESS_MIN_ROWS` or more (with
    processes=True), else on threads; the results are the same either way (`c_engine`).
    Returns run(plan) -> Result (numpy); run.close() stops its worker processes (they also
    stop when the process exits).
    """
    ctl = control(variants[0], scene_cfg, action_cfg, rollout_cfg)
    qadr = ctl.qadr
    runner = c_engine.Runner(variants, ctl, threads, processes)

    def run(p: Plan) -> Result:
        p = jax.tree.map(np.asarray, p)
        out = runner(p.variant, p.qpos0, p.arm_targets, p.finger_open)
        return Result(object_qpos0=p.qpos0[:, qadr:qadr + 7],
                      object_qpos=np.stack([o[0][qadr:qadr + 7] for o in out]),
                      touched=np.array([o[1] for o in out]),
                      max_speed=np.array([o[2][0] for o in out]),
                      max_spin=np.array([o[2][1] for o in out]),
                      final_qpos=np.stack([o[0] for o in out]),
                      object_qvel=np.stack([o[3] for o in out]),
                      contact_speed=np.array([o[4] for o in out]),
                      settle_s=np.array([o[5] for o in out]))

    run.close = runner.close
    return run


def quat_yaw(q, xp=np):
    """Yaw (rotation about world z) of a wxyz quaternion."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def outcomes(result: Result, cfg: RolloutConfig = RolloutConfig(), xp=np):
    """Outcome O = (dx, dy, dz, sin dyaw, cos dyaw), lifted and valid flags.

    xp: numpy (float64 arithmetic, a float32 outcome) or jax.numpy (traceable, in the result's
    precision: the live exploration's on-device loop)."""
    f64 = xp is np
    q0 = xp.asarray(result.object_qpos0, np.float64 if f64 else None)
    q1 = xp.asarray(result.object_qpos, np.float64 if f64 else None)
    delta = q1[:, :3] - q0[:, :3]
    dyaw = quat_yaw(q1[:, 3:], xp) - quat_yaw(q0[:, 3:], xp)
    outcome = xp.concatenate([delta, xp.sin(dyaw)[:, None], xp.cos(dyaw)[:, None]], axis=1)
    speed, spin = xp.asarray(result.max_speed), xp.asarray(result.max_spin)
    finite = xp.isfinite(q1).all(axis=1) & xp.isfinite(speed) & xp.isfinite(spin)
    valid = (finite & (speed < cfg.max_speed) & (spin < cfg.max_spin)
             & (q1[:, 2] > cfg.min_height)
             & (xp.linalg.norm(xp.nan_to_num(delta, nan=1e9), axis=1) < cfg.max_travel))
    lifted = valid & (delta[:, 2] > cfg.lift_height)
    return outcome.astype(np.float32), lifted, valid
