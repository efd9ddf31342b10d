"""Live exploration: the robot acts in the simulator inside the learning loop.

The pool experiments draw from interactions simulated beforehand, each already labelled with its
region (computed from its outcome). Here, after the same bootstrap (the run's regions, frozen,
and each region's initial set from the pool), every step:

1. picks a region by learning progress, epsilon-greedy (`Explorer.choose`);
2. proposes candidates from the continuous spaces (`mjx_sim.candidates.propose`: object type,
   radius or cup yaw in the paper's ranges, placement noise as in the dataset, r_path, phi_path,
   gripper state), `LiveConfig.proposals` per round;
3. renders and encodes each candidate's object (depth image -> the sweep's CAE -> I_enc) and
   routes it by its inputs alone (I_enc, action) with a k-NN over the run's explorable pool rows
   (`latent.routing.route_points`), keeping the first kappa (`ExplorationConfig.k`) routed to
   the chosen region, over at most `LiveConfig.rounds` rounds; a step that finds fewer records
   how many, and nothing is swapped in;
4. simulates the kept candidates (`mjx_sim.candidates.simulate`: C MuJoCo, or on an
   accelerator MJX with the object's model a function of its radius) and files each under
   the region the method gives its full triplet (object, action, outcome: the run's embedding
   and clusters, `latent.regions.apply_regions_batch`; RandomIM a uniform label), which may
   differ from the region it was routed to (both recorded);
5. measures the chosen region's model on them (e_n), trains it and updates learning progress
   (`Explorer.learn`).

Each run's new interactions are appended to its own copy of the pool's model inputs; the test
rows, and so the weighted MSE, are the pool experiments' (paper eqs. 3-4, own region). At the
end every run's models are also scored with each test row routed by its inputs. The host
drives the loop (the simulator and the CAE between two jitted halves of a step); every run of
every method moves through one step together. With a checkpoint folder the loop saves its
state every `checkpoint_s` seconds, and a rerun continues from the last save: every draw of a
step comes from the seed, the run and the step, so the resumed runs equal uninterrupted ones.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import LiveConfig
from im.exploration import (
    eval_set,
    evaluation_rows,
    evaluation_width,
    make_explorer,
    make_learn_new_rows,
    region_test_counts,
    weighted_mse,
)
from latent import checkpoint as checkpoint_mod
from latent import regions as region_mod
from latent.routing import route_points, route_tests_jax
from latent.triplet import apply_scaler, fit_scaler
from mjx_sim import candidates as cand_mod
from mjx_sim import dataset as dataset_mod
from mjx_sim import scene

LIVE_FIELDS = ("mse", "region", "n_used", "kept", "rounds", "filed_as_routed", "simulated")


def _check(variant, cfg: LiveConfig) -> None:
    ex = variant.explore
    if ex.model != "forward":
        raise ValueError("live exploration routes candidates by their inputs: it needs forward "
                         "models ([I_enc, A] -> O)")
    if ex.adaptive_regions:
        raise ValueError("live exploration keeps the bootstrap's regions (regions_mode "
                         "'frozen')")
    if cfg.proposals < ex.k:
        raise ValueError(f"LiveConfig.proposals ({cfg.proposals}) must be >= kappa = {ex.k}")


def world_configs(sweep):
    """The stage configs the live loop simulates with: those the sweep's dataset was made
    with, so that live and pool interactions come from one world."""
    return dataset_mod.configs_of(sweep.dataset())


def cae_state(sweep):
    """The sweep's trained CAE (its checkpoint), or a one-line error."""
    from latent.cae import load_cae

    path = sweep.dir.path("cae", "checkpoint")
    if not os.path.isdir(path):
        raise FileNotFoundError(f"live exploration encodes new objects with the CAE, whose "
                                f"checkpoint {path} is missing: rerun the cae stage in "
                                f"{sweep.dir.root} (without --cae-from)")
    return load_cae(path)[0]


PHASES = ("choose", "propose_render_encode", "route", "simulate", "file", "learn")


