"""Simulation throughput: MJX (jit + vmap) against C MuJoCo on every core of the same machine.

Prints a table and writes JSON. Compile time is reported apart from steady-state time.

  python benchmarks/sim_throughput.py --out results/bench/sim.json
      [--physics v1 v3]      physics variants to measure (default: the default variant)
      [--set KEY=VALUE]      a simulation config field, e.g. scene.gripper.finger_shape=capsule
      [--dataset-out PATH]   generate the paper dataset with MJX and report its stage times
      [--batches 4096 16384] MJX rollouts of random interactions at these batch sizes
      [--contacts both]      MJX with each contact point once (unique, the engine's default),
                             with MJX's own repeated contacts (repeats), or both side by side
      [--hessian both]       MJX with the elliptic cones' Newton Hessian by blocks (blocks,
                             the engine's default, mjx_sim.mjx_solver), MJX's dense assembly
                             (mjx), or both side by side
      [--chain-depth]        MJX kinematics time for hinge chains of depth 1-8
      [--no-depth-rate]      skip the depth-image throughput at the end
The C engine runs on every core of the same machine (threads), same scene, same steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import add_precision_arg, apply_precision, write_json  # noqa: E402

from experiments import overrides  # noqa: E402
from mjx_sim import c_engine as c_engine_mod  # noqa: E402
from mjx_sim import camera, dataset, physics, rollout, scene, xla_flags  # noqa: E402

mjx = rollout.mjx  # imported there with its optional-backend notice silenced
# --contacts: the MJX engine's contact handling (mjx_sim.mjx_contacts) measured
CONTACTS = {"unique": ("unique",), "repeats": ("repeats",), "both": ("unique", "repeats")}
# --hessian: the elliptic cones' Newton Hessian (mjx_sim.mjx_solver) measured
HESSIANS = {"blocks": ("blocks",), "mjx": ("mjx",), "both": ("mjx", "blocks")}


def timed(fn, *args, repeats=2):
    """(first-call seconds incl. compile, best steady-state seconds, output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def make_plans(configs, object_type, n, seed=0):
    """A random batch of interactions of one object type (all gripper states mixed)."""
    rng = np.random.default_rng(seed)
    values = scene.object_size_values(configs.scene.objects, object_type, 12)
    models = dataset.object_models(configs, object_type, values)
    vi = rng.integers(0, len(values), n)
    planner = rollout.row_planner(configs.scene, configs.action)
    noise = np.c_[rng.normal(0, 0.005, (n, 2)), np.zeros(n)]
    plan = rollout.plan_batch(planner, configs.scene.objects, object_type, values, vi, noise,
                              rng.uniform(*configs.action.r_path_range, n),
                              rng.uniform(0, 2 * np.pi, n), rng.integers(0, 3, n))
    return models, jax.block_until_ready(plan)


def chain_depth_sweep(batch=4096, depths=range(1, 9)):
    rows = []
    for depth in depths:
        body = ""
        for _ in range(depth):
            body = f'<body pos="0 0 0.1"><joint axis="0 1 0"/><geom size="0.02 0.05" type="capsule"/>{body}</body>'  # noqa: E501
        m = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{body}</worldbody></mujoco>")
        mx = mjx.put_model(m)
        qpos = jnp.asarray(np.random.default_rng(0).normal(size=(batch, m.nq)), jnp.float32)
        fn = jax.jit(jax.vmap(lambda q, mx=mx: mjx.kinematics(mx, mjx.make_data(mx).replace(
            qpos=q)).xpos))
        first, best, _ = timed(fn, qpos, repeats=5)
        rows.append({"depth": depth, "batch": batch, "compile_s": first - best,
                     "kinematics_ms": best * 1e3})
        print(f"  chain depth {depth}: {best * 1e3:8.3f} ms per batched kinematics "
              f"(compile {first - best:.1f} s)")
    return rows


def main(argv=None):
    xla_flags.set_cpu_flags()  # MJX on a CPU: before jax's first computation
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench/sim.json")
    parser.add_argument("--batches", type=int, nargs="*", default=[])
    parser.add_argument("--dataset-out", default=None)
    parser.add_argument("--dataset-preset", choices=sorted(dataset.PRESETS), default="paper")
    parser.add_argument("--types", nargs="+", default=list(scene.OBJECT_TYPES))
    parser.add_argument("--c-interactions", type=int, default=512)
    parser.add_argument("--chain-depth", action="store_true")
    parser.add_argument("--no-depth-rate", dest="depth_rate", action="store_false")
    parser.add_argument("--contacts", choices=sorted(CONTACTS), default="unique",
                        help="MJX with each contact point once (the engine's default), with "
                             "MJX's own repeated contacts, or both side by side")
    parser.add_argument("--hessian", choices=sorted(HESSIANS), default="blocks",
                        help="MJX's elliptic-cone Newton Hessian: by blocks (the engine's "
                             "default), MJX's dense assembly, or both side by side")
    parser.add_argument("--physics", nargs="+", default=[physics.DEFAULT],
                        choices=list(physics.VARIANTS))
    parser.add_argument("--set", dest="assignments", action="append", default=[],
                        metavar="KEY=VALUE", help="a scene/action/rollout/camera field")
    add_precision_arg(parser)
    args = parser.parse_args(argv)
    precision = apply_precision(args)
    try:
        variants = {}
        for name in args.physics:
            base = dataset.StageConfigs.for_dataset(dataset.DatasetConfig(physics=name))
            variants[name + ("+custom" if args.assignments else "")] = \
                overrides.set_fields(base, args.assignments)
    except overrides.OverrideError as e:
        parser.error(str(e))

    device = jax.devices()[0]
    report = {"device": device.device_kind, "matmul_precision": precision,
              "platform": device.platform, "cpu_count": os.cpu_count(),
              "host": platform.node(), "overrides": args.assignments, "rows": [],
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "steps_per_interaction": {}}
    print(f"device {device.device_kind}, {os.cpu_count()} CPU cores")
    if args.chain_depth:
        report["chain_depth"] = chain_depth_sweep()
    for name, configs in variants.items():
        print(f"physics {name}")
        steps, ds = measure(args, configs, name, report["rows"],
                            save=lambda: write_json(report, args.out))
        report["steps_per_interaction"][name] = steps
        if ds is not None:
            report.setdefault("dataset", {})[name] = ds
        write_json(report, args.out)  # after each variant: a later one may not finish
    if args.depth_rate:
        report["depth_images_per_s"] = depth_rate(next(iter(variants.values())))
    write_json(report, args.out)


def measure(args, configs, name, rows, save=lambda: None):
    """Append the rows of one physics variant's measurements to `rows` (calling save() after
    each MJX row: a killed run keeps what it measured); returns its number of physics steps
    per interaction (without the rest-checked early stop) and its dataset's stage times (None
    without --dataset-out)."""
    steps = configs.action.n_ticks * int(round(configs.action.control_dt
                                               / configs.scene.timestep))
    report = {"rows": rows}  # rows shared across variants
    for object_type in args.types:
        models_c, plan_c = make_plans(configs, object_type, args.c_interactions)
        # threads and worker processes side by side (the GIL caps the threads); the process
        # pool is started before the clock
        for workers in ("threads", "processes"):
            c_engine = rollout.make_c_engine(models_c, configs.scene, configs.action,
                                             rollout_cfg=configs.rollout,
                                             processes=workers == "processes")
            if workers == "processes":
                c_engine(jax.tree.map(lambda a: a[:c_engine_mod.PROCESS_MIN_ROWS], plan_c))
            t0 = time.perf_counter()
            c_engine(plan_c)
            c_s = time.perf_counter() - t0
            c_engine.close()
            c_rate = args.c_interactions / c_s
            row = {"physics": name, "object": object_type, "engine": "c",
                   "threads": os.cpu_count(), "workers": workers,
                   "batch": args.c_interactions, "run_s": c_s, "interactions_per_s": c_rate,
                   "env_steps_per_s": c_rate * steps}
            report["rows"].append(row)
            print(f"  {object_type:8s} C x{os.cpu_count():3d} {workers:9s} batch "
                  f"{args.c_interactions:6d}: {c_rate:10.0f} int/s "
                  f"{c_rate * steps / 1e6:7.3f} M steps/s")
        for batch in args.batches:
            models, plan = make_plans(configs, object_type, batch)
            for contacts, hessian in itertools.product(CONTACTS[args.contacts],
                                                       HESSIANS[args.hessian]):
                t0 = time.perf_counter()
                engine = rollout.make_mjx_engine(models, configs.scene, configs.action,
                                                 rollout_cfg=configs.rollout,
                                                 unique_contacts=contacts == "unique",
                                                 block_hessian=hessian == "blocks")
                build = time.perf_counter() - t0
                first, best, _ = timed(engine, plan, repeats=1)
                rate = batch / best
                row = {"physics": name, "object": object_type, "engine": "mjx",
                       "contacts": contacts, "hessian": hessian, "batch": batch,
                       "build_s": build, "compile_s": first - best, "run_s": best,
                       "interactions_per_s": rate, "env_steps_per_s": rate * steps,
                       "speedup_vs_c": rate / c_rate}
                report["rows"].append(row)
                save()
                print(f"  {object_type:8s} MJX {contacts:7s} {hessian:6s} batch {batch:6d}: "
                      f"{rate:10.0f} int/s {rate * steps / 1e6:7.3f} M steps/s  compile "
                      f"{first - best:5.1f} s  x{rate / c_rate:.2f} vs C")

    c_rates = {}  # the faster of threads and processes
    for r in rows:
        if r["engine"] == "c" and r["physics"] == name:
            c_rates[r["object"]] = max(c_rates.get(r["object"], 0.0), r["interactions_per_s"])
    if args.dataset_out:
        grid = dataclasses.replace(dataset.PRESETS[args.dataset_preset], engine="mjx",
                                   physics=configs.dataset.physics)
        cfg = dataclasses.replace(configs, dataset=grid)
        out = (args.dataset_out if len(args.physics) == 1
               else args.dataset_out.replace(".npz", f"_{name}.npz"))
        t0 = time.perf_counter()
        data = dataset.generate(cfg, progress=False)
        wall = time.perf_counter() - t0
        dataset.save(data, out)
        meta = data.metadata
        timings = meta["timings_s"]
        for object_type, sim_s in meta["simulate_s_by_type"].items():
            n = int((data.object_type == scene.OBJECT_TYPES.index(object_type)).sum())
            rate = n / sim_s
            report["rows"].append({"physics": name, "object": object_type, "engine": "mjx",
                                   "dataset": True, "batch": n,
                                   "run_s": sim_s, "interactions_per_s": rate,
                                   "env_steps_per_s": rate * steps,
                                   "speedup_vs_c": rate / c_rates.get(object_type, np.nan)})
            ratio = rate / c_rates.get(object_type, np.nan)
            print(f"  {object_type:8s} MJX dataset     batch {n:6d}: {rate:10.0f} int/s "
                  f"{rate * steps / 1e6:7.3f} M steps/s  x{ratio:.2f} vs C")
        steady = timings["plan"] + timings["simulate"] + timings["render"]
        c_total = sum(int((data.object_type == scene.OBJECT_TYPES.index(t)).sum()) / r
                      for t, r in c_rates.items())
        report["dataset"] = {"n": len(data), "wall_s": wall, "timings_s": timings,
                             "steady_state_s": steady, "c_engine_estimate_s": c_total,
                             "speedup_vs_c": c_total / timings["simulate"],
                             "invalid": int((~data.valid).sum()),
                             "lifted_fraction": float(data.lifted.mean())}
        print(f"  paper dataset ({len(data)}): steady state {steady:.1f} s (plan "
              f"{timings['plan']:.1f}, simulate {timings['simulate']:.1f}, render "
              f"{timings['render']:.1f}), compile {timings['compile']:.1f} s, wall {wall:.1f} s;"
              f" C on {os.cpu_count()} cores would take {c_total:.1f} s")
    return steps, report.get("dataset")


def depth_rate(configs) -> float:
    # Depth rendering throughput (the dataset needs one image per distinct object only).
    m = dataset.object_models(configs, "cup", np.zeros(1))[0]
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    render = jax.jit(jax.vmap(camera.make_depth_renderer(m, configs.camera), in_axes=(0, 0, None)))
    n_img = 4096
    xpos = jnp.broadcast_to(jnp.asarray(d.geom_xpos, jnp.float32), (n_img, m.ngeom, 3))
    xmat = jnp.broadcast_to(jnp.asarray(d.geom_xmat, jnp.float32), (n_img, m.ngeom, 9))
    first, best, _ = timed(render, xpos, xmat, jnp.asarray(m.geom_size, jnp.float32))
    print(f"  depth 128x128: {n_img / best:10.0f} images/s (compile {first - best:.1f} s)")
    return n_img / best


if __name__ == "__main__":
    main()
