"""Physics states of real interactions, recorded from C MuJoCo running the rollout's control law
one physics step at a time: the inputs on which MJX's step is profiled
(`benchmarks/experimental/solver_profile.py`) and checked (tests/test_mjx_solver.py)."""

from __future__ import annotations

import jax
import mujoco
import numpy as np

from mjx_sim import rollout

TICKS = 180  # control ticks recorded per interaction: the move up to and through the lift


def c_states(m: mujoco.MjModel, cfg, object_type: str, n: int, every: int,
             rng: np.random.Generator, ticks: int = TICKS):
    """States of n random interactions of one object type (size 0.05 m for a cylinder or
    sphere, yaw 0 for the cup) under `cfg` (`dataset.StageConfigs`), every `every`-th physics
    step of their first `ticks` control ticks.

    Returns ((qpos, qvel, ctrl, act, qacc_warmstart) as stacked jax arrays, each state's tick,
    C MuJoCo's solver iterations for the step from it)."""
    values = np.zeros(1) if object_type == "cup" else np.array([0.05])
    planner = rollout.row_planner(cfg.scene, cfg.action)
    plan = rollout.plan_batch(planner, cfg.scene.objects, object_type, values, np.zeros(n, int),
                              np.zeros((n, 3)), rng.uniform(0.26, 0.31, n),
                              rng.uniform(0, 2 * np.pi, n), rng.integers(0, 3, n))
    ctl = rollout.control(m, cfg.scene, cfg.action, cfg.rollout)
    states, tick_of, c_niter, k = [], [], [], 0
    for j in range(n):
        d = mujoco.MjData(m)
        d.qpos[:] = plan.qpos0[j]
        d.ctrl[:] = np.concatenate([plan.qpos0[j][:6], [plan.finger_open[j]] * 2])
        mujoco.mj_forward(m, d)
        touched, finger = False, float(plan.finger_open[j])
        for i, target in enumerate(plan.arm_targets[j][:ticks]):
            if touched:
                finger = max(ctl.close, finger - ctl.step_close)
            d.ctrl[:6], d.ctrl[6:8] = target, finger
            for _ in range(ctl.substeps):
                if k % every == 0:
                    states.append((d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), d.act.copy(),
                                   d.qacc_warmstart.copy()))
                    tick_of.append(j * ticks + i)
                mujoco.mj_step(m, d)
                if k % every == 0:
                    c_niter.append(int(d.solver_niter[0]))
                k += 1
            if not touched and d.ncon:
                geom = d.contact.geom[:d.ncon]
                touched = bool((rollout.contact_pair_mask(m, geom)
                                & (d.contact.dist[:d.ncon] < 0)).any())
    arrays = jax.device_put(tuple(np.stack([s[f] for s in states]) for f in range(5)))
    return arrays, np.asarray(tick_of) % ticks, np.asarray(c_niter)
