"""Where an MJX physics step's time goes, on states of real interactions: MJX's Newton solver
iterations (float32) against C MuJoCo's (float64) on the same states, and the step's time with
its full solver, with fewer iterations, with a line search that stops with the batch, and of
kinematics + collision alone.

  python benchmarks/experimental/solver_profile.py --out results/bench/solver_profile.json
      [--type cup] [--interactions 24] [--every 3]
      [--batches 216 1072 4096]  instead of the solver variants, one step at each batch size
                                 (states drawn from the recorded ones), kinematics + collision
                                 apart
      [--trace DIR]  with --batches: a profiler trace of each batch's step (perfetto JSON)
      [--hessian both|mjx|blocks]  with --batches: the step with MJX's dense assembly of the
                                 elliptic cones' Newton Hessian and with the blocks of
                                 `mjx_sim.mjx_solver`, side by side on the same states

The states come from C MuJoCo running `--interactions` random interactions of the object type
under the default physics (every `--every`-th physics step of the first 180 control ticks:
reach, grasp or push, lift). MJX then takes one step from each state, all of them as one
vmapped batch, which runs its solver loop until the batch's slowest state has converged, as
the dataset's engine does every step. MJX keeps no iteration count, so the solver is traced
with one that records it (the same computation otherwise).
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time

_BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(_BENCH), _BENCH]  # the repository and bench_report

from mjx_sim import xla_flags  # noqa: E402

xla_flags.set_cpu_flags()

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import write_json  # noqa: E402

from mjx_sim import dataset, mjx_solver, physics, rollout, scene  # noqa: E402
from mjx_sim.recorded_states import c_states  # noqa: E402

mjx = rollout.mjx


# the Hessian assemblies a run times (mjx_sim.mjx_solver)
HESSIANS = {"mjx": ("mjx",), "blocks": ("blocks",), "both": ("mjx", "blocks")}


def counting_solver():
    """Make MJX's solver store its iteration count in Data (`_impl.solver_niter`)."""
    from mujoco.mjx._src import solver

    src = inspect.getsource(solver.solve).replace(
        "'_impl.efc_force': ctx.efc_force,",
        "'_impl.efc_force': ctx.efc_force, '_impl.solver_niter': ctx.solver_niter,")
    # defined in the module's own namespace, so that what it calls is looked up there
    # (mjx_solver.block_cone_hessian swaps one of those functions while tracing)
    exec(src, solver.__dict__)  # noqa: S102 (MJX's own function, one line added)


