"""The interaction dataset: the grid, generation with either engine, and a pickle-free file format.

Interactions are a full grid per object type and gripper state: object values (cup yaw, cylinder or
sphere radius) x path radii x approach directions. Depth images are stored once per distinct object
(type, value), with an index per interaction.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import platform
import time
import zipfile
from importlib import metadata

import jax
import mujoco
import numpy as np

from mjx_sim import actions, camera, exported, files, physics, rollout, scene

FORMAT_VERSION = 2
ARRAY_FIELDS = ("object_type", "object_index", "object_param", "image_index", "action", "outcome",
                "lifted", "valid", "touched", "noise", "ik_error", "final_qpos", "images",
                "object_qvel", "contact_speed", "settle_s")
# fields that format 1 files (written before the read-out velocity, contact speed and settle
# time were recorded) lack; they load as None
ADDED_IN_FORMAT_2 = ("object_qvel", "contact_speed", "settle_s")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """The interaction grid and how it is generated.

    n_object_values: cup yaws / cylinder radii / sphere radii per object type.
    n_path_radii, n_directions: r_path values over ActionConfig.r_path_range, phi_path values
      over [0, 2 pi). The paper's 5,184 per type and gripper state is 12 x 12 x 36.
    noise_xy: standard deviation of the object's placement perturbation (m), per interaction.
    noise_yaw: standard deviation of the object's yaw perturbation (rad).
    engine: "mjx" (jax.jit + vmap), "c" (C MuJoCo on a thread pool) or "auto" (mjx on an
      accelerator, c on CPU, where C MuJoCo is 10-25x faster than MJX).
    batch_size: interactions per MJX call (bounded by device memory).
    sample: simulate only this many rows of the grid, drawn at random (seeded by `seed`), each
      with the placement noise it has in the whole grid; None: the whole grid.
    physics: the named physics variant (`mjx_sim.physics`) whose scene, action and read-out
      configs `StageConfigs.for_dataset` uses.
    """

    object_types: tuple[str, ...] = scene.OBJECT_TYPES
    gripper_states: tuple[str, ...] = actions.GRIPPER_STATES
    n_object_values: int = 12
    n_path_radii: int = 12
    n_directions: int = 36
    noise_xy: float = 0.005
    noise_yaw: float = 0.02
    seed: int = 0
    engine: str = "auto"
    batch_size: int = 16384
    # left out of the hash for "v1", so that the first world keeps its stage keys
    physics: str = dataclasses.field(default=physics.DEFAULT, metadata={"omit_when": "v1"})
    sample: int | None = dataclasses.field(default=None, metadata={"omit_when_default": True})

    def __post_init__(self):
        for name in ("n_object_values", "n_path_radii", "n_directions", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"DatasetConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.engine not in ("auto", "mjx", "c"):
            raise ValueError(f"engine must be 'auto', 'mjx' or 'c', got {self.engine!r}")
        for t in self.object_types:
            if t not in scene.OBJECT_TYPES:
                raise ValueError(f"unknown object type {t!r}; expected from {scene.OBJECT_TYPES}")
        for g in self.gripper_states:
            if g not in actions.GRIPPER_STATES:
                raise ValueError(f"unknown gripper state {g!r}; expected {actions.GRIPPER_STATES}")
        if self.noise_xy < 0 or self.noise_yaw < 0:
            raise ValueError("noise standard deviations must be >= 0")
        physics.get(self.physics)  # a one-line error naming the variants
        if self.sample is not None and not 1 <= self.sample <= self.grid_size:
            raise ValueError(f"sample must be None or in [1, {self.grid_size}], got {self.sample}")

    @property
    def grid_size(self) -> int:
        per = self.n_object_values * self.n_path_radii * self.n_directions
        return len(self.object_types) * len(self.gripper_states) * per

    @property
    def n_interactions(self) -> int:
        return self.grid_size if self.sample is None else self.sample


PRESETS = {
    "smoke": DatasetConfig(n_object_values=2, n_path_radii=2, n_directions=4, batch_size=256),
    "paper": DatasetConfig(),
}


def _default_physics(part: str):
    return dataclasses.field(default_factory=lambda: getattr(physics.get(physics.DEFAULT), part))


@dataclasses.dataclass(frozen=True)
class StageConfigs:
    """The configs of every simulation stage, recorded in the file's metadata. The default is
    the default physics; `for_dataset` builds those of a dataset config's physics variant."""

    dataset: DatasetConfig = DatasetConfig()
    scene: scene.SceneConfig = _default_physics("scene")
    action: actions.ActionConfig = _default_physics("action")
    rollout: rollout.RolloutConfig = _default_physics("rollout")
    camera: camera.CameraConfig = camera.CameraConfig()

    @classmethod
    def for_dataset(cls, cfg: DatasetConfig) -> StageConfigs:
        p = physics.get(cfg.physics)
        return cls(dataset=cfg, scene=p.scene, action=p.action, rollout=p.rollout)


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Named arrays, one row per interaction, plus the distinct objects' depth images.

    object_type: index into metadata["object_types"]; object_index: value index within the type;
    object_param: cup yaw (rad) or radius (m); images[image_index[i]] is interaction i's depth
    image (m, z-depth); action [N, 5] = (r_path, phi_path, closed, half_open, open); outcome [N, 5]
    = (dx, dy, dz, sin dyaw, cos dyaw); lifted, valid, touched (the reflex fired): bool; noise
    [N, 3] = placement perturbation (dx, dy, dyaw); ik_error: worst IK residual on the path (m);
    final_qpos [N, nq]: the whole scene's joint state at the read-out (to draw final frames);
    object_qvel [N, 6]: the object's velocity at the read-out (linear m/s, angular rad/s, world
    frame); contact_speed [N]: the tool point's speed (m/s) over the control tick of first
    contact, nan where the hand never touched; settle_s [N]: read-out time after the move (s).
    The last three are None in files of format 1.
    """

    object_type: np.ndarray
    object_index: np.ndarray
    object_param: np.ndarray
    image_index: np.ndarray
    action: np.ndarray
    outcome: np.ndarray
    lifted: np.ndarray
    valid: np.ndarray
    touched: np.ndarray
    noise: np.ndarray
    ik_error: np.ndarray
    final_qpos: np.ndarray
    images: np.ndarray
    metadata: dict
    object_qvel: np.ndarray | None = None
    contact_speed: np.ndarray | None = None
    settle_s: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.action)

    @property
    def gripper(self) -> np.ndarray:
        return np.argmax(self.action[:, 2:5], axis=1)


def grid(cfg: DatasetConfig):
    """Per-interaction grid coordinates (type, value index, gripper, path radius, direction)."""
    t, g, v, r, p = np.meshgrid(
        [scene.OBJECT_TYPES.index(x) for x in cfg.object_types],
        [actions.GRIPPER_STATES.index(x) for x in cfg.gripper_states],
        np.arange(cfg.n_object_values), np.arange(cfg.n_path_radii), np.arange(cfg.n_directions),
        indexing="ij")
    return [a.reshape(-1) for a in (t, g, v, r, p)]


def _package_versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def resolve_engine(engine: str) -> str:
    """'auto' -> 'c' on a CPU, else 'mjx'; other names unchanged."""
    if engine == "auto":
        return "c" if jax.default_backend() == "cpu" else "mjx"
    return engine


def missing_fields(data: Dataset) -> list[str]:
    """The arrays a dataset lacks because its file predates them."""
    return [k for k in ADDED_IN_FORMAT_2 if getattr(data, k) is None]


def object_models(configs: StageConfigs, object_type: str, values: np.ndarray):
    """Compiled models for one object type: one per radius (cylinder, sphere) or one (cup)."""
    if object_type == "cup":
        return [mujoco.MjModel.from_xml_string(scene.scene_xml(configs.scene, "cup"))]
    return [mujoco.MjModel.from_xml_string(scene.scene_xml(configs.scene, object_type, r))
            for r in values]


def render_objects(configs: StageConfigs, object_type: str, values: np.ndarray,
                   models: list[mujoco.MjModel]) -> tuple[np.ndarray, float]:
    """(depth images [n_values, H, W] of each distinct object at its nominal pose, seconds
    spent compiling the renderer): it is compiled ahead of time, so that a caller can time
    rendering apart from the compile."""
    render = jax.jit(camera.make_depth_renderer(models[0], configs.camera))
    poses = []
    for i, value in enumerate(values):
        m = models[0] if object_type == "cup" else models[i]
        d = mujoco.MjData(m)
        qadr = m.joint("object").qposadr[0]
        if object_type == "cup":
            d.qpos[qadr + 3:qadr + 7] = np.asarray(rollout.yaw_quat(value))
        mujoco.mj_forward(m, d)
        poses.append((d.geom_xpos.copy(), d.geom_xmat.copy(), m.geom_size.copy()))
    t0 = time.perf_counter()
    render = render.lower(*poses[0]).compile()  # every object of a type has the same shapes
    compile_s = time.perf_counter() - t0
    return np.stack([np.asarray(render(*pose)) for pose in poses]).astype(np.float32), compile_s


def render_images(configs: StageConfigs) -> np.ndarray:
    """The distinct objects' depth images, as `generate` stores them (`Dataset.images`, in
    the same order), rendered without simulating anything: what the CAE trains on."""
    images = []
    for type_id in sorted(set(_grid_rows(configs)[0]["type"].tolist())):
        object_type = scene.OBJECT_TYPES[type_id]
        values = scene.object_size_values(configs.scene.objects, object_type,
                                          configs.dataset.n_object_values)
        models = object_models(configs, object_type, values)
        images.append(render_objects(configs, object_type, values, models)[0])
    return np.concatenate(images)


def _batches(rows: np.ndarray, batch_size: int):
    return [rows[start:start + batch_size] for start in range(0, len(rows), batch_size)]


def _compile_engines(configs: StageConfigs, prepared: dict, t_type, t_val, noise, r_path,
                     phi_path, t_grip, planner):
    """Every object type's MJX engine, compiled for each of its batch lengths, concurrently,
    one thread each: XLA compiles outside the GIL, so the types' compiles overlap (lowering,
    in Python, does not). With the compilation cache on, each engine's lowered program is
    kept too (`exported`): a later process skips tracing and lowering it. Returns
    {(type id, batch length): future of (the executable, perf_counter when compiled)}."""
    jobs = {}
    for type_id, (values, _, engine) in prepared.items():
        object_type = scene.OBJECT_TYPES[type_id]
        for idx in _batches(np.flatnonzero(t_type == type_id), configs.dataset.batch_size):
            if (type_id, len(idx)) not in jobs:
                args = rollout.plan_inputs(configs.scene.objects, object_type, values, t_val[idx],
                                           noise[idx], r_path[idx], phi_path[idx], t_grip[idx])
                # what the traced engine depends on beyond the code: its models and control
                parts = ("mjx dataset engine", object_type, values.tolist(), configs.scene,
                         configs.action, configs.rollout)
                jobs[type_id, len(idx)] = engine, jax.eval_shape(planner, *args), parts
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(len(jobs), 1))
    futures = {key: pool.submit(lambda e, plan, parts: (exported.compile(e, plan, *parts),
                                                        time.perf_counter()), *job)
               for key, job in jobs.items()}
    pool.shutdown(wait=False)  # its threads end once their compiles are done
    return futures


def _in_compile_order(type_ids, futures: dict):
    """The type ids, each once every one of its engines (`_compile_engines`' futures) has
    compiled: the types that compile first are simulated while the others still compile."""
    remaining = {t: sum(1 for key in futures if key[0] == t) for t in type_ids}
    yield from (t for t, count in remaining.items() if count == 0)
    by_future = {f: key for key, f in futures.items()}
    for f in concurrent.futures.as_completed(by_future):
        t = by_future[f][0]
        remaining[t] -= 1
        if remaining[t] == 0:
            yield t


def _make_engines(configs: StageConfigs, engine_name: str, type_ids, timings: dict) -> dict:
    """{type id: (values, models, engine)} for each object type."""
    prepared = {}
    for type_id in type_ids:
        object_type = scene.OBJECT_TYPES[type_id]
        t0 = time.perf_counter()
        values = scene.object_size_values(configs.scene.objects, object_type,
                                          configs.dataset.n_object_values)
        models = object_models(configs, object_type, values)
        timings["models"] += time.perf_counter() - t0
        t0 = time.perf_counter()  # MJX: put_model and the collision probe's compile
        engine = (rollout.make_mjx_engine(models, configs.scene, configs.action,
                                          rollout_cfg=configs.rollout)
                  if engine_name == "mjx" else
                  rollout.make_c_engine(models, configs.scene, configs.action,
                                        rollout_cfg=configs.rollout))
        timings["compile"] += time.perf_counter() - t0
        prepared[type_id] = values, models, engine
    return prepared


def _close_engines(prepared: dict):
    """Stop the C engines' worker processes (MJX engines hold none)."""
    for _, _, engine in prepared.values():
        getattr(engine, "close", lambda: None)()


# per-interaction results of `simulate_rows`, in Result's names plus the plan's IK residual
SIM_FIELDS = ("object_qpos0", "object_qpos", "touched", "max_speed", "max_spin", "final_qpos",
               "object_qvel", "contact_speed", "settle_s")


def simulate_rows(configs: StageConfigs, engine_name: str, prepared: dict, rows: dict, noise,
                  timings: dict, bar=None, simulate_by_type: dict | None = None,
                  checkpoint: str | None = None) -> dict:
    """Simulate interactions given by grid coordinates `rows` (type, value, gripper, r_path,
    phi_path arrays) and placement noise [n, 3]. Returns {field: [n, ...] array}.

    checkpoint: a folder where each simulated piece of rows is saved and from which a rerun
    reads it back instead of simulating it (the caller keys the folder by what the results
    depend on). The C engine's batches are saved in pieces of CHECKPOINT_ROWS (it simulates
    each row on its own, so the pieces change no result); an MJX batch is one piece (one
    compiled shape). `timings["resumed_rows"]` counts the rows read back. With MJX the
    engines compile concurrently, and on an accelerator each object type is simulated as
    soon as its engines have compiled, while the others still compile (on a CPU, once all
    have: simulating would take the compiles' cores); `timings["compile"]` is the time until
    the last has (on an accelerator it overlaps `timings["simulate"]`) plus the planner's
    compiles."""
    cfg = configs.dataset
    t_type, t_val, t_grip = rows["type"], rows["value"], rows["gripper"]
    r_path, phi_path = rows["r_path"], rows["phi_path"]
    n = len(t_type)
    planner = rollout.row_planner(configs.scene, configs.action)
    engines = {}  # (type id, batch length) -> future of the compiled MJX engine
    order = list(prepared)
    if engine_name == "mjx":
        started = time.perf_counter()  # the plans' shapes from a trace (none compiled)
        engines = _compile_engines(configs, prepared, t_type, t_val, noise, r_path, phi_path,
                                   t_grip, jax.vmap(rollout.make_planner(configs.scene,
                                                                         configs.action)))
        if jax.default_backend() == "cpu":  # simulating would take the compiles' cores
            concurrent.futures.wait(engines.values())
        else:
            order = _in_compile_order(order, engines)
    out = {"ik_error": np.zeros(n, np.float32)}
    for type_id in order:
        values, _, engine = prepared[type_id]
        object_type = scene.OBJECT_TYPES[type_id]
        for idx in _batches(np.flatnonzero(t_type == type_id), cfg.batch_size):
            plan_args = rollout.plan_inputs(configs.scene.objects, object_type, values,
                                            t_val[idx], noise[idx], r_path[idx],
                                            phi_path[idx], t_grip[idx])
            t0, compiled = time.perf_counter(), planner.compile_s
            plan = planner(*plan_args)
            compile_s = planner.compile_s - compiled  # new lengths compile ahead of running
            timings["compile"] += compile_s
            timings["plan"] += time.perf_counter() - t0 - compile_s
            run = engines[type_id, len(idx)].result()[0] if engine_name == "mjx" else engine
            whole = engine_name == "mjx" or not checkpoint
            for piece in [slice(None)] if whole else _batches(np.arange(len(idx)),
                                                              CHECKPOINT_ROWS):
                at = idx[piece]  # the piece's rows
                saved = (os.path.join(checkpoint, f"{object_type}-{at[0]:06d}-{len(at):06d}.npz")
                         if checkpoint else None)
                res = _read_piece(saved)
                if res is None:
                    t0 = time.perf_counter()
                    part = plan if whole else jax.tree.map(lambda a, p=piece: np.asarray(a)[p],
                                                           plan)
                    simulated = run(part)
                    res = {k: np.asarray(getattr(simulated, k)) for k in SIM_FIELDS}
                    elapsed = time.perf_counter() - t0
                    timings["simulate"] += elapsed
                    if simulate_by_type is not None:
                        simulate_by_type[object_type] = (simulate_by_type.get(object_type, 0.0)
                                                         + elapsed)
                    if saved:
                        files.atomic_write(saved, lambda f, r=res: np.savez(f, **r))
                else:
                    timings["resumed_rows"] = timings.get("resumed_rows", 0) + len(at)
                for k in SIM_FIELDS:
                    v = res[k]
                    if k not in out:
                        out[k] = np.zeros((n, *v.shape[1:]), v.dtype)
                    out[k][at] = v
                if bar is not None:
                    bar.update(len(at))
            out["ik_error"][idx] = np.asarray(plan.ik_error)
    if engines:  # the compile phase: until the last engine had compiled
        timings["compile"] += max(f.result()[1] for f in engines.values()) - started
    return out


CHECKPOINT_ROWS = 1024  # rows per saved piece of a C-engine batch: about 15 s on 2 cores (v3)


def _read_piece(path: str | None) -> dict | None:
    """The fields of a saved piece of simulated rows, or None (none saved, or unreadable: then
    simulated again)."""
    if not path or not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in SIM_FIELDS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def checkpoint_key(configs: StageConfigs, engine_name: str) -> str:
    """What a dataset's simulated rows depend on, as a short hash: the configs, the engine, the
    package versions and (for MJX) the device kind. `generate` keeps its pieces under it."""
    what = {"configs": dataclasses.asdict(configs), "engine": engine_name,
            "versions": _package_versions(),
            "device": str(jax.devices()[0].device_kind) if engine_name == "mjx" else None}
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _grid_rows(configs: StageConfigs) -> tuple[dict, np.ndarray]:
    """The grid coordinates of the rows to simulate and their placement noise [n, 3]."""
    cfg = configs.dataset
    t_type, t_grip, t_val, t_r, t_phi = grid(cfg)
    r_values = np.linspace(*configs.action.r_path_range, cfg.n_path_radii)
    phi_values = np.arange(cfg.n_directions) * (2 * np.pi / cfg.n_directions)
    rows = {"type": t_type, "value": t_val, "gripper": t_grip, "r_path": r_values[t_r],
            "phi_path": phi_values[t_phi]}
    n = len(t_type)
    rng = np.random.default_rng(cfg.seed)
    noise = np.concatenate([rng.normal(0.0, cfg.noise_xy, (n, 2)),
                            rng.normal(0.0, cfg.noise_yaw, (n, 1))], axis=1).astype(np.float32)
    if cfg.sample is not None:
        keep = np.sort(np.random.default_rng([cfg.seed, 1]).choice(n, cfg.sample,
                                                                    replace=False))
        rows, noise = {k: v[keep] for k, v in rows.items()}, noise[keep]
    return rows, noise


def generate(configs: StageConfigs, progress: bool = True, log=print,
             checkpoint: str | None = None) -> Dataset:
    """Simulate the whole grid. Invalid interactions are kept, flagged, and reported.

    checkpoint: a folder where the simulated rows are saved as they come (in a subfolder named
    by `checkpoint_key`), so that a rerun after a crash simulates only what is missing and ends
    with the same arrays; the caller deletes the folder once the dataset is saved."""
    from tqdm.auto import tqdm

    cfg = configs.dataset
    engine_name = resolve_engine(cfg.engine)
    rows, noise = _grid_rows(configs)
    t_type, t_val = rows["type"], rows["value"]
    n = len(t_type)
    # compile is apart from plan, render and simulate: the planner, the renderers and the MJX
    # engines (all types at once, before simulating) are compiled ahead of time per shape;
    # models is building the MjModels from MJCF
    timings = {"models": 0.0, "render": 0.0, "plan": 0.0, "compile": 0.0, "simulate": 0.0}
    simulate_by_type = {}
    prepared = _make_engines(configs, engine_name, sorted(set(t_type.tolist())), timings)
    params = np.zeros(n, np.float32)
    images, image_index = [], np.zeros(n, np.int32)
    for type_id, (values, models, _) in prepared.items():
        t0 = time.perf_counter()
        sel = t_type == type_id
        params[sel] = values[t_val[sel]]
        image_index[sel] = sum(len(x) for x in images) + t_val[sel]
        type_images, compile_s = render_objects(configs, scene.OBJECT_TYPES[type_id], values,
                                                models)
        images.append(type_images)
        timings["compile"] += compile_s
        timings["render"] += time.perf_counter() - t0 - compile_s
    bar = tqdm(total=n, desc=f"simulate ({engine_name})", disable=not progress, unit="int")
    pieces = (os.path.join(checkpoint, checkpoint_key(configs, engine_name))
              if checkpoint else None)
    try:
        sim = simulate_rows(configs, engine_name, prepared, rows, noise, timings, bar,
                            simulate_by_type, checkpoint=pieces)
    finally:
        _close_engines(prepared)
    resumed = timings.pop("resumed_rows", 0)  # a count, not seconds
    if resumed and log:
        log(f"dataset: {resumed:,} of {n:,} interactions read back from {pieces}")
    bar.close()

    result = rollout.Result(**{k: sim[k] for k in SIM_FIELDS})
    outcome, lifted, valid = rollout.outcomes(result, configs.rollout)
    meta = {
        "format_version": FORMAT_VERSION,
        "object_types": list(scene.OBJECT_TYPES),
        "gripper_states": list(actions.GRIPPER_STATES),
        "engine": engine_name,
        # MJX's contact handling (mjx_sim.mjx_contacts); C MuJoCo reports each point once
        **({"mjx_contacts": "unique"} if engine_name == "mjx" else {}),
        "device": str(jax.devices()[0].device_kind),
        "configs": dataclasses.asdict(configs),
        "physics": physics_name(configs),
        "seed": cfg.seed,
        "versions": _package_versions(),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
        "timings_s": timings,
        **({"resumed_rows": resumed} if resumed else {}),
        "simulate_s_by_type": simulate_by_type,
        "n_steps_per_interaction": configs.action.n_ticks
        * int(round(configs.action.control_dt / configs.scene.timestep)),
        "mean_steps_simulated": float(np.mean(
            (configs.action.duration - configs.action.settle_time + sim["settle_s"])
            / configs.scene.timestep)),
    }
    data = Dataset(object_type=t_type.astype(np.int8), object_index=t_val.astype(np.int16),
                   object_param=params, image_index=image_index,
                   action=actions.action_vector(rows["r_path"], rows["phi_path"],
                                                rows["gripper"]),
                   outcome=outcome, lifted=lifted, valid=valid, touched=sim["touched"],
                   noise=noise, ik_error=sim["ik_error"],
                   final_qpos=sim["final_qpos"].astype(np.float32),
                   images=np.concatenate(images), metadata=meta,
                   object_qvel=sim["object_qvel"].astype(np.float32),
                   contact_speed=sim["contact_speed"].astype(np.float32),
                   settle_s=sim["settle_s"].astype(np.float32))
    if log:
        log(summary(data))
    return data


def physics_name(configs: StageConfigs) -> str:
    """The physics variant's name, with "+custom" when the configs differ from the variant's."""
    p = physics.get(configs.dataset.physics)
    same = (configs.scene, configs.action, configs.rollout) == (p.scene, p.action, p.rollout)
    return configs.dataset.physics + ("" if same else "+custom")


def configs_of(data: Dataset) -> StageConfigs:
    """The stage configs a dataset was generated with, rebuilt from its metadata (files of
    format 1 predate the physics field: they are v1)."""
    stored = data.metadata["configs"]
    stored = dict(stored, dataset=dict({"physics": "v1"}, **stored["dataset"]))
    configs = _from_dict(StageConfigs, stored)
    # compared as JSON, which turns the configs' tuples into the lists the file holds
    if json.loads(json.dumps(_as_stored(configs, stored))) != json.loads(json.dumps(stored)):
        raise DatasetError("the dataset's configs name fields this code does not know")
    return configs


def _as_stored(obj, stored):
    """dataclasses.asdict(obj) without the fields a file written before they existed lacks:
    those marked {"omit_when_default": True} that hold their default."""
    if not dataclasses.is_dataclass(obj) or not isinstance(stored, dict):
        return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
    return {f.name: _as_stored(getattr(obj, f.name), stored.get(f.name))
            for f in dataclasses.fields(obj)
            if f.name in stored or not (f.metadata.get("omit_when_default")
                                        and getattr(obj, f.name) == f.default)}


def _from_dict(cls, d: dict):
    import typing

    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v, t = d[f.name], hints[f.name]
        if dataclasses.is_dataclass(t):
            v = _from_dict(t, v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def resimulate(data: Dataset, rows: np.ndarray, noise: np.ndarray, engine: str | None = None,
               progress: bool = False, timings: dict | None = None):
    """Simulate dataset rows again with other placement noise [len(rows), 3] (same grid
    coordinates, same physics). Returns (outcome, lifted, valid) as `rollout.outcomes` does.
    timings: a dict given here gets the seconds of each phase (models, plan, compile,
    simulate) added to it."""
    from tqdm.auto import tqdm

    configs = configs_of(data)
    if engine is not None:
        configs = dataclasses.replace(configs, dataset=dataclasses.replace(configs.dataset,
                                                                           engine=engine))
    engine_name = resolve_engine(configs.dataset.engine)
    rows = np.asarray(rows)
    n = len(rows)
    noise = np.asarray(noise, np.float32)
    if engine_name == "mjx":
        # every type's batch padded to the same length (copies of its first row, dropped
        # after): one compiled MJX engine shape for all types instead of one per type
        types = data.object_type[rows]
        counts = {t: int((types == t).sum()) for t in np.unique(types)}
        longest = max(counts.values(), default=0)
        extra = np.concatenate([np.full(longest - c, np.flatnonzero(types == t)[0], np.int64)
                                for t, c in counts.items()] + [np.zeros(0, np.int64)])
        noise = np.concatenate([noise, noise[extra]])
        rows = np.concatenate([rows, rows[extra]])
    gripper = data.gripper[rows]
    sub = {"type": data.object_type[rows].astype(np.int64),
           "value": data.object_index[rows].astype(np.int64), "gripper": gripper,
           "r_path": data.action[rows, 0].astype(np.float64),
           "phi_path": data.action[rows, 1].astype(np.float64)}
    timings = {} if timings is None else timings
    for phase in ("models", "plan", "compile", "simulate"):
        timings.setdefault(phase, 0.0)
    prepared = _make_engines(configs, engine_name, sorted(set(sub["type"].tolist())), timings)
    bar = tqdm(total=len(rows), desc=f"resimulate ({engine_name})", disable=not progress,
               unit="int")
    try:
        sim = simulate_rows(configs, engine_name, prepared, sub, noise, timings, bar)
    finally:
        _close_engines(prepared)
    bar.close()
    return rollout.outcomes(rollout.Result(**{k: sim[k][:n] for k in SIM_FIELDS}),
                            configs.rollout)


def lifted_fractions(data: Dataset) -> dict:
    """{(object type, gripper state): lifted share of its valid interactions, None if none}."""
    meta = data.metadata
    out = {}
    for t, name in enumerate(meta["object_types"]):
        for g, grip in enumerate(meta["gripper_states"]):
            sel = (data.object_type == t) & (data.gripper == g) & data.valid
            out[name, grip] = float(data.lifted[sel].mean()) if sel.any() else None
    return out


def summary(data: Dataset) -> str:
    """Lifted fraction per object type x gripper state, invalid count, stage times."""
    meta = data.metadata
    lines = [f"{len(data)} interactions, engine {meta['engine']} on {meta['device']}",
             "lifted fraction (valid interactions):",
             "  " + "".join(f"{g:>11}" for g in meta["gripper_states"])]
    fractions = lifted_fractions(data)
    for name in meta["object_types"]:
        row = [f"{'-':>11}" if fractions[name, g] is None else f"{fractions[name, g]:11.3f}"
               for g in meta["gripper_states"]]
        lines.append(f"  {name:<9}" + "".join(row))
    n_bad = int((~data.valid).sum())
    lines.append(f"invalid: {n_bad} of {len(data)}"
                 + (f" (first rows: {np.flatnonzero(~data.valid)[:10].tolist()})" if n_bad else ""))
    lines.append(f"max IK residual: {float(data.ik_error.max()):.2e} m")
    lines.append("time per stage (s): " + ", ".join(
        f"{k} {v:.2f}" for k, v in meta["timings_s"].items()))
    return "\n".join(lines)


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save(data: Dataset, path: str) -> str:
    """Write one .npz (no pickles) atomically (`mjx_sim.files`)."""
    if missing_fields(data):
        raise DatasetError(f"cannot write a dataset without {', '.join(missing_fields(data))} "
                           f"as format {FORMAT_VERSION}")
    arrays = {k: getattr(data, k) for k in ARRAY_FIELDS}
    meta = dict(data.metadata, format_version=FORMAT_VERSION, checksum=_checksum(arrays))
    files.atomic_write(path, lambda f: np.savez_compressed(
        f, metadata=np.array(json.dumps(meta)), **arrays))
    return meta["checksum"]


class DatasetError(ValueError):
    """A dataset file that is missing, truncated, tampered with, or from another version."""


def load(path: str) -> Dataset:
    """Read a file written by `save` (format 1 or 2), verifying its format version and checksum.
    Format 1 files lack the fields in ADDED_IN_FORMAT_2 (`missing_fields` names them)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["metadata"]))
            version = meta.get("format_version")
            if version not in (1, FORMAT_VERSION):
                raise DatasetError(f"{path} has format version {version}, this code reads "
                                   f"versions 1 and {FORMAT_VERSION}")
            fields = ARRAY_FIELDS if version == FORMAT_VERSION else [
                k for k in ARRAY_FIELDS if k not in ADDED_IN_FORMAT_2]
            arrays = {k: f[k] for k in fields}
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(f"no dataset file at {path}") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{path} is not a readable dataset file ({e})") from None
    if _checksum(arrays) != meta.get("checksum"):
        raise DatasetError(f"{path}: checksum mismatch (file modified or corrupted)")
    return Dataset(**arrays, metadata=meta)
