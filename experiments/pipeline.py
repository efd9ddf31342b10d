"""The pipeline's steps after the dataset: pool -> test splits -> regions -> exploration.

Every key is derived from one root seed by name and index (`RunKeys`), so run r of a method gets
the same bootstrap, test split and regions whichever experiment asks for it and however many runs
are computed together; only the exploration's own draws depend on the variant. Run r's test
split is shared by every method (paired comparisons), while the exploration's random draws are
independent per method and run (the statistics assume independent samples). Model inputs and
targets are min-max scaled over the pool (the paper does not say how it scaled them; scaling
makes the MSE comparable across outcome components).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
import zlib
from typing import NamedTuple

import jax
import numpy as np

from im.config import ExplorationConfig
from im.exploration import (
    evaluation_width,
    make_explorer,
    minibatch_updates,
    model_io,
    region_model,
    run_many,
    window_setting,
)
from im.local_models import LEAKS
from im.region_adaptation import RegionModel
from latent import checkpoint as checkpoint_mod
from latent import regions as region_mod
from latent.triplet import apply_scaler, fit_scaler

METHOD_ORDER = tuple(region_mod.METHODS)  # latent, object, action, outcome, random
RECORD_FIELDS = ("mse", "region", "lp", "error", "n_used")
PER_REGION = ("lp", "error", "sizes")  # record fields with a trailing region axis
OPTIONAL_FIELDS = ("theta", "sizes", "relabelled", "split")  # adaptive windows and regions


class Pool(NamedTuple):
    """The valid interactions: dataset rows, raw features, and their min-max scaled versions."""

    rows: np.ndarray
    codes: np.ndarray
    actions: np.ndarray
    outcomes: np.ndarray
    scaled: tuple


def make_pool(data, image_codes) -> Pool:
    rows, codes, actions, outcomes = region_mod.dataset_inputs(data, image_codes)
    scaled = tuple(np.asarray(_min_max_scaled(x)) for x in (codes, actions, outcomes))
    return Pool(rows, codes, actions, outcomes, scaled)


@jax.jit  # one program per shape (op by op, each operation compiles its own)
def _min_max_scaled(x):
    return apply_scaler(fit_scaler(x), x)


@jax.jit
def _fold_in_each(base, run_ids):
    return jax.vmap(lambda r: jax.random.fold_in(base, r))(run_ids)


class RunKeys:
    """Named, indexed keys from one seed: keys(stream, run_ids) -> [R] keys, where stream is a
    string such as "regions", "split" or "explore/main/latent"."""

    def __init__(self, seed: int):
        self.root = jax.random.key(seed)

    def keys(self, stream: str, run_ids) -> jax.Array:
        base = jax.random.fold_in(self.root, zlib.crc32(stream.encode()))
        return _fold_in_each(base, np.asarray(run_ids, np.uint32))


def test_masks(keys: RunKeys, run_ids, n: int, fraction: float) -> np.ndarray:
    """[R, n] bool: each run's held-out test split (never sampled by the exploration)."""
    return np.asarray(_split_masks(keys.keys("split", run_ids), n, fraction))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _split_masks(keys, n: int, fraction: float):
    return jax.vmap(lambda k: jax.random.uniform(k, (n,)) < fraction)(keys)


def region_labels(keys: RunKeys, run_ids, method: str, pool: Pool,
                  cfgs: region_mod.RegionConfigs, embeddings: dict | None = None,
                  compile_only: bool = False) -> tuple[np.ndarray, object] | None:
    """(labels [R, N], RegionFit) of the given runs; run r's regions depend on r alone.
    embeddings: trained embeddings kept between calls; compile_only: compile their fit, return
    None (`regions.form_regions_batch`)."""
    return region_mod.form_regions_batch(keys.keys("regions", run_ids), method, pool.codes,
                                         pool.actions, pool.outcomes, cfgs, embeddings,
                                         compile_only=compile_only)


def fit_points(fit, pool: Pool, cfgs: region_mod.RegionConfigs):
    """(points [R, N, d] or None, ClusterParams [R, K, ...] or None) of a batched RegionFit:
    every interaction's point in each run's cluster space and the run's mixture, what adaptive
    regions start from (RandomIM: no points, no clusters)."""
    if fit.clusters is None:
        return None, None
    n_runs = len(np.asarray(fit.refits))
    points = np.stack([region_mod.embed_points(region_mod.unstack(fit, r), pool.codes,
                                               pool.actions, pool.outcomes, cfgs)
                       for r in range(n_runs)])
    return points, jax.tree.map(np.asarray, fit.clusters)