def best_of(f, *args, repeats=3):
    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def top_ops(trace_dir: str, n: int = 20) -> list[dict]:
    """The n ops with the most time in a perfetto trace under trace_dir: the device's kernels
    where the trace has a device (a GPU), else the host's XLA ops; each {name, ms, count}."""
    import collections
    import glob
    import gzip
    import json

    path = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not path:
        return []
    with gzip.open(path[0]) as f:
        events = json.load(f)
    events = events["traceEvents"] if isinstance(events, dict) else events
    thread = {(e["pid"], e.get("tid")): e["args"]["name"] for e in events
              if e.get("ph") == "M" and e.get("name") == "thread_name"}
    process = {e["pid"]: e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
    on_device = [e for e in events if e.get("ph") == "X"
                 and "/device:" in process.get(e["pid"], "")]
    # on a CPU: the XLA ops of the host's threads, without the executor's wrappers of them
    chosen = on_device or [e for e in events if e.get("ph") == "X" and "XLA" in thread.get(
        (e["pid"], e.get("tid")), "") and not e["name"].startswith(("$", "ThunkExecutor"))]
    total, count = collections.Counter(), collections.Counter()
    for e in chosen:
        total[e["name"]] += e.get("dur", 0.0)
        count[e["name"]] += 1
    return [{"name": k, "ms": v / 1e3, "count": count[k]} for k, v in total.most_common(n)]


def batch_sweep(batched, steps: dict, collide, mx, states, batches, seed,
                trace=None) -> list[dict]:
    """One vmapped step and kinematics + collision at each batch size, on states drawn with
    replacement from the recorded ones: how a step's time grows with its batch (a GPU's
    fixed cost per step against its cost per row). The iteration count is the batch's
    slowest state's, which every row of the batch pays."""
    rng = np.random.default_rng(seed)
    rows = []
    step_fns = {k: batched(f) for k, f in steps.items()}  # one jit each: shapes cached
    collide_fn = batched(collide)
    for n in batches:
        pick = rng.choice(len(states[0]), n, replace=n > len(states[0]))
        sub = tuple(a[pick] for a in states)
        collide_s = best_of(collide_fn, mx, *sub)
        for hessian, step_fn in step_fns.items():  # side by side on the same states
            niter = int(np.asarray(step_fn(mx, *sub)[0]).max())
            step_s = best_of(step_fn, mx, *sub)
            row = {"batch": n, "hessian": hessian, "step_s": step_s,
                   "kinematics_collision_s": collide_s, "batch_niter": niter,
                   "us_per_row": step_s / n * 1e6}
            print(f"  batch {n:6d}, {hessian:6s} Hessian: step {step_s * 1e3:8.2f} ms "
                  f"({step_s / n * 1e6:7.2f} us a row, {niter} iterations), kinematics + "
                  f"collision {collide_s * 1e3:8.2f} ms")
            if trace:  # compiled above: the trace holds the step's run alone
                where = os.path.join(trace, f"batch_{n}_{hessian}")
                with jax.profiler.trace(where, create_perfetto_trace=True):
                    jax.block_until_ready(step_fn(mx, *sub))
                row["top_ops"] = top_ops(where)
                for op in row["top_ops"][:8]:
                    print(f"    {op['ms']:9.3f} ms {op['count']:6d}x  {op['name'][:90]}")
            rows.append(row)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench/solver_profile.json")
    parser.add_argument("--type", default="cup", choices=scene.OBJECT_TYPES)
    parser.add_argument("--interactions", type=int, default=24)
    parser.add_argument("--every", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batches", type=int, nargs="*", default=[])
    parser.add_argument("--trace", default=None, metavar="DIR")
    parser.add_argument("--hessian", choices=sorted(HESSIANS), default="both",
                        help="the elliptic cones' Newton Hessian: MJX's dense assembly, the "
                             "project's by blocks (mjx_sim.mjx_solver, the engines' default), "
                             "or both side by side (with --batches; else the blocks)")
    args = parser.parse_args(argv)
    if args.interactions < 1 or args.every < 1 or any(b < 1 for b in args.batches):
        parser.error("--interactions, --every and --batches must be >= 1")
    counting_solver()
    cfg = dataset.StageConfigs()
    radius = None if args.type == "cup" else 0.05
    xml = (scene.scene_xml(cfg.scene, "cup") if radius is None
           else scene.scene_xml(cfg.scene, args.type, radius))
    m = mujoco.MjModel.from_xml_string(xml)
    (qpos, qvel, ctrl, act, warm), ticks, c_niter = c_states(
        m, cfg, args.type, args.interactions, args.every, np.random.default_rng(args.seed))
    mx = mjx.put_model(m)

    def fresh(mx, qpos, qvel, ctrl, act, warm):
        return mjx.make_data(mx).replace(qpos=qpos, qvel=qvel, ctrl=ctrl, act=act,
                                         qacc_warmstart=warm)

    def stepper(blocks: bool):
        def step(mx, *s):
            with mjx_solver.block_cone_hessian(blocks):
                d = mjx.step(mx, fresh(mx, *s))
            return d._impl.solver_niter, d.qacc
        return step

    steps = {k: stepper(k == "blocks") for k in HESSIANS[args.hessian]}
    step = steps[HESSIANS[args.hessian][-1]]

    def collide(mx, *s):
        d = mjx.kinematics(mx, fresh(mx, *s))
        return mjx.collision(mx, mjx.com_pos(mx, d))._impl.contact.dist

    batched = lambda f: jax.jit(jax.vmap(f, in_axes=(None, 0, 0, 0, 0, 0)))  # noqa: E731
    states = (qpos, qvel, ctrl, act, warm)
    niter = np.asarray(batched(step)(mx, *states)[0])
    lockstep = [int(niter[ticks == t].max()) for t in np.unique(ticks)]
    report = {"device": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform,
              "physics": physics.DEFAULT, "type": args.type, "states": int(len(niter)),
              "interactions": args.interactions, "iterations_allowed": int(m.opt.iterations),
              "ls_iterations": int(m.opt.ls_iterations),
              "c_niter": {"mean": float(c_niter.mean()), "max": int(c_niter.max())},
              "mjx_niter": {"mean": float(niter.mean()), "p50": float(np.median(niter)),
                            "p90": float(np.quantile(niter, 0.9)), "max": int(niter.max())},
              "lockstep_batch_max_mean": float(np.mean(lockstep)), "step_s": {}}
    if args.batches:
        report["batches"] = batch_sweep(batched, steps, collide, mx, states, args.batches,
                                        args.seed, args.trace)
        write_json(report, args.out)
        return
    for iterations in (int(m.opt.iterations), 6):
        mi = mx.replace(opt=mx.opt.replace(iterations=iterations))
        report["step_s"][f"iterations_{iterations}"] = best_of(batched(step), mi, *states)
    report["step_s"]["kinematics_collision"] = best_of(batched(collide), mx, *states)
    # the line search as a while loop that ends with the batch's slowest state (MJX runs a
    # fixed-length scan of no-ops after convergence: under vmap every row pays all of it)
    from mujoco.mjx._src import solver

    def while_loop(cond_fun, body_fun, init_val, max_iter):
        def cond(c):
            return cond_fun(c[0]) & (c[1] < max_iter)
        return jax.lax.while_loop(cond, lambda c: (body_fun(c[0]), c[1] + 1), (init_val, 0))[0]

    solver._while_loop_scan = while_loop
    report["step_s"]["line_search_while_loop"] = best_of(batched(step), mx, *states)
    print(f"{args.type}: {len(niter)} states from {args.interactions} interactions on "
          f"{report['device']}")
    print(f"  solver iterations: C (float64) mean {c_niter.mean():.2f} max {c_niter.max()}; "
          f"MJX (float32) mean {niter.mean():.2f} p90 {np.quantile(niter, 0.9):.0f} max "
          f"{niter.max()}; slowest of the {args.interactions} interactions in lockstep, "
          f"mean over steps {np.mean(lockstep):.2f}")
    for k, v in report["step_s"].items():
        print(f"  one step of the batch, {k}: {v * 1e3:.0f} ms")
    write_json(report, args.out)


if __name__ == "__main__":
    main()
