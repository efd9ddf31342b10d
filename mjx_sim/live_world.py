"""The candidates' world as traceable JAX: proposals, depth images and MJX rollouts of any mix
of object types, for a live exploration loop compiled whole (`experiments.live_scan`).

`mjx_sim.candidates` does the same on the host, batch by batch (numpy draws, the C engine or
one jitted MJX program per object type and batch length). Here every function is pure JAX of
fixed shape: proposals from a PRNG key, the three object types' renderers evaluated for every
candidate and selected by type, and the rollouts dispatched by type in chunks
(`dispatch_by_type`), so that a batch of any type mix costs its own size in rollouts plus at
most two chunks of padding, not three times its size.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mjx_sim import actions, camera, rollout, scene, sizing
from mjx_sim import dataset as dataset_mod
from mjx_sim.candidates import Candidates, cup_geom_poses, level_units, type_scene, value_range


def propose(key, n: int, configs: dataset_mod.StageConfigs, levels: int = 0) -> Candidates:
    """n candidates (jax arrays) drawn uniformly from the paper's continuous ranges, as
    `candidates.propose` draws them: object type, its value (cup yaw in [0, 2 pi), else the
    type's radius range; levels > 0: on one of that many levels of it, `level_units`),
    r_path, phi_path in [0, 2 pi), gripper state; placement noise as in the dataset.
    Traceable; n and levels static."""
    objects, cfg = configs.scene.objects, configs.dataset
    k = jax.random.split(key, 7)
    n_types = len(scene.OBJECT_TYPES)
    types = jax.random.randint(k[0], (n,), 0, n_types)
    lo, hi = (jnp.asarray([value_range(objects, t)[i] for t in scene.OBJECT_TYPES], jnp.float32)
              for i in (0, 1))
    unit = (level_units(levels, jnp)[jax.random.randint(k[1], (n,), 0, levels)]
            .astype(jnp.float32) if levels else jax.random.uniform(k[1], (n,)))
    value = lo[types] + (hi[types] - lo[types]) * unit
    noise = jnp.concatenate([cfg.noise_xy * jax.random.normal(k[2], (n, 2)),
                             cfg.noise_yaw * jax.random.normal(k[3], (n, 1))], axis=1)
    r_lo, r_hi = configs.action.r_path_range
    return Candidates(object_type=types, value=value, noise=noise,
                      r_path=jax.random.uniform(k[4], (n,), minval=r_lo, maxval=r_hi),
                      phi_path=jax.random.uniform(k[5], (n,), maxval=2 * np.pi),
                      gripper=jax.random.randint(k[6], (n,), 0, len(actions.GRIPPER_STATES)))


def action(c: Candidates) -> jax.Array:
    """[n, 5] the dataset's action vector (r_path, phi_path, gripper one-hot), traceable."""
    return jnp.concatenate([c.r_path[:, None], c.phi_path[:, None],
                            jax.nn.one_hot(c.gripper, len(actions.GRIPPER_STATES))],
                           axis=1).astype(jnp.float32)


def _type_poses(configs: dataset_mod.StageConfigs, object_type: str):
    """poses(values [n]) -> (geom_xpos [n, g, 3], geom_xmat [n, g, 9], geom_size [n, g, 3]) of
    one type's scene with its object at each value: `candidates`' host poses, traced (float32
    arithmetic, so equal to them to float32 rounding)."""
    ts = type_scene(configs, object_type)
    model, obj = ts.model, ts.object_geoms
    xpos0, xmat0 = (jnp.asarray(a, jnp.float32) for a in (ts.geom_xpos, ts.geom_xmat))
    size0 = jnp.asarray(model.geom_size, jnp.float32)
    body_pos = jnp.asarray(ts.body_pos, jnp.float32)

    def poses(values):
        n = values.shape[0]
        xpos = jnp.broadcast_to(xpos0, (n, *xpos0.shape))
        xmat = jnp.broadcast_to(xmat0, (n, *xmat0.shape))
        size = jnp.broadcast_to(size0, (n, *size0.shape))
        if object_type == "cup":
            p, m = cup_geom_poses(model, obj, body_pos, rollout.yaw_quat(values), xp=jnp)
            xpos, xmat = xpos.at[:, obj].set(p), xmat.at[:, obj].set(m)
        else:
            rest = values if object_type == "sphere" else jnp.full_like(
                values, scene.object_rest_height(configs.scene.objects, object_type, 0.0))
            xpos = xpos.at[:, obj, 2].set(rest[:, None] + jnp.asarray(ts.offset, jnp.float32))
            size = size.at[:, ts.sized, 0].set(values)
        return xpos, xmat, size

    return poses


def make_renderer(configs: dataset_mod.StageConfigs):
    """render(c: Candidates) -> depth images [n, H, W] of each candidate's object at its nominal
    pose (no placement noise), as the dataset renders its grid objects; traceable. Every
    type's renderer runs on every candidate and the candidate's own type is kept (three
    renders a candidate: rendering is cheap beside simulating)."""
    per_type = []
    for name in scene.OBJECT_TYPES:
        poses = _type_poses(configs, name)
        draw = jax.vmap(camera.make_depth_renderer(type_scene(configs, name).model,
                                                   configs.camera))
        per_type.append((poses, draw))

    def render(c: Candidates):
        value = c.value.astype(jnp.float32)
        images = jnp.stack([draw(*poses(value)) for poses, draw in per_type])  # [T, n, H, W]
        return jnp.take_along_axis(images, c.object_type[None, :, None, None], axis=0)[0]

    return render


def dispatch_by_type(types, active, items, branches, chunk: int):
    """branches[types[i]] applied to items[i] for every active i, in chunks of one type.

    types [n] int in [0, len(branches)); active [n] bool; items: a pytree of [n, ...] arrays;
    branches: functions of a pytree of [chunk, ...] arrays, one per type, with outputs of one
    structure. The active items are sorted by type and each type's run is cut into chunks of
    `chunk` (the last one padded with the run's first item); a fixed number of chunk slots,
    ceil(n / chunk) + len(branches) - 1, is scanned, each a `lax.switch` to its type's branch
    behind a `lax.cond` that skips the unused slots. So the branches evaluate at most
    n_active + (len(branches) - 1) * chunk items, whatever the type mix. Returns the outputs
    per item [n, ...], zeros where not active."""
    n_types = len(branches)
    n = types.shape[0]
    key = jnp.where(active, types, n_types)
    order = jnp.argsort(key, stable=True)
    counts = jnp.bincount(key, length=n_types + 1)[:n_types]
    zero = jnp.zeros(1, counts.dtype)
    first_chunk = jnp.concatenate([zero, jnp.cumsum(-(-counts // chunk))])  # [T + 1]
    offset = jnp.concatenate([zero, jnp.cumsum(counts)])  # each type's start in `order`
    n_slots = -(-n // chunk) + n_types - 1
    slot = jnp.arange(n_slots)
    slot_type = jnp.clip(jnp.searchsorted(first_chunk[1:], slot, side="right"), 0, n_types - 1)
    used = slot < first_chunk[n_types]
    rank = (slot - first_chunk[slot_type])[:, None] * chunk + jnp.arange(chunk)[None]
    rank = jnp.where(rank < counts[slot_type][:, None], rank, 0)  # padding: the run's first
    src = order[jnp.clip(offset[slot_type][:, None] + rank, 0, n - 1)]  # [slots, chunk]
    xs = jax.tree.map(lambda a: a[src], items)
    out_shape = jax.eval_shape(branches[0], jax.tree.map(lambda a: a[0], xs))

    def zeros(_):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)

    def one(args):
        t, u, x = args
        return jax.lax.cond(u, lambda x: jax.lax.switch(t, branches, x), zeros, x)

    ys = jax.lax.map(one, (slot_type, used, xs))  # [slots, chunk, ...]
    position = jnp.zeros(n, order.dtype).at[order].set(jnp.arange(n, dtype=order.dtype))
    t_item = jnp.clip(types, 0, n_types - 1)
    item_rank = jnp.clip(position - offset[t_item], 0, n - 1)
    at_slot = jnp.clip(first_chunk[t_item] + item_rank // chunk, 0, n_slots - 1)
    at = item_rank % chunk
    return jax.tree.map(lambda y: jnp.where(
        active.reshape((n,) + (1,) * (y.ndim - 2)), y[at_slot, at], jnp.zeros((), y.dtype)), ys)


@functools.lru_cache(maxsize=4)
def _rollouts(configs: dataset_mod.StageConfigs):
    """Per type (scene.OBJECT_TYPES order), the MJX rollout of one interaction: the cup's one
    model, the cylinder's and sphere's a function of the plan's radius (`sizing`)."""
    runs = []
    for name in scene.OBJECT_TYPES:
        if name == "cup":
            models, sized = dataset_mod.object_models(configs, "cup", np.zeros(1)), None
        else:
            reference, sized = sizing.make_sizer(configs.scene, name)
            models = [reference]
        runs.append(rollout.make_mjx_rollout(models, configs.scene, configs.action,
                                             configs.rollout, sized=sized))
    return tuple(runs)


def make_simulator(configs: dataset_mod.StageConfigs, chunk: int):
    """simulate(c: Candidates [n], active [n]) -> (outcome [n, 5], lifted [n], valid [n]):
    the active candidates simulated in MJX (as `candidates.simulate(..., "mjx")` does, every
    size its own exact model), dispatched by type in chunks of `chunk` rollouts; traceable.
    Inactive candidates read zeros and valid False."""
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    planner = jax.vmap(rollout.make_planner(configs.scene, configs.action))
    branches = [jax.vmap(run) for run in _rollouts(configs)]
    objects = configs.scene.objects
    cup = scene.OBJECT_TYPES.index("cup")

    def simulate(c: Candidates, active):
        is_cup = c.object_type == cup
        value = c.value.astype(jnp.float32)
        noise = c.noise.astype(jnp.float32)
        # as rollout.plan_inputs: the cup's value is its yaw, the others' their radius
        radius = jnp.where(is_cup, jnp.float32(objects.cup_radius), value)
        yaw = jnp.where(is_cup, value, 0.0) + noise[:, 2]
        plans = planner(jnp.zeros_like(c.object_type, jnp.int32), c.object_type, radius, yaw,
                        noise[:, :2], c.r_path.astype(jnp.float32),
                        c.phi_path.astype(jnp.float32), c.gripper)
        res = dispatch_by_type(c.object_type, active, plans, branches,
                               min(chunk, c.object_type.shape[0]))
        outcome, lifted, valid = rollout.outcomes(res, configs.rollout, xp=jnp)
        return jnp.where(active[:, None], outcome, 0.0), lifted & active, valid & active

    return simulate