def region_points(keys: RunKeys, run_ids, method: str, pool: Pool,
                  cfgs: region_mod.RegionConfigs):
    """(labels [R, N], points, clusters) of the given runs (`fit_points`)."""
    labels, fit = region_labels(keys, run_ids, method, pool, cfgs)
    return (labels, *fit_points(fit, pool, cfgs))


class ExplorePart(NamedTuple):
    """One variant's share of a batched exploration call: its config, {method: labels [R, N]},
    test masks [R, N] and the key stream its runs draw from; for adaptive regions also
    {method: (points [R, N, d] or None, ClusterParams [R, K, ...] or None)} (`region_points`).
    also: other variants' {method: labels [R, N]} that differ from `labels` on the test rows
    only (a variant scoring the same runs another way, e.g. routed): the runs are scored by
    each as well, which gives those variants' results without running them again."""

    cfg: ExplorationConfig
    labels: dict
    tests: np.ndarray
    stream: str
    regions: dict | None = None
    also: tuple = ()


def stand_in_part(cfg: ExplorationConfig, methods, tests, stream: str,
                  twins: int = 0) -> ExplorePart:
    """An ExplorePart of the shapes a variant's part will have, every label 0 and `twins`
    other scorings: for `explore_parts(..., compile_only=True)` before the regions are fitted.
    Frozen regions only (adaptive regions' programs follow their fitted clusters' shapes)."""
    if cfg.adaptive_regions:
        raise ValueError("stand_in_part: adaptive regions need their fitted clusters")
    zeros = np.zeros(np.shape(tests), np.int32)
    labels = {m: zeros for m in methods}
    return ExplorePart(cfg, labels, np.asarray(tests), stream,
                       also=tuple(labels for _ in range(twins)))


class ProgramShapes(NamedTuple):
    """What decides the program `explore_parts` compiles for a batch of parts: the explorer's
    config (the parts' program config at their most regions, the model kind fixed), the runs
    a call, the test rows' padded width and the other scorings every run carries. Batches
    that agree in it run one program, so one compile ahead serves them all."""

    explorer: ExplorationConfig
    per_call: int
    eval_width: int
    scorings: int


def program_shapes(parts: list[ExplorePart], chunk: int | None = None,
                   scorings: int = 0) -> ProgramShapes:
    """`explore_parts(parts, chunk=chunk, scorings=scorings)`'s ProgramShapes; they follow
    from the configs, run counts and test masks alone, not from the labels' values."""
    program = dataclasses.replace(program_config(parts[0].cfg),
                                  n_regions=max(part.cfg.n_regions for part in parts))
    total = sum(len(part.labels) * np.shape(part.tests)[0] for part in parts)
    # the test rows' padded length: the most test rows of any run, a bound on every region's
    # that follows from the splits alone. A bound from the labels would follow the dataset and
    # the CAE, whose last bits differ between processes on a GPU, and so would change the
    # program between runs of one preset (a miss in the persistent compilation cache).
    eval_width = evaluation_width(np.concatenate([np.asarray(part.tests) for part in parts]))
    # a given chunk is every device's share of every call, a smaller batch padded up to it:
    # batches of one program then share one compiled shape whatever their run counts, and each
    # device runs the program one device would, so results do not depend on the device count
    per_call = total if chunk is None else max(1, chunk) * len(jax.devices())
    return ProgramShapes(explorer_config(program), per_call, eval_width,
                         max([scorings] + [len(part.also) for part in parts]))


def _region_models(parts: list, program: ExplorationConfig) -> RegionModel:
    """Every part's and method's runs' RegionModels, stacked in explore_parts' run order, padded
    to the program's region slots and to the widest method's points."""
    widths = [p[0].shape[-1] for part in parts for p in part.regions.values() if p[0] is not None]
    dim = max(widths, default=1)
    models = []
    for part in parts:
        for m in part.labels:
            points, clusters = part.regions[m]
            n_runs = len(part.labels[m])
            for r in range(n_runs):
                if points is None:  # RandomIM: regions that stay as they are
                    k = part.cfg.n_regions
                    dummy = region_mod.clustering.ClusterParams(
                        np.zeros(k, np.float32), np.zeros((k, dim), np.float32),
                        np.tile(np.eye(dim, dtype=np.float32), (k, 1, 1)))
                    models.append(region_model(np.zeros((part.labels[m].shape[1], dim)), dummy,
                                               program.region_slots, dim, adapt=False,
                                               reg_covar=program.refit_reg_covar))
                else:
                    models.append(region_model(points[r], jax.tree.map(lambda a, r=r: a[r],
                                                                       clusters),
                                               program.region_slots, dim,
                                               reg_covar=program.refit_reg_covar))
    return jax.tree.map(lambda *a: np.stack(a), *models)


