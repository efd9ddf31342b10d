"""The live exploration's step compiled whole: choose, propose, render, encode, route, keep,
simulate (MJX), file and learn in one pure function of the loop's state, scanned over steps.

`experiments.live` drives the same loop from the host, a step at a time, with the simulator
and the CAE between two jitted halves. Here (`LiveConfig.loop = "scan"`) every step of every
run is traced once: proposals come from the key of (seed, method, run, step, round), all of a
step's proposal rounds run in one `lax.while_loop` (until every run has kappa candidates or the
rounds are spent), the three object types' renderers see every candidate
(`mjx_sim.live_world.make_renderer`), the kept candidates of every run are simulated together,
dispatched by object type in chunks (`live_world.dispatch_by_type`), and filed by each method's
fit in JAX. The host only sees the loop between scans of `scan_steps` steps (to save a
checkpoint and report progress).
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from latent import regions as region_mod
from latent.cae.train import downsample_traced, encode_traced
from latent.routing import route_points
from latent.triplet import apply_scaler
from mjx_sim import live_world
from mjx_sim.candidates import object_level, object_owner, share_objects

# streams of the scan loop's draws (jax.random.fold_in tags)
_PROPOSALS, _RANDOM_LABELS = 1, 7
# candidates rendered, encoded and routed at once (whole runs' proposals), at most: at 128 x 128
# pixels and three renderers a candidate, about 0.2 GB of images
PROPOSALS_AT_ONCE = 1024
# device memory for the CAE's largest activation over the candidates encoded at once
ENCODE_BYTES = 2 << 30


def candidates_at_once(cae_cfg, per_run: int) -> int:
    """Images rendered and encoded in one pass of the proposal round: whole runs' objects
    (per_run a run's, `LiveConfig.objects` or else its proposals), at most PROPOSALS_AT_ONCE
    and at most what keeps the CAE's largest float32 activation (a convolution's output at its
    layer's resolution, before pooling) within ENCODE_BYTES. At the paper's width the first
    layer's 128 x 128 x 512 output is 32 MiB an image, so 64 (one run's proposals), where
    1,024 asked XLA for over 100 GiB."""
    per_image = max((cae_cfg.image_size >> i) ** 2 * c * 4
                    for i, c in enumerate(cae_cfg.channels))
    runs = max(1, min(PROPOSALS_AT_ONCE, ENCODE_BYTES // per_image) // per_run)
    return runs * per_run


def default_sim_chunk(n: int) -> int:
    """Rollouts per simulator call for n kept candidates a step: a third of them (rounded up
    to a multiple of 8). A step of one object type then takes three calls; an even mix of the
    three takes three to five, at most 5/3 n rollouts. Smaller chunks pad less but run more
    calls one after another, which costs where a call's time hardly grows with its batch (MJX
    on a GPU below some thousands of rollouts): a knob to measure, `--live-sim-chunk`."""
    return max(8, -(-n // 24) * 8)


def scan_length(steps: int, wanted: int) -> int:
    """The largest divisor of steps that is <= wanted: every scan has one length (one
    compile)."""
    if wanted < 1:
        raise ValueError(f"scan_steps must be >= 1, got {wanted}")
    return max(d for d in range(1, min(steps, wanted) + 1) if steps % d == 0)


class ScanSpec(NamedTuple):
    """What the compiled scan is a function of, hashable (one compile per spec and shapes).

    configs: the dataset's stage configs (the world); live: the LiveConfig; explore: the
    ExplorationConfig; methods, n_runs: the batch's layout (method-major); regions: the
    variant's RegionConfigs; image_size: the CAE's input size; n_pool, in_dim, out_dim: the
    pool's rows and the models' widths; seed: the preset's; sim_chunk: rollouts per simulator
    call of one object type; length: steps per scan; encode_at_once: candidates rendered,
    encoded and routed at once (`candidates_at_once`)."""

    configs: Any
    live: Any
    explore: Any
    methods: tuple[str, ...]
    n_runs: int
    regions: Any
    image_size: int | None
    n_pool: int
    in_dim: int
    out_dim: int
    seed: int
    sim_chunk: int
    length: int
    encode_at_once: int = PROPOSALS_AT_ONCE


def map_short_runs(fn, xs, short, batch_size: int):
    """`jax.lax.map(fn, xs, batch_size=batch_size)` over the runs' leading axis, except that a
    block of runs none of which is short is not computed: its outputs are zeros. A proposal
    round's candidates of a run no longer short are all dropped, so its rendering, encoding
    and routing would be wasted; the round's lock-step loop goes on while any run is short.
    The blocks are lax.map's: whole blocks of batch_size runs, then the rest in one.

    Args:
      fn: a function of one run's arrays (a pytree of leaves without the run axis).
      xs: a pytree of [n_runs, ...] arrays.
      short: [n_runs] bool, the runs whose outputs are wanted.
      batch_size: runs computed at once (vmapped), at least 1.
    """
    n = short.shape[0]
    out = jax.eval_shape(fn, jax.tree.map(lambda a: a[0], xs))

    def block(args):
        x, wanted = args

        def zeros(_):
            return jax.tree.map(lambda o: jnp.zeros((wanted.shape[0], *o.shape), o.dtype), out)

        return jax.lax.cond(jnp.any(wanted), jax.vmap(fn), zeros, x)

    whole = n - n % batch_size
    parts = []
    if whole:
        head = jax.tree.map(lambda a: a[:whole].reshape(whole // batch_size, batch_size,
                                                        *a.shape[1:]), xs)
        ys = jax.lax.map(block, (head, short[:whole].reshape(-1, batch_size)))
        parts.append(jax.tree.map(lambda a: a.reshape(whole, *a.shape[2:]), ys))
    if whole < n:
        parts.append(block((jax.tree.map(lambda a: a[whole:], xs), short[whole:])))
    return parts[0] if len(parts) == 1 else jax.tree.map(
        lambda *p: jnp.concatenate(p), *parts)


class ScanConsts(NamedTuple):
    """The scan's arrays that do not change over steps. available [B, K]; labels_pool,
    explorable [B, N] (each run's pool labels and rows it may route by); test [B, N'];
    test_rows: the evaluation rows; run_id, method_id [B]; inputs_pool [N, in] (scaled);
    scalers: (codes, actions, outcomes) scalers of the pool; cae: the CAE's TrainState; fits:
    {method: (embedding, clusters)} batched over the method's runs (RandomIM has none);
    code_table: with `LiveConfig.object_levels`, every object level's code [types, levels,
    code] (`live.object_code_table`), else None."""

    available: Any
    labels_pool: Any
    explorable: Any
    test: Any
    test_rows: Any
    run_id: Any
    method_id: Any
    inputs_pool: Any
    scalers: Any
    cae: Any
    fits: Any
    code_table: Any = None


def make_step(spec: ScanSpec):
    """step(carry, t, consts: ScanConsts) -> (carry, record), for lax.scan over the batch of
    every run of every method. carry: (explorer state, x [B, N', in], y [B, N', out],
    region [B, N'], simulated [B]); record: the per-step fields of `live.LIVE_FIELDS` [B]."""
    from im.exploration import make_explorer, make_learn_new_rows

    cfg, ex, methods, n_runs, configs = (spec.live, spec.explore, spec.methods, spec.n_runs,
                                         spec.configs)
    k, batch = ex.k, len(methods) * n_runs
    explorer = make_explorer(ex, spec.in_dim, spec.out_dim)
    learn_one = make_learn_new_rows(explorer, ex.n_regions)
    render = live_world.make_renderer(configs)
    simulate = live_world.make_simulator(configs, spec.sim_chunk)
    neighbours = min(cfg.neighbours, spec.n_pool)
    objects, levels = cfg.objects_per_round, cfg.object_levels
    runs_per_chunk = max(1, spec.encode_at_once // objects)
    base = jax.random.key(spec.seed)
    labellers = {m: region_mod._batch_labeller(m, spec.regions.triplet,
                                               spec.regions.region.scale_features)
                 for m in methods if region_mod.METHODS[m].features is not None}

    def step(carry, t, consts: ScanConsts):
        state, x_d, y_d, reg_d, simulated = carry
        scalers = consts.scalers

        def encode_inputs(c):
            n = c.r_path.shape[0]
            if levels:  # every object on a level: its code looked up, nothing rendered
                codes = consts.code_table[c.object_type, object_level(
                    c.object_type, c.value, configs.scene.objects, levels, jnp)]
            else:
                # the first `objects` candidates hold every object (share_objects): encoded
                first = jax.tree.map(lambda a: a[:objects], c)
                codes = encode_traced(consts.cae, downsample_traced(render(first),
                                                                    spec.image_size))
                if objects < n:
                    codes = codes[object_owner(n, objects)]
            acts = live_world.action(c)
            x = jnp.concatenate([apply_scaler(scalers[0], codes),
                                 apply_scaler(scalers[1], acts)], axis=1)
            return codes, acts, x

        def round_(c):
            """One proposal round of every run still short of kappa: cfg.proposals
            candidates each, routed by their inputs; the first routed to the run's region
            fill its free slots, in proposal order."""
            rnd, count, rounds, kept, codes, acts = c
            short = count < k
            cand = jax.vmap(lambda key: share_objects(live_world.propose(
                jax.random.fold_in(key, rnd), cfg.proposals, configs, levels),
                cfg.objects))(keys)
            # a bounded number of candidates at a time: images, CAE and distances in memory;
            # only blocks with a run still short (the others' candidates are all dropped)
            codes_p, acts_p, x = map_short_runs(encode_inputs, cand, short, runs_per_chunk)
            routed = map_short_runs(lambda a: route_points(
                consts.inputs_pool, a[0], a[1], a[2], neighbours, ex.n_regions),
                (consts.labels_pool, consts.explorable, x), short, runs_per_chunk)
            match = (routed == r[:, None]) & short[:, None]
            slot = jnp.where(match, count[:, None] + jnp.cumsum(match, axis=1) - 1, k)
            put = jax.vmap(lambda old, new, at: old.at[at].set(new, mode="drop"))  # k: dropped
            return (rnd + 1, jnp.minimum(count + jnp.sum(match, axis=1), k),
                    jnp.where(short, rnd + 1, rounds),
                    jax.tree.map(lambda o, n: put(o, n, slot), kept, cand),
                    put(codes, codes_p, slot), put(acts, acts_p, slot))

        r, kk = jax.vmap(explorer.choose)(state, consts.available)
        keys = jax.vmap(lambda m, run: _fold(base, _PROPOSALS, m, run, t))(consts.method_id,
                                                                           consts.run_id)
        empty = jax.vmap(lambda key: live_world.propose(key, k, configs, levels))(keys)
        codes0, acts0, _ = jax.eval_shape(jax.vmap(encode_inputs), empty)
        zeros = jnp.zeros((batch,), jnp.int32)
        init = (jnp.int32(0), zeros, zeros, jax.tree.map(jnp.zeros_like, empty),
                jnp.zeros(codes0.shape, codes0.dtype), jnp.zeros(acts0.shape, acts0.dtype))
        _, count, rounds, kept, codes, acts = jax.lax.while_loop(
            lambda c: (c[0] < cfg.rounds) & jnp.any(c[1] < k), round_, init)
        active = jnp.arange(k)[None, :] < count[:, None]  # [B, k]
        flat = jax.tree.map(lambda a: a.reshape(batch * k, *a.shape[2:]), kept)
        outcome, _, ok = simulate(flat, active.reshape(-1))
        outcome = jnp.nan_to_num(outcome).reshape(batch, k, -1)
        valid = ok.reshape(batch, k)
        filed = []
        for i, m in enumerate(methods):  # static: each method's runs through their own fits
            sl = slice(i * n_runs, (i + 1) * n_runs)
            if m in labellers:
                embedding, clusters = consts.fits[m]
                filed.append(labellers[m](embedding, clusters, codes[sl], acts[sl],
                                          outcome[sl]).astype(jnp.int32))
            else:  # RandomIM: a uniform label
                filed.append(jax.vmap(lambda run: jax.random.randint(
                    _fold(base, _RANDOM_LABELS, run, t), (k,), 0, ex.n_regions))(
                        consts.run_id[sl]))
        filed = jnp.concatenate(filed)
        x_new = jnp.concatenate([apply_scaler(scalers[0], codes),
                                 apply_scaler(scalers[1], acts)], axis=-1)
        y_new = apply_scaler(scalers[2], outcome)
        # valid rows first, as Explorer.learn expects
        order = jnp.argsort(~valid, axis=1, stable=True)
        take = lambda a: jnp.take_along_axis(  # noqa: E731
            a, order if a.ndim == 2 else order[..., None], axis=1)
        x_new, y_new, filed_v, valid_v = take(x_new), take(y_new), take(filed), take(valid)
        rows = jnp.broadcast_to(spec.n_pool + t * k + jnp.arange(k, dtype=jnp.int32),
                                (batch, k))
        state, rec, x_d, y_d, reg_d = jax.vmap(learn_one)(
            state, r.astype(jnp.int32), kk, rows, valid_v, x_d, y_d, reg_d, consts.test,
            consts.test_rows, x_new, y_new, filed_v)
        simulated = simulated + count
        record = {"mse": rec.mse, "region": r, "n_used": rec.n_used, "kept": count,
                  "rounds": rounds, "filed_as_routed": jnp.sum((filed == r[:, None]) & valid,
                                                               axis=1),
                  "simulated": simulated}
        return (state, x_d, y_d, reg_d, simulated), {
            f: v.astype(jnp.float32 if f == "mse" else jnp.int32) for f, v in record.items()}

    return step


def _fold(key, *data):
    for d in data:
        key = jax.random.fold_in(key, d)
    return key


@functools.lru_cache(maxsize=4)
def _jitted_scan(spec: ScanSpec):
    step = make_step(spec)

    @jax.jit
    def scan(carry, first, consts):
        return jax.lax.scan(lambda c, t: step(c, t, consts), carry,
                            first + jnp.arange(spec.length, dtype=jnp.int32))

    return scan


_COMPILED: dict = {}


def compiled_scan(spec: ScanSpec, carry, first, consts):
    """(scan, compile seconds): scan(carry, first, consts) -> (carry, records [length, B]
    each), spec.length steps from step `first`, compiled ahead of time for these arguments'
    shapes and kept for every later run of the same spec and shapes (0 s then)."""
    shapes = jax.tree.map(lambda a: jax.ShapeDtypeStruct(
        jnp.shape(a), a.dtype if hasattr(a, "dtype") else jnp.result_type(a)),
        (carry, first, consts))
    key = (spec, jax.tree.structure(shapes), tuple(jax.tree.leaves(shapes)))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    _COMPILED.clear()  # one at a time: a compiled scan holds its constants in memory
    _COMPILED[key] = _jitted_scan(spec).lower(carry, first, consts).compile()
    return _COMPILED[key], time.perf_counter() - t0


def memory_bytes(compiled) -> dict | None:
    """What XLA reserves for a compiled program, in bytes: {"temp", "argument", "output"}
    (temp: the buffers live inside it, the part a larger batch or a wider CAE grows); None
    where the backend does not say."""
    try:
        stats = compiled.memory_analysis()
    except (NotImplementedError, AttributeError, RuntimeError):
        return None
    if stats is None:
        return None
    return {"temp": int(stats.temp_size_in_bytes), "argument": int(stats.argument_size_in_bytes),
            "output": int(stats.output_size_in_bytes)}


def as_numpy(records) -> dict:
    """The scan's records [L, B] as numpy [B, L]."""
    return {f: np.asarray(v).T for f, v in records.items()}
