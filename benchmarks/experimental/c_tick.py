"""The C engine's Python per control tick: `c_engine.interaction` against the same control law
written plainly with numpy (`plain_interaction`: norms and maxima of arrays, the gripper-object
mask asked every tick) and against its physics alone (the same ticks of `mj_step`, nothing
else), on paper-grid interactions of each object type, CPU seconds of this process (one core).

  python benchmarks/experimental/c_tick.py --out results/bench/c_tick.json
      [--physics v3] [--interactions 64] [--reps 3]

Every rep times the three loops one after another on the same interactions; the medians over
reps are reported. The loop's Python holds the GIL, so it bounds how far threads scale.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import mujoco
import numpy as np


def plain_interaction(m, ctl, qpos0, targets, finger_open):
    """`mjx_sim.c_engine.interaction`'s control law written plainly; the engine's loop equals
    it bit for bit (tests/test_rollout.py)."""
    from mjx_sim import c_engine

    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.ctrl[:] = np.concatenate([qpos0[:6], [finger_open] * 2])
    mujoco.mj_forward(m, d)
    touched, vmax, contact_speed, still, finger = False, np.zeros(2), np.nan, 0, finger_open
    for i, target in enumerate(targets):
        if touched:
            finger = max(ctl.close, finger - ctl.step_close)
        d.ctrl[:6], d.ctrl[6:8] = target, finger
        tcp_before = d.site_xpos[ctl.tcp].copy()
        mujoco.mj_step(m, d, nstep=ctl.substeps)
        if not touched and d.ncon:
            hit = (c_engine.contact_pair_mask(m, d.contact.geom[: d.ncon])
                   & (d.contact.dist[: d.ncon] < 0))
            touched = bool(hit.any())
            if touched:
                contact_speed = np.linalg.norm(d.site_xpos[ctl.tcp] - tcp_before) / ctl.dt
        v = d.qvel[ctl.vadr:ctl.vadr + 6]
        speeds = [np.linalg.norm(v[:3]), np.linalg.norm(v[3:])]
        vmax = np.maximum(vmax, speeds)
        if ctl.check:
            still = still + 1 if speeds[0] < ctl.rest_speed and speeds[1] < ctl.rest_spin else 0
            if i + 1 >= ctl.n_move and still >= ctl.hold_ticks:
                break
    return (d.qpos.copy(), touched, vmax, d.qvel[ctl.vadr:ctl.vadr + 6].copy(), contact_speed,
            ctl.settle_s(i))


def physics_alone(m, ctl, qpos0, targets, finger_open, ticks: int) -> None:
    """The first `ticks` control ticks' physics steps, the arm's targets set, nothing read."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.ctrl[:] = np.concatenate([qpos0[:6], [finger_open] * 2])
    mujoco.mj_forward(m, d)
    for i in range(ticks):
        d.ctrl[:6] = targets[i]
        mujoco.mj_step(m, d, nstep=ctl.substeps)


def _interactions(configs, object_type: str, n: int):
    """n interactions of the paper grid's rows of one type, spread over the grid: the
    arguments of `c_engine.interaction` each, and the control constants."""
    import jax

    from mjx_sim import dataset, rollout, scene

    rows, noise = dataset._grid_rows(configs)
    idx = np.flatnonzero(rows["type"] == scene.OBJECT_TYPES.index(object_type))
    idx = idx[np.linspace(0, len(idx) - 1, n).astype(int)]
    values = scene.object_size_values(configs.scene.objects, object_type,
                                      configs.dataset.n_object_values)
    models = dataset.object_models(configs, object_type, values)
    plan = jax.tree.map(np.asarray, rollout.plan_batch(
        rollout.row_planner(configs.scene, configs.action), configs.scene.objects, object_type,
        values, rows["value"][idx], noise[idx], rows["r_path"][idx], rows["phi_path"][idx],
        rows["gripper"][idx]))
    ctl = rollout.control(models[0], configs.scene, configs.action, configs.rollout)
    args = [(models[int(plan.variant[i])], ctl, plan.qpos0[i].astype(np.float64),
             plan.arm_targets[i].astype(np.float64), float(plan.finger_open[i]))
            for i in range(len(idx))]
    return args, ctl


def _time_loops(interaction, inputs, ticks, reps: int) -> dict:
    """CPU seconds of each loop over `inputs`, per rep: the engine's, the plain one's and the
    physics alone's."""
    loops = {"engine": lambda: [interaction(*a) for a in inputs],
             "plain": lambda: [plain_interaction(*a) for a in inputs],
             "physics": lambda: [physics_alone(*a, t) for a, t in zip(inputs, ticks,
                                                                      strict=True)]}
    times = {k: [] for k in loops}
    for _ in range(reps):
        for k, loop in loops.items():
            t0 = time.process_time()
            loop()
            times[k].append(time.process_time() - t0)
    return times


def main(argv=None):
    bench = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path[:0] = [os.path.dirname(bench), bench]  # the repository and bench_report
    from mjx_sim import xla_flags

    xla_flags.set_cpu_flags()
    from bench_report import write_json

    from mjx_sim import c_engine, dataset, physics

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--physics", default=physics.DEFAULT, choices=list(physics.VARIANTS))
    parser.add_argument("--types", nargs="+", default=["cup", "cylinder", "sphere"],
                        choices=["cup", "cylinder", "sphere"])
    parser.add_argument("--interactions", type=int, default=64)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args(argv)
    if args.interactions < 1 or args.reps < 1:
        parser.error("--interactions and --reps must be at least 1")
    p = physics.get(args.physics)
    grid = dataset.PRESETS["paper"]
    configs = dataset.StageConfigs(dataset=grid, scene=p.scene, action=p.action,
                                   rollout=p.rollout)
    rows = []
    for object_type in args.types:
        inputs, ctl = _interactions(configs, object_type, args.interactions)
        results = [c_engine.interaction(*a) for a in inputs]
        # the ticks each interaction ran: to its read-out, the bound where it never rested
        ticks = [int(round(r[5] / ctl.dt)) + ctl.n_move for r in results]
        same = all(all(np.array_equal(x, y, equal_nan=True) for x, y in
                       zip(r, plain_interaction(*a), strict=True))
                   for r, a in zip(results, inputs, strict=True))
        times = _time_loops(c_engine.interaction, inputs, ticks, args.reps)
        ms = {k: 1e3 * float(np.median(v)) / len(inputs) for k, v in times.items()}
        mean_ticks = float(np.mean(ticks))
        row = {"object": object_type, "interactions": len(inputs), "reps": args.reps,
               "mean_ticks": mean_ticks, "same_results": bool(same),
               **{f"{k}_ms": v for k, v in ms.items()},
               "engine_python_us_per_tick": 1e3 * (ms["engine"] - ms["physics"]) / mean_ticks,
               "plain_python_us_per_tick": 1e3 * (ms["plain"] - ms["physics"]) / mean_ticks,
               "physics_us_per_tick": 1e3 * ms["physics"] / mean_ticks}
        rows.append(row)
        print(f"{object_type:8s} {mean_ticks:5.0f} ticks: engine {ms['engine']:.2f} ms, plain "
              f"{ms['plain']:.2f} ms, physics {ms['physics']:.2f} ms an interaction; Python "
              f"{row['engine_python_us_per_tick']:.1f} against "
              f"{row['plain_python_us_per_tick']:.1f} us a tick; same results: {same}",
              flush=True)
    write_json({"suite": "c-tick", "device": "cpu", "physics": args.physics, "rows": rows},
               args.out)


if __name__ == "__main__":
    main()