def program_config(cfg: ExplorationConfig) -> ExplorationConfig:
    """What must agree for variants to share one compiled program and batch: all of the config
    but epsilon, the LP window (theta, fixed or adaptive, and its bounds) and the activation
    (run inputs; the fused training kernel compiles the activation in) and n_regions (a batch
    runs with the largest count, the other runs padded with empty regions that are never
    available, which changes none of their draws: `im.exploration`). These are set to fixed
    values here; the adaptive window's trend length stays (an array's length)."""
    activation = ExplorationConfig.activation if cfg.train_kernel == "xla" else cfg.activation
    return dataclasses.replace(cfg, epsilon=ExplorationConfig.epsilon, n_regions=1,
                               theta=ExplorationConfig.theta,
                               theta_mode=ExplorationConfig.theta_mode,
                               theta_min=ExplorationConfig.theta_min,
                               theta_max=ExplorationConfig.theta_max, activation=activation)


def explorer_config(cfg: ExplorationConfig) -> ExplorationConfig:
    """The config an Explorer is built from: the program config with the model kind fixed. The
    inputs and targets are the program's arguments, so forward and inverse models of the same
    widths ([I_enc, A] -> O and [I_enc, O] -> A: 13 -> 5 both) run one compiled program."""
    return dataclasses.replace(cfg, model="forward")


def explore_methods(cfg: ExplorationConfig, pool: Pool, labels: dict, tests: np.ndarray,
                    keys: RunKeys, stream: str, chunk: int | None = None,
                    checkpoint: str | None = None, log=None) -> dict:
    """Every method's runs of one exploration config as one vmapped batch (methods x runs).

    chunk: runs per device in each compiled call (None: all runs in one call, split over the
    devices); halved automatically while a call runs out of device memory. With a chunk, every
    device runs the same program as a single device would, so results are bit-identical for any
    device count; without one, a device's share, and so float32 rounding, depends on the count.
    checkpoint: a folder where each finished chunk is saved with orbax and from which a rerun
    restores it instead of recomputing (resume after a crash in the middle of a long
    exploration), whatever chunk size the rerun uses.

    labels: {method: [R, N]}; tests [R, N]. Returns {method: {"mse" [R, T], "initial_mse" [R],
    "region" [R, T], "lp" [R, T, K], "error" [R, T, K], "n_used" [R, T]}} as numpy.
    """
    return explore_parts([ExplorePart(cfg, labels, tests, stream)], pool, keys, chunk,
                         checkpoint, log)[0]


def _check_part(part: ExplorePart) -> None:
    cfg, tests = part.cfg, np.asarray(part.tests)
    explorable = (~tests).sum(axis=1)
    if cfg.k > explorable.min():
        r = int(np.argmin(explorable))
        raise ValueError(f"k = {cfg.k} interactions per step is larger than run {r}'s whole "
                         f"explorable pool ({int(explorable[r])} interactions)")
    for other in part.also:
        if set(other) != set(part.labels):
            raise ValueError(f"also: methods {sorted(other)} are not the part's "
                             f"{sorted(part.labels)}")
    for prefix, labels in [("", part.labels)] + [("also, ", o) for o in part.also]:
        for m, lab in labels.items():
            lab = np.asarray(lab)
            if lab.shape != tests.shape:
                raise ValueError(f"{prefix}{m}: labels have shape {lab.shape}, the test masks "
                                 f"{tests.shape}")
            if lab.min() < 0 or lab.max() >= cfg.n_regions:
                raise ValueError(f"{prefix}{m}: region labels outside [0, {cfg.n_regions})")
            if prefix and not np.array_equal(lab[~tests], np.asarray(part.labels[m])[~tests]):
                raise ValueError(f"also, {m}: the labels differ from the part's on explorable "
                                 f"rows; only how test rows are scored may differ")
    if cfg.adaptive_regions and (part.regions is None or set(part.regions) != set(part.labels)):
        raise ValueError("adaptive regions need each method's points and clusters "
                         "(ExplorePart.regions, from pipeline.region_points)")
    if part.also and cfg.adaptive_regions:
        raise ValueError("adaptive regions relabel the test rows: no other scoring (also)")