def object_code_table(configs, state_cae, image_size: int | None, levels: int) -> np.ndarray:
    """[object types, levels, code] the CAE code of every object level
    (`LiveConfig.object_levels`): each type's object at each of its levels rendered at its
    nominal pose, as a candidate is (`mjx_sim.candidates.render`), and encoded. The table
    holds what encoding the candidate itself would give, to float32 rounding (the encoder
    sees the images in other batches)."""
    from latent.cae import downsample, encode

    per_type = []
    for t, name in enumerate(scene.OBJECT_TYPES):
        lo, hi = cand_mod.value_range(configs.scene.objects, name)
        value = lo + (hi - lo) * cand_mod.level_units(levels)
        objects = cand_mod.Candidates(
            object_type=np.full(levels, t), value=value, noise=np.zeros((levels, 3), np.float32),
            r_path=np.zeros(levels), phi_path=np.zeros(levels), gripper=np.zeros(levels, int))
        per_type.append(np.asarray(encode(state_cae, downsample(cand_mod.render(configs, objects),
                                                                image_size)), np.float32))
    return np.stack(per_type)


def _to_saved(tree):
    """PRNG key leaves as their raw data (orbax stores arrays only)."""
    return jax.tree.map(lambda a: jax.random.key_data(a)
                        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key) else a, tree)


def _from_saved(saved, like):
    """The inverse of _to_saved, with `like`'s structure and key types."""
    return jax.tree.map(lambda a, ref: jax.random.wrap_key_data(a, impl=jax.random.key_impl(ref))
                        if jax.dtypes.issubdtype(ref.dtype, jax.dtypes.prng_key) else a,
                        saved, like)


def resolve_loop(cfg: LiveConfig) -> str:
    """The loop that runs: cfg.loop, with "auto" the compiled scan where MJX simulates (on an
    accelerator) and the host loop with the C engine."""
    engine = dataset_mod.resolve_engine(cfg.engine)
    loop = cfg.loop if cfg.loop != "auto" else ("scan" if engine == "mjx" else "host")
    if loop == "scan" and engine != "mjx":
        raise ValueError("LiveConfig.loop 'scan' simulates inside the compiled step with MJX: "
                         "set live.engine=mjx (or auto on an accelerator), or live.loop=host")
    return loop


def run_live(sweep, variant, cfg: LiveConfig, stream: str, log=None,
             timings: dict | None = None, checkpoint: str | None = None,
             checkpoint_s: float = 300.0, scan_steps: int = 25,
             sim_chunk: int | None = None, progress=None) -> dict:
    """Every method's live runs of one variant. Returns {method: {"mse" [R, T], "initial_mse"
    [R], "region" [R, T], "n_used" [R, T], "kept" [R, T] (candidates kept per step), "rounds"
    [R, T] (proposal rounds used), "filed_as_routed" [R, T] (kept candidates filed under the
    region they were routed to), "simulated" [R, T] (interactions simulated so far, bootstrap
    excluded), "final_routed_mse" [R]}} as numpy. timings, when given, gains the seconds
    spent in each of PHASES (wall time, results on the host), "simulated" (interactions) and
    "engine". checkpoint: a folder where the loop's state is saved after a step once
    checkpoint_s seconds have passed since the last save (0: every step), and from which a
    rerun of the same variant resumes. scan_steps, sim_chunk: the compiled loop's steps per
    scan (the largest divisor of the step count up to it; a checkpoint can follow each scan)
    and rollouts per simulator call of one object type (`live_scan.make_step`; None: a third
    of a step's kept candidates): the same computation in other batches, which XLA may round
    differently (docs/multi_host.md), so a run is reproduced bit for bit with the same
    values. progress, when given, is called after each scan (compiled loop) or step (host
    loop) with what the loop has done so far in this call (`_progress`): a run the time
    limit stops still tells its rate."""
    from experiments import pipeline
    from latent.cae import downsample, encode

    _check(variant, cfg)
    resolve_loop(cfg)
    ex = variant.explore
    methods, n_runs, k, steps = list(variant.methods), variant.n_runs, ex.k, ex.steps
    pool = sweep.pool()
    configs = world_configs(sweep)
    engine = dataset_mod.resolve_engine(cfg.engine)
    if log:
        log(f"live: up to {len(variant.methods) * variant.n_runs * ex.steps * ex.k:,} "
            f"interactions to simulate with the {engine} engine, {resolve_loop(cfg)} loop")
    # numpy scalers: new rows of any count scale without a compile per shape
    scalers = [jax.tree.map(np.asarray, jax.jit(fit_scaler)(x))
               for x in (pool.codes, pool.actions, pool.outcomes)]
    state_cae = cae_state(sweep)
    image_size = sweep.preset.cae_image_size
    began = time.perf_counter()
    code_table = (object_code_table(configs, state_cae, image_size, cfg.object_levels)
                  if cfg.object_levels else None)
    code_table_s = time.perf_counter() - began
    tests = sweep.tests(n_runs)
    run_keys = pipeline.RunKeys(sweep.preset.seed)
    fits, labels = {}, {}
    for m in methods:
        labels[m], fits[m] = sweep.region_fit(variant.regions, m, n_runs)
    inputs_pool, targets_pool = pipeline.model_io(ex, *pool.scaled)
    inputs_pool, targets_pool = np.asarray(inputs_pool), np.asarray(targets_pool)
    n, in_dim, out_dim = len(pool.rows), inputs_pool.shape[1], targets_pool.shape[1]
    n_ext, batch = n + steps * k, len(methods) * n_runs
    # every run's own pool copy, its live rows appended at n + t * k + j (region -1 until filed)
    inputs = np.zeros((batch, n_ext, in_dim), np.float32)
    targets = np.zeros((batch, n_ext, out_dim), np.float32)
    inputs[:, :n], targets[:, :n] = inputs_pool, targets_pool
    region = np.full((batch, n_ext), -1, np.int32)
    region[:, :n] = np.concatenate([labels[m] for m in methods])
    test = np.zeros((batch, n_ext), bool)
    test[:, :n] = np.tile(tests, (len(methods), 1))
    keys = jnp.concatenate([run_keys.keys(f"{stream}/{m}", np.arange(n_runs)) for m in methods])
    # host arrays are put on the device, never through jnp.asarray: that compiles per shape
    # padded to the most test rows of a run, which does not depend on the labels (as in
    # `pipeline.explore_parts`): one program whatever the dataset's last bits
    test_rows = jax.device_put(evaluation_rows(test[:, :n], regions=region[:, :n],
                                               n_regions=ex.n_regions,
                                               width=evaluation_width(test[:, :n])))
    available = jax.device_put(np.stack([np.bincount(r[:n], minlength=ex.n_regions) > 0
                                         for r in region]))
    programs = host_programs(ex, in_dim, out_dim, min(cfg.neighbours, n))
    x_d, y_d, reg_d, t_d = jax.device_put((inputs, targets, region, test))
    state = programs.init(keys, x_d, y_d, reg_d, t_d, test_rows)
    initial = np.asarray(programs.initial_mse(state, reg_d, t_d))
    explorable = jax.device_put(~test[:, :n])
    labels_pool = jax.device_put(region[:, :n])
    method_of = np.repeat(np.arange(len(methods)), n_runs)
    run_of = np.tile(np.arange(n_runs), len(methods))
    out = {f: np.zeros((batch, steps), np.float32 if f == "mse" else np.int32)
           for f in LIVE_FIELDS}
    simulated = np.zeros(batch, np.int64)
    clock = dict.fromkeys(PHASES, 0.0)
    tick = [time.perf_counter()]

    def lap(phase):
        now = time.perf_counter()
        clock[phase] += now - tick[0]
        tick[0] = now

    def report(done: int) -> None:
        if progress is not None:
            progress(_progress(clock, engine, loop, cfg, done, steps, done - first,
                               int(simulated.sum()) - simulated_first, code_table_s))

    def loop_state():
        """What a resumed loop needs; of x, y and reg only the rows the loop appends (the
        pool's part never changes)."""
        return {"state": _to_saved(state), "x": x_d[:, n:], "y": y_d[:, n:], "reg": reg_d[:, n:],
                "out": out, "simulated": simulated}

    first, saved_at = 0, time.perf_counter()
    if checkpoint and os.path.isdir(checkpoint):
        saved, meta = checkpoint_mod.restore(checkpoint, target=loop_state())
        if meta.get("batch") != batch or meta.get("steps") != steps:
            raise ValueError(f"{checkpoint}: a live checkpoint of another run batch "
                             f"({meta}); delete it to start again")
        state = _from_saved(saved["state"], state)
        x_d, y_d = x_d.at[:, n:].set(saved["x"]), y_d.at[:, n:].set(saved["y"])
        reg_d = reg_d.at[:, n:].set(saved["reg"])
        out = {f: np.array(saved["out"][f]) for f in LIVE_FIELDS}
        simulated, first = np.array(saved["simulated"]), int(meta["t"])
        if log:
            log(f"live: resumed after step {first}/{steps} from {checkpoint}")
    loop = resolve_loop(cfg)
    simulated_first = int(simulated.sum())  # what a resumed run had simulated before
    if loop == "scan":
        from experiments import live_scan

        length = live_scan.scan_length(steps - first, scan_steps)
        spec = live_scan.ScanSpec(
            configs=configs, live=cfg, explore=ex, methods=tuple(methods), n_runs=n_runs,
            regions=variant.regions, image_size=image_size, n_pool=n, in_dim=in_dim,
            out_dim=out_dim, seed=sweep.preset.seed,
            sim_chunk=sim_chunk or live_scan.default_sim_chunk(batch * k), length=length,
            # on object levels a block only looks codes up and routes: no CAE activations
            encode_at_once=(live_scan.PROPOSALS_AT_ONCE if cfg.object_levels else
                            live_scan.candidates_at_once(sweep.preset.cae,
                                                         cfg.objects_per_round)))
        consts = live_scan.ScanConsts(
            available=available, labels_pool=labels_pool, explorable=explorable, test=t_d,
            test_rows=test_rows, run_id=jax.device_put(run_of.astype(np.int32)),
            method_id=jax.device_put(method_of.astype(np.int32)),
            inputs_pool=jax.device_put(inputs_pool), scalers=jax.device_put(tuple(scalers)),
            cae=state_cae,
            fits={m: (fits[m].embedding, fits[m].clusters) for m in methods
                  if region_mod.METHODS[m].features is not None},
            code_table=None if code_table is None else jax.device_put(code_table))
        carry = (state, x_d, y_d, reg_d, jax.device_put(simulated.astype(np.int32)))
        scan, clock["scan_compile"] = live_scan.compiled_scan(spec, carry, jnp.int32(first),
                                                              consts)
        memory = live_scan.memory_bytes(scan)
        if log and memory:
            log(f"live: the compiled scan reserves {memory['temp'] / 2**30:.2f} GiB of "
                f"temporaries ({memory['argument'] / 2**30:.2f} GiB of arguments)")
        start = time.perf_counter()
        for t in range(first, steps, length):
            carry, records = scan(carry, jnp.int32(t), consts)
            for f, v in live_scan.as_numpy(records).items():
                out[f][:, t:t + length] = v
            state, x_d, y_d, reg_d, sim_d = carry
            simulated = np.asarray(sim_d, np.int64)
            done = t + length
            clock["scan_run"] = time.perf_counter() - start
            report(done)
            if log:
                log(f"live: step {done}/{steps}, mean MSE {out['mse'][:, done - 1].mean():.5f}"
                    + _pace(time.perf_counter() - start, done - first, steps - first))
            if checkpoint and done < steps and time.perf_counter() - saved_at >= checkpoint_s:
                checkpoint_mod.save(checkpoint, loop_state(),
                                    {"t": done, "batch": batch, "steps": steps}, overwrite=True)
                saved_at = time.perf_counter()
        clock["scan_run"] = time.perf_counter() - start
    else:
        choose, learn, route = programs.choose, programs.learn, programs.route
        pool_d = jax.device_put(inputs_pool)
        start = time.perf_counter()
        for t in range(first, steps):
            tick[0] = time.perf_counter()
            r, kk = choose(state, available)
            r = np.asarray(r)
            lap("choose")
            kept = [[] for _ in range(batch)]
            rounds = np.zeros(batch, np.int32)
            for rnd in range(cfg.rounds):
                short = [b for b in range(batch) if len(kept[b]) < k]
                if not short:
                    break
                # only the runs still short of kappa propose (each from its own seed), render and
                # encode (in batches padded to a few lengths); routing runs for the whole batch
                # (one shape), the other runs' rows unused
                props = [cand_mod.share_objects(cand_mod.propose(np.random.default_rng(
                    [sweep.preset.seed, int(method_of[b]), int(run_of[b]), t, rnd]),
                    cfg.proposals, configs, cfg.object_levels), cfg.objects) for b in short]
                flat = cand_mod.Candidates(*(np.concatenate(a) for a in zip(*props, strict=True)))
                if code_table is not None:  # every object on a level: its code looked up
                    codes = code_table[flat.object_type, cand_mod.object_level(
                        flat.object_type, flat.value, configs.scene.objects, cfg.object_levels)]
                else:
                    # a run's first `objects` candidates hold its objects (share_objects)
                    objects = cfg.objects_per_round
                    firsts = cand_mod.Candidates(*(np.concatenate([a[:objects] for a in arrays])
                                                   for arrays in zip(*props, strict=True)))
                    codes = np.asarray(encode(state_cae, downsample(
                        cand_mod.render(configs, firsts), image_size)), np.float32)
                    codes = codes.reshape(len(short), objects, -1)[
                        :, cand_mod.object_owner(cfg.proposals, objects)].reshape(
                            len(flat.r_path), -1)
                acts = flat.action().astype(np.float32)
                lap("propose_render_encode")
                x = np.zeros((batch, cfg.proposals, in_dim), np.float32)
                x[short] = np.concatenate([apply_scaler(scalers[0], codes),
                                           apply_scaler(scalers[1], acts)],
                                          axis=1).reshape(len(short), cfg.proposals, in_dim)
                routed = np.asarray(route(pool_d, labels_pool, explorable, jax.device_put(x)))
                lap("route")
                for q, b in enumerate(short):
                    rounds[b] = rnd + 1
                    for j in np.flatnonzero(routed[b] == r[b])[: k - len(kept[b])]:
                        i = q * cfg.proposals + j
                        kept[b].append((flat.take(i), codes[i], acts[i]))
            # simulate every run's kept candidates in one batch
            owners = np.array([b for b in range(batch) for _ in kept[b]], np.int64)
            x_new = np.zeros((batch, k, in_dim), np.float32)
            y_new = np.zeros((batch, k, out_dim), np.float32)
            filed = np.zeros((batch, k), np.int32)
            valid = np.zeros((batch, k), bool)
            if len(owners):
                sims = cand_mod.Candidates(*(np.stack(a) for a in zip(
                    *[c for b in range(batch) for c, _, _ in kept[b]], strict=True)))
                outcome, _, ok = cand_mod.simulate(configs, sims, engine)
                lap("simulate")
                # every run's kept rows in its k slots (the rest zeros, left invalid)
                slot = np.concatenate([np.arange(len(kept[b])) for b in range(batch)]).astype(int)
                codes_kept = np.stack([c for b in range(batch) for _, c, _ in kept[b]])
                acts_kept = np.stack([a for b in range(batch) for _, _, a in kept[b]])
                outcome = np.nan_to_num(outcome)
                codes_k = np.zeros((batch, k, codes_kept.shape[1]), np.float32)
                acts_k = np.zeros((batch, k, acts_kept.shape[1]), np.float32)
                outs_k = np.zeros((batch, k, outcome.shape[1]), np.float32)
                codes_k[owners, slot], acts_k[owners, slot] = codes_kept, acts_kept
                outs_k[owners, slot] = outcome
                valid[owners, slot] = ok
                x_new[owners, slot] = np.concatenate([apply_scaler(scalers[0], codes_kept),
                                                      apply_scaler(scalers[1], acts_kept)], axis=1)
                y_new[owners, slot] = np.asarray(apply_scaler(scalers[2], outcome))
                for i, m in enumerate(methods):
                    sl = slice(i * n_runs, (i + 1) * n_runs)
                    if region_mod.METHODS[m].features is None:  # RandomIM: a uniform label
                        for run in range(n_runs):
                            b = i * n_runs + run
                            filed[b, :len(kept[b])] = np.random.default_rng(
                                [sweep.preset.seed, 7, run, t]).integers(0, ex.n_regions,
                                                                         len(kept[b]))
                    else:  # all of a method's runs at once, each through its own fit
                        filed[sl] = region_mod.apply_regions_batch(fits[m], codes_k[sl], acts_k[sl],
                                                                   outs_k[sl], variant.regions)
            simulated += np.array([len(c) for c in kept])
            lap("file")
            # valid rows first, as Explorer.learn expects
            order = np.argsort(~valid, axis=1, kind="stable")
            take = lambda a: np.take_along_axis(a, order if a.ndim == 2 else order[..., None],  # noqa
                                                axis=1)
            x_new, y_new, filed, valid = take(x_new), take(y_new), take(filed), take(valid)
            rows = n + t * k + np.arange(k, dtype=np.int32)[None].repeat(batch, 0)
            state, rec, x_d, y_d, reg_d = learn(
                state, jnp.asarray(r, jnp.int32), kk, *jax.device_put((rows, valid)), x_d, y_d,
                reg_d, t_d, test_rows, *jax.device_put((x_new, y_new, filed)))
            out["mse"][:, t] = np.asarray(rec.mse)
            lap("learn")
            out["region"][:, t] = r
            out["n_used"][:, t] = np.asarray(rec.n_used)
            out["kept"][:, t] = [len(c) for c in kept]
            out["rounds"][:, t] = rounds
            out["filed_as_routed"][:, t] = ((filed == r[:, None]) & valid).sum(axis=1)
            out["simulated"][:, t] = simulated
            report(t + 1)
            if log and (t == first or (t + 1) % max(steps // 4, 1) == 0):
                log(f"live: step {t + 1}/{steps}, mean MSE {out['mse'][:, t].mean():.5f}"
                    + _pace(time.perf_counter() - start, t + 1 - first, steps - first))
            if checkpoint and t + 1 < steps and time.perf_counter() - saved_at >= checkpoint_s:
                checkpoint_mod.save(checkpoint, loop_state(),
                                    {"t": t + 1, "batch": batch, "steps": steps}, overwrite=True)
                saved_at = time.perf_counter()
    if timings is not None:
        for phase, seconds in clock.items():
            timings[phase] = timings.get(phase, 0.0) + seconds
        # this call's interactions, as its clock's: a resumed run's earlier ones are not timed
        timings["simulated"] = (timings.get("simulated", 0) + int(simulated.sum())
                                - simulated_first)
        timings["engine"], timings["loop"] = engine, loop
        timings["objects"] = cfg.objects_per_round
        # the object levels' codes, made before the loop (not in its phases)
        timings["object_levels"] = cfg.object_levels
        timings["code_table_s"] = timings.get("code_table_s", 0.0) + code_table_s
        if loop == "scan" and memory:  # the largest scan of the sweep's live variants
            timings["scan_memory_bytes"] = {
                f: max(v, (timings.get("scan_memory_bytes") or {}).get(f, 0))
                for f, v in memory.items()}
    routed_mse = _routed_mse(programs, state, inputs_pool, targets_pool, region[:, :n],
                             test[:, :n], cfg, routed_runs_per_pass(ex.n_regions, n, ex.hidden))
    res = {}
    for i, m in enumerate(methods):
        sl = slice(i * n_runs, (i + 1) * n_runs)
        res[m] = {f: out[f][sl] for f in LIVE_FIELDS}
        res[m]["initial_mse"] = initial[sl]
        res[m]["final_routed_mse"] = routed_mse[sl]
    return res


def _progress(clock: dict, engine: str, loop: str, cfg: LiveConfig, done: int, steps: int,
              timed: int, simulated: int, code_table_s: float) -> dict:
    """A live loop's record so far: its phases' seconds (`clock`: PHASES on the host loop,
    scan_compile and scan_run on the compiled one), the objects a run renders and encodes per
    proposal round, the object levels and the seconds their codes took before the loop,
    steps_done of steps, and the steps and interactions simulated in this call (steps_timed,
    simulated: a resumed run's earlier ones are not in the clock)."""
    return {**clock, "engine": engine, "loop": loop, "objects": cfg.objects_per_round,
            "object_levels": cfg.object_levels, "code_table_s": code_table_s,
            "steps_done": done, "steps": steps, "steps_timed": timed, "simulated": simulated}


def _pace(elapsed: float, done: int, steps: int) -> str:
    """", 2.1 s a step, about 14 min left" (the first step's compiles count in the pace)."""
    per = elapsed / done
    pace = f", {per:.2g} s a step" if per < 100 else f", {per:.0f} s a step"
    if done >= steps:
        return pace
    left = per * (steps - done)
    when = f"{left:.0f} s" if left < 120 else (f"{left / 60:.0f} min" if left < 7200
                                               else f"{left / 3600:.1f} h")
    return f"{pace}, about {when} left"


class HostPrograms(NamedTuple):
    """The host loop's compiled programs, each vmapped over a batch of runs."""

    init: Callable  # (keys, x, y, reg, test, test_rows) -> explorer state
    initial_mse: Callable  # (state, reg, test) -> weighted MSE [B]
    choose: Callable  # (state, available) -> (region [B], key)
    learn: Callable  # make_learn_new_rows' arguments -> (state, record, x, y, reg)
    route: Callable  # (pool inputs [N, D], labels, train, points) -> region [B, Q]
    # (params, routed labels, tests, x, y, runs_per_pass) -> weighted MSE [B]
    routed_mse: Callable


@functools.lru_cache(maxsize=8)
def host_programs(ex, in_dim: int, out_dim: int, neighbours: int) -> HostPrograms:
    """The host loop's programs for one exploration config and shape, built once a process:
    a rerun (a resumed run, another sweep of the same preset) finds them compiled. The pool's
    inputs are arguments, not constants, so one compiled routing serves any pool of a size."""
    explorer = make_explorer(ex, in_dim, out_dim)

    def init_one(key, x, y, reg, t, rows):
        return explorer.init(key, x, y, reg, t, evaluation=eval_set(x, y, reg, t, rows))

    def initial_one(s, reg, t):
        return weighted_mse(s.test_sse, region_test_counts(reg, t, ex.n_regions), out_dim)

    def route_one(pool, lab, train, pts):
        return route_points(pool, lab, train, pts, neighbours, ex.n_regions)

    def routed_one(params, lab, t, x, y):
        # every region's model on every row: [K, N, out]
        err = jnp.sum(jnp.square(jax.vmap(lambda p: explorer.predict(p, x))(params) - y[None]),
                      axis=-1)
        own = jnp.take_along_axis(err, lab[None], axis=0)[0]
        return jnp.sum(jnp.where(t, own, 0.0)) / (jnp.maximum(jnp.sum(t), 1) * out_dim)

    return HostPrograms(
        init=jax.jit(jax.vmap(init_one)), initial_mse=jax.jit(jax.vmap(initial_one)),
        choose=jax.jit(jax.vmap(explorer.choose)),
        learn=jax.jit(jax.vmap(make_learn_new_rows(explorer, ex.n_regions))),
        route=jax.jit(jax.vmap(route_one, in_axes=(None, 0, 0, 0))),
        routed_mse=jax.jit(
            lambda params, lab, t, x, y, runs_per_pass: jax.lax.map(
                lambda a: routed_one(*a, x, y), (params, lab, t), batch_size=runs_per_pass),
            static_argnames="runs_per_pass"))


# the routed evaluation's [runs, regions, pool rows, hidden] activations per pass: at the
# paper's size (200 runs x 5 regions x 46,656 rows x 512) one pass over all runs would be 89 GiB
ROUTED_PASS_BYTES = 2 << 30


def routed_runs_per_pass(n_regions: int, n_rows: int, hidden: int) -> int:
    """Runs the routed evaluation scores at once, so that its hidden activations stay within
    ROUTED_PASS_BYTES (at least one run)."""
    return max(1, ROUTED_PASS_BYTES // (n_regions * n_rows * hidden * 4))


def _routed_mse(programs: HostPrograms, state, inputs, targets, labels, tests, cfg: LiveConfig,
                runs_per_pass: int):
    """Each run's final weighted MSE with every test row scored by the model of the region its
    inputs route to (latent.routing's "jax" engine, cfg.neighbours, on the raw inputs as the
    candidates are routed: `route_points`)."""
    from latent.routing import RoutingConfig

    routed = route_tests_jax(labels, tests, inputs,
                             RoutingConfig(cfg.neighbours, levels=0, engine="jax"))
    return np.asarray(programs.routed_mse(state.params,
                                          *jax.device_put((routed, tests, inputs, targets)),
                                          runs_per_pass=runs_per_pass))