def explore_parts(parts: list[ExplorePart], pool: Pool, keys: RunKeys,
                  chunk: int | None = None, checkpoint: str | None = None,
                  log=None, scorings: int = 0, compile_only: bool = False,
                  clock: dict | None = None) -> list[dict]:
    """Several variants' explorations as one batch of runs (one program, as few compiled calls
    as the chunk size allows). The exploration is a chain of small dependent updates, so a
    device that the runs do not saturate (a GPU with the paper's small models) takes little
    more time for a larger batch: batching the epsilon or region-count variants saves whole
    calls and compiles. (Expected, not yet measured on a GPU.) Every part must have the same
    `program_config`. Returns one `explore_methods` result per part, in order, then one per
    labelling in each part's `also`, in order; each run's numbers depend on its own inputs
    alone, not on what it was batched with (up to float32 rounding, which may differ between
    batch shapes). scorings: the other scorings every run carries at least (a part with fewer
    than that repeats its own labels), so that batches with and without `also` can share one
    program. compile_only: compile the program the calls would run and return [] (nothing
    run): a later call of these shapes then runs at once. The shapes follow from the configs,
    run counts, test masks and the pool's size, not from the labels' values, so parts with
    stand-in labels (`stand_in_part`) compile the program of the real ones. clock, when
    given, gains where the batch's time went: "calls" (compiled calls run), "call_s" (from a
    call's start until its results are on the host: the device's work, and a compile where
    none was made ahead), "checkpoint_s" (saving the chunks), "sequential_updates" (the
    minibatch updates its calls' runs did one after another, `minibatch_updates`: call_s over
    it is the time an update took) and "run_updates_max" (the most updates of one run)."""
    if not parts:
        return []
    program = program_config(parts[0].cfg)
    for part in parts:
        if program_config(part.cfg) != program:
            raise ValueError("explore_parts: the parts' configs differ in more than epsilon, "
                             "the LP window, the activation and n_regions")
        _check_part(part)
    shapes = program_shapes(parts, chunk, scorings)
    program = dataclasses.replace(program, n_regions=shapes.explorer.n_regions)
    inputs, targets = model_io(program, *pool.scaled)
    explorer = _explorer(shapes.explorer, inputs.shape[1], targets.shape[1])
    run_keys, all_labels, all_tests, epsilons, thetas, leaks, spans = [], [], [], [], [], [], []
    windows = []
    # other scorings: as many for every run (a part with fewer repeats its own labels)
    n_also = shapes.scorings
    also_labels = []
    for part in parts:
        n_runs = np.asarray(part.tests).shape[0]
        for m in part.labels:
            run_keys.append(keys.keys(f"{part.stream}/{m}", np.arange(n_runs)))
            all_labels.append(np.asarray(part.labels[m]))
            others = [np.asarray(o[m]) for o in part.also]
            also_labels.append(np.stack(others + [all_labels[-1]] * (n_also - len(others)),
                                        axis=1) if n_also else None)
            all_tests.append(np.asarray(part.tests))
            epsilons.append(np.full(n_runs, part.cfg.epsilon, np.float32))
            thetas.append(np.full(n_runs, part.cfg.theta, np.int32))
            leaks.append(np.full(n_runs, LEAKS[part.cfg.activation], np.float32))
            windows.append(np.tile(window_setting(part.cfg), (n_runs, 1)))
        spans.append((list(part.labels), n_runs, part.cfg.region_slots))
    run_keys = np.concatenate([np.asarray(jax.random.key_data(k)) for k in run_keys])  # on the host
    all_labels = np.concatenate(all_labels).astype(np.int32)
    all_tests, epsilons = np.concatenate(all_tests), np.concatenate(epsilons)
    thetas, leaks, windows = np.concatenate(thetas), np.concatenate(leaks), np.concatenate(windows)
    also_labels = np.concatenate(also_labels).astype(np.int32) if n_also else None
    models = _region_models(parts, program) if program.adaptive_regions else None
    total = len(all_labels)
    eval_width, per_call, n_devices = shapes.eval_width, shapes.per_call, len(jax.devices())
    inputs, targets = jax.device_put((inputs, targets))

    def call(rows, compile_only=False):
        # the runs' rows taken on the host: on the device each run count compiles a gather
        key_data, labels, tests, eps, theta, leak, window = jax.device_put(
            (run_keys[rows], all_labels[rows], all_tests[rows], epsilons[rows], thetas[rows],
             leaks[rows], windows[rows]))
        return run_many(
            explorer, jax.random.wrap_key_data(key_data), inputs, targets, labels, tests,
            epsilons=eps, thetas=theta, leaks=leak, eval_width=eval_width,
            also_regions=None if also_labels is None else also_labels[rows],
            region_models=None if models is None else jax.device_put(
                jax.tree.map(lambda a: np.asarray(a)[rows], models)),
            compile_only=compile_only, windows=window)

    if compile_only:
        call(np.arange(per_call) % total, compile_only=True)
        return []
    chunks, start = [], 0
    while start < total:
        found = _find_chunk(checkpoint, start)
        if found:
            path, stop = found
            piece, _ = checkpoint_mod.restore(path)
        else:
            stop = min(start + per_call, total)
            rows = np.arange(start, start + per_call) % total  # the last is padded: one shape
            began = time.perf_counter()
            try:
                _, rec, initial = call(rows)
            except Exception as e:  # noqa: BLE001  (XLA raises its own runtime error type)
                per_device = -(-per_call // n_devices)
                if not _out_of_memory(e) or per_device == 1:
                    raise
                per_call = max(1, per_device // 2) * n_devices
                if log:
                    log(f"out of device memory with {len(rows)} runs per call; retrying with "
                        f"{per_call}")
                continue
            piece = {f: np.asarray(getattr(rec, f))[:stop - start] for f in RECORD_FIELDS
                     + tuple(f for f in OPTIONAL_FIELDS if getattr(rec, f) is not None)}
            if n_also:
                initial, piece["also_initial_mse"] = (np.asarray(a)[:stop - start]
                                                      for a in initial)
                piece["also_mse"] = np.asarray(rec.also_mse)[:stop - start]
            piece["initial_mse"] = np.asarray(initial)[:stop - start]
            saving = time.perf_counter()
            if checkpoint:  # orbax writes to a temporary directory and renames it when complete
                checkpoint_mod.save(os.path.join(checkpoint, f"runs-{start:06d}-{stop:06d}"),
                                    piece, {"rows": [start, stop]}, overwrite=True)
            if clock is not None:
                # the minibatch updates the call's runs did one after another (lock-step)
                per_run, sequential, _ = minibatch_updates(program, piece["region"])
                clock["sequential_updates"] = clock.get("sequential_updates", 0) + sequential
                clock["run_updates_max"] = max(clock.get("run_updates_max", 0),
                                               int(per_run.max(initial=0)))
                clock["calls"] = clock.get("calls", 0) + 1
                clock["call_s"] = clock.get("call_s", 0.0) + saving - began
                clock["checkpoint_s"] = (clock.get("checkpoint_s", 0.0)
                                         + time.perf_counter() - saving)
        chunks.append(piece)
        start = stop
    # the fields every chunk has (a chunk restored from a run before other scorings existed
    # has none of theirs; it is then only in a batch without them)
    rec = {f: np.concatenate([np.asarray(c[f]) for c in chunks]) for f in chunks[0]
           if all(f in c for c in chunks)}
    also_mse, also_initial = rec.pop("also_mse", None), rec.pop("also_initial_mse", None)
    if any(part.also for part in parts) and also_mse is None:
        raise ValueError(f"explore_parts: the chunks restored from {checkpoint} hold no other "
                         f"scorings; delete that folder to compute them")
    out, scored, row = [], [], 0
    for part, (methods, n_runs, k) in zip(parts, spans, strict=True):
        res, others = {}, [{} for _ in part.also]
        # the window is recorded for every run of the program; kept where it adapts
        fields = {f: v for f, v in rec.items()
                  if f != "theta" or part.cfg.theta_mode == "adaptive"}
        for m in methods:
            # per-region records back to the part's own regions (padding dropped)
            res[m] = {f: v[row:row + n_runs, ..., :k] if f in PER_REGION else v[row:row + n_runs]
                      for f, v in fields.items()}
            for e, other in enumerate(others):  # the same runs, scored by another labelling
                other[m] = dict(res[m], mse=also_mse[row:row + n_runs, :, e],
                                initial_mse=also_initial[row:row + n_runs, e])
            row += n_runs
        out.append(res)
        scored.extend(others)
    return out + scored


def _out_of_memory(e: Exception) -> bool:
    text = str(e)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def _find_chunk(checkpoint: str | None, start: int):
    """(path, stop) of a finished chunk checkpoint that begins at run `start`, if any."""
    if not checkpoint or not os.path.isdir(checkpoint):
        return None
    prefix = f"runs-{start:06d}-"
    for name in sorted(os.listdir(checkpoint)):
        if name.startswith(prefix) and name[len(prefix):].isdigit():
            return os.path.join(checkpoint, name), int(name[len(prefix):])
    return None


@functools.lru_cache(maxsize=32)
def _explorer(cfg: ExplorationConfig, in_dim: int, out_dim: int):
    """One Explorer per config, so that run_many's compiled program is shared between variants
    and calls with the same config and shapes."""
    return make_explorer(cfg, in_dim, out_dim)
