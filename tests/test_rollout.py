"""Rollouts: the physics behaves (closed grippers push, open grippers lift), the two engines
agree within measured tolerances, and broken interactions are flagged."""

import os

import jax
import mujoco
import numpy as np
import pytest

from mjx_sim import dataset, rollout, scene

PHIS = np.linspace(0, 2 * np.pi, 8, endpoint=False)
SMALL_CYLINDER = 0.03  # radius (m): fits the half-open gripper


@pytest.fixture(scope="module")
def cylinder_models(configs):
    return dataset.object_models(configs, "cylinder", np.array([SMALL_CYLINDER, 0.06]))


@pytest.fixture(scope="module")
def c_engines(configs):
    """A C engine per object type, with models for a small and a large size."""
    out = {}
    for t in scene.OBJECT_TYPES:
        values = {"cup": np.zeros(1), "cylinder": np.array([SMALL_CYLINDER, 0.06]),
                  "sphere": np.array([0.04, 0.07])}[t]
        models = dataset.object_models(configs, t, values)
        out[t] = (values, rollout.make_c_engine(models, configs.scene, configs.action))
    return out


def test_row_planner_equals_the_vmapped_planner(configs):
    """The row planner solves each distinct action's arm path once and pads to bucket lengths;
    its plans equal jit(vmap(make_planner)) on the same batch bit for bit, ik_error included
    (a path's residual does not depend on the batch it is solved in), for any sub-batch."""
    rng = np.random.default_rng(3)
    n = 40  # 15 distinct grid paths repeated, and 10 off the grid
    r_path = np.r_[rng.choice([0.26, 0.285, 0.31], 30), rng.uniform(0.26, 0.31, 10)]
    phi = np.r_[rng.choice(PHIS[:5], 30), rng.uniform(0, 2 * np.pi, 10)]
    radii = np.array([SMALL_CYLINDER, 0.045, 0.06])
    args = rollout.plan_inputs(configs.scene.objects, "cylinder", radii, rng.integers(0, 3, n),
                               rng.normal(0, 0.005, (n, 3)), r_path, phi, rng.integers(0, 3, n))
    reference = jax.jit(jax.vmap(rollout.make_planner(configs.scene, configs.action)))(*args)
    planner = rollout.row_planner(configs.scene, configs.action)
    assert planner is rollout.row_planner(configs.scene, configs.action)  # one per process
    for rows in (slice(None), slice(25, 32), [0]):
        plan = planner(*(a[rows] for a in args))
        for field in ("variant", "radius", "qpos0", "arm_targets", "finger_open", "ik_error"):
            np.testing.assert_array_equal(getattr(plan, field),
                                          np.asarray(getattr(reference, field))[rows], field)


def test_closed_gripper_never_lifts(c_engines, make_plan, configs):
    for t, (values, engine) in c_engines.items():
        rows = [(t, i % len(values), values[i % len(values)], 0.28, phi, 0)
                for i, phi in enumerate(PHIS)]
        res = engine(make_plan(rows))
        _, lifted, valid = rollout.outcomes(res, configs.rollout)
        assert res.touched.all(), t  # the closed hand does meet the object: it pushes it
        assert not lifted.any(), t
        assert valid.all(), t


@pytest.mark.parametrize("gripper", [1, 2])
def test_open_gripper_lifts_small_cylinder_from_every_side(c_engines, make_plan, configs,
                                                           gripper):
    _, engine = c_engines["cylinder"]
    rows = [("cylinder", 0, SMALL_CYLINDER, 0.28, phi, gripper) for phi in PHIS]
    res = engine(make_plan(rows))
    outcome, lifted, valid = rollout.outcomes(res, configs.rollout)
    assert valid.all() and lifted.all()
    # carried up the far side of the arc: it ends near the path's end point, minus hanging
    np.testing.assert_array_less(0.15, outcome[:, 2])


def test_large_cylinder_defeats_half_open_gripper(c_engines, make_plan, configs):
    _, engine = c_engines["cylinder"]
    rows = [("cylinder", 1, 0.06, 0.28, phi, 1) for phi in PHIS]
    _, lifted, _ = rollout.outcomes(engine(make_plan(rows)), configs.rollout)
    assert lifted.mean() <= 0.25


@pytest.mark.slow
def test_c_engine_on_worker_processes_equals_threads_bit_for_bit(configs, cylinder_models,
                                                                 make_plan):
    """A batch of PROCESS_MIN_ROWS or more runs on spawned worker processes (the GIL caps
    threads); each interaction is the same computation there, so every field is identical."""
    import multiprocessing

    from mjx_sim import c_engine

    n = c_engine.PROCESS_MIN_ROWS
    radii = (SMALL_CYLINDER, 0.06)
    plan = make_plan([("cylinder", i % 2, radii[i % 2], 0.26 + 0.0125 * (i % 5), PHIS[i % 8],
                       i % 3) for i in range(n)])
    on_processes = rollout.make_c_engine(cylinder_models, configs.scene, configs.action,
                                         threads=2)
    on_threads = rollout.make_c_engine(cylinder_models, configs.scene, configs.action,
                                       threads=2, processes=False)
    # processes of other tests in this worker (joblib's loky pool of the region fits) stay
    others = set(multiprocessing.active_children())

    def own():
        return [p for p in multiprocessing.active_children() if p not in others]

    try:
        a = on_processes(plan)
        assert len(own()) == 2  # the pool, kept for later batches
    finally:
        on_processes.close()
    assert not own()
    b = on_threads(plan)
    for field in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), field)
    _, lifted, valid = rollout.outcomes(a, configs.rollout)
    assert valid.all() and lifted.any() and not lifted.all()  # grasps and pushes alike


def test_c_engine_workers_get_their_models_from_a_file_not_the_spawn_pipe(
        configs, cylinder_models, monkeypatch):
    """A spawned worker reads its initializer's arguments from a pipe once its interpreter is
    up, and the parent's write blocks past the pipe's buffer: the models (12 cylinder models
    pickle to about 470 KB) go as a file, so that the workers start side by side; the file is
    removed with the pool."""
    import concurrent.futures
    import pickle

    from mjx_sim import c_engine

    ctl = rollout.control(cylinder_models[0], configs.scene, configs.action)
    pools = []

    class Recording(concurrent.futures.ProcessPoolExecutor):
        def __init__(self, *args, **kwargs):
            pools.append(kwargs["initargs"])
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(c_engine.concurrent.futures, "ProcessPoolExecutor", Recording)
    runner = c_engine.Runner(cylinder_models, ctl, workers=2)
    try:
        runner.start()
        (path, _), = pools
        assert len(pickle.dumps(pools[0])) < 4096 < len(pickle.dumps(cylinder_models))
        with open(path, "rb") as f:
            assert len(pickle.load(f)) == len(cylinder_models)
    finally:
        runner.close()
    assert not os.path.exists(path)


def test_c_engine_workers_run_on_every_cpu_when_started_from_a_pinned_thread(
        configs, cylinder_models, monkeypatch):
    """A thread that loads OpenMP under OMP_PROC_BIND is pinned to one core, and what it starts
    inherits the pin (the sweep starts the fidelity report's workers from such a thread): the
    engine's threads and worker processes run on all of the process's CPUs all the same."""
    from concurrent.futures import ThreadPoolExecutor

    from mjx_sim import c_engine

    cpus = c_engine.process_cpus()
    if not cpus or len(cpus) < 2 or not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs two CPUs and a settable CPU affinity")
    ctl = rollout.control(cylinder_models[0], configs.scene, configs.action)
    monkeypatch.setattr(c_engine, "interaction", lambda *a: os.sched_getaffinity(0))

    def from_a_pinned_thread():
        os.sched_setaffinity(0, {min(cpus)})
        runner = c_engine.Runner(cylinder_models, ctl, workers=2)
        try:
            runner.start()
            threads = runner(np.zeros(4, np.int64), np.zeros((4, 8)), np.zeros((4, 2, 6)),
                             np.zeros(4))  # fewer than PROCESS_MIN_ROWS: on threads
            return os.sched_getaffinity(0), runner.worker_cpus, threads
        finally:
            runner.close()

    with ThreadPoolExecutor(1) as pool:
        pinned, workers, threads = pool.submit(from_a_pinned_thread).result()
    assert pinned == {min(cpus)}  # the calling thread keeps its own pin
    assert workers and all(w == cpus for w in workers.values())
    assert all(t == cpus for t in threads)


def test_object_under_the_table_is_invalid(c_engines, make_plan, configs):
    """A real broken start (object placed through the table) is detected, not kept as valid."""
    _, engine = c_engines["sphere"]
    plan = make_plan([("sphere", 0, 0.04, 0.28, 0.0, 2)] * 2)
    qpos0 = np.asarray(plan.qpos0).copy()
    qpos0[0, -5] = -0.3  # object frame 30 cm below the table top
    res = engine(plan.replace(qpos0=qpos0))
    _, _, valid = rollout.outcomes(res, configs.rollout)
    assert valid.tolist() == [False, True]


def test_outcome_flags_on_synthetic_results():
    q0 = np.tile([0.75, 0.0, 0.075, 1.0, 0.0, 0.0, 0.0], (5, 1))
    q1 = q0.copy()
    q1[1, 2] += 0.2  # lifted
    q1[2, 0] = np.nan  # NaN
    q1[3, 2] = -0.5  # through the table
    yaw = 0.3
    q1[4, 3:] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    speed = np.array([0.1, 0.5, 0.1, 0.1, 50.0])  # the last one exploded
    res = rollout.Result(object_qpos0=q0, object_qpos=q1, touched=np.ones(5, bool),
                         max_speed=speed, max_spin=np.zeros(5), final_qpos=np.zeros((5, 15)),
                         object_qvel=np.zeros((5, 6)), contact_speed=np.full(5, 0.2),
                         settle_s=np.zeros(5))
    outcome, lifted, valid = rollout.outcomes(res)
    assert valid.tolist() == [True, True, False, False, False]
    assert lifted.tolist() == [False, True, False, False, False]
    np.testing.assert_allclose(outcome[0], [0, 0, 0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(outcome[1, 2], 0.2, atol=1e-6)
    assert np.isfinite(outcome[[0, 1, 3, 4]]).all()
    res = res.replace(max_speed=np.full(5, 0.1))
    outcome, _, valid = rollout.outcomes(res)
    np.testing.assert_allclose(outcome[4, 3:], [np.sin(yaw), np.cos(yaw)], atol=1e-6)


def test_contact_pair_mask_selects_gripper_object_pairs(cylinder_models):
    m = cylinder_models[0]
    g = {n: m.geom(n).id for n in ("palm", "finger_left_0", "obj_body", "table")}
    pairs = np.array([[g["palm"], g["obj_body"]], [g["obj_body"], g["finger_left_0"]],
                      [g["table"], g["obj_body"]], [g["palm"], g["table"]]])
    assert rollout.contact_pair_mask(m, pairs).tolist() == [True, True, False, False]


def test_collision_pairs_are_pruned(cylinder_models):
    """Only gripper-object and object-table pairs exist (MJX computes every pair every step)."""
    m = cylinder_models[0]
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    obj = m.body("object").id
    solid = (m.geom_contype > 0) | (m.geom_conaffinity > 0)
    role = np.where(~solid, "visual", np.where(m.geom_bodyid == obj, "object",
                    np.where(m.geom_group == 2, "hand", "other")))
    role[m.geom("table").id] = "table"
    assert set(role[m.geom_group == 1]) == {"visual"}  # arm links never collide
    for g1 in range(m.ngeom):
        for g2 in range(g1 + 1, m.ngeom):
            collide = (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (
                m.geom_contype[g2] & m.geom_conaffinity[g1])
            pair = {role[g1], role[g2]}
            allowed = pair in ({"object", "hand"}, {"object", "table"})
            assert bool(collide) == allowed, (m.geom(g1).name, m.geom(g2).name)


def test_vmap_batches_each_loop_body_of_the_rollout_once(cylinder_models, make_plan, configs,
                                                       batch_jaxpr_counts):
    """The rollout's initial carry is made a function of the plan (`rollout._per_interaction`):
    vmap then batches the body of the tick loop once, not again for each carry it finds
    batched on the way (the fixpoint of JAX's scan batching rule). Tracing only: JAX's
    batching of jaxprs counted per jaxpr."""
    counts = batch_jaxpr_counts
    run_one = rollout.make_mjx_rollout(cylinder_models, configs.scene, configs.action)
    plan = make_plan([("cylinder", 0, SMALL_CYLINDER, 0.28, 0.0, 1),
                      ("cylinder", 1, 0.06, 0.30, 1.0, 0)])
    jax.eval_shape(jax.vmap(run_one), plan)
    # the tick loop's body (mjx.step's substeps inside) is over 9000 equations; without the
    # per-interaction carry vmap batches it four times
    ticks = {size: n for (_, size), n in counts.items() if size > 1000}
    assert ticks and set(ticks.values()) == {1}, sorted(counts.items(), key=lambda kv: -kv[0][1])


@pytest.fixture(scope="module")
def mjx_cylinder_engine(cylinder_models, configs):
    return rollout.make_mjx_engine(cylinder_models, configs.scene, configs.action)


@pytest.mark.slow  # about 40 s: compiles the MJX engine on CPU
def test_mjx_matches_c(mjx_cylinder_engine, c_engines, make_plan, configs):
    """MJX and C MuJoCo run the same interactions: pushes (closed) and grasps (open).

    Tolerances come from a measurement of 144 cylinder interactions per engine (3 radii x 2 path
    radii x 8 directions x 3 gripper states, CPU): the lifted flag agreed in 96.5% of them; where
    both lifted, the position change differed by at most 1.6 cm in 90% of cases (median 4 mm).
    Pushed objects slide and topple chaotically (a 6 cm cylinder toppled in one engine and not
    the other), so for pushes only the height change of a cylinder that touches the table is
    checked in both: from lying on its side, -(h/2 - r) = -1.5 cm, to balancing on its rim,
    sqrt(r^2 + (h/2)^2) - h/2 = +2.1 cm (it may still rock when the final pose is read).
    Contact handling differs between the engines (MJX's convex collision vs C's), so bit-level
    agreement is not expected.
    """
    rows = [("cylinder", 0, SMALL_CYLINDER, 0.28, phi, 2) for phi in PHIS[::2]]
    rows += [("cylinder", 1, 0.06, 0.28, phi, 0) for phi in PHIS[::2]]
    plan = make_plan(rows)
    res_m = jax.tree.map(np.asarray, mjx_cylinder_engine(plan))
    res_c = c_engines["cylinder"][1](plan)
    out_m, lift_m, valid_m = rollout.outcomes(res_m, configs.rollout)
    out_c, lift_c, valid_c = rollout.outcomes(res_c, configs.rollout)
    assert valid_m.all() and valid_c.all()
    np.testing.assert_array_equal(res_m.touched, res_c.touched)
    assert (lift_m == lift_c).mean() >= 7 / 8
    both = lift_m & lift_c
    assert both[:4].sum() >= 3  # the open-gripper grasps of the small cylinder
    assert np.abs(out_m[both, :3] - out_c[both, :3]).max() < 0.03
    r, half_h = 0.06, configs.scene.objects.cylinder_height / 2
    lo, hi = -(half_h - r), np.hypot(r, half_h) - half_h
    for out in (out_m, out_c):
        assert np.all(out[4:, 2] > lo - 1e-3) and np.all(out[4:, 2] < hi + 1e-3)


@pytest.mark.parametrize("physics", ["v3", pytest.param("v1", marks=pytest.mark.slow)])
def test_c_engine_loop_equals_the_plain_control_law(physics):
    """The engine's tick loop (Python floats, arrays bound once) gives what the plainly written
    law gives (`c_tick.plain_interaction`, the C engine's benchmark's yardstick), bit for bit,
    for lifts, pushes and misses of every type, with the rest-checked read-out (v3) and
    without (v1)."""
    from benchmarks.experimental.c_tick import plain_interaction
    from mjx_sim import c_engine
    from mjx_sim import physics as physics_mod

    p = physics_mod.get(physics)
    cfg = dataset.StageConfigs(scene=p.scene, action=p.action, rollout=p.rollout)
    checked = 0
    for t, value in (("cup", 0.6), ("cylinder", SMALL_CYLINDER), ("sphere", 0.05)):
        m = dataset.object_models(cfg, t, np.array([value]))[0]
        ctl = rollout.control(m, cfg.scene, cfg.action, cfg.rollout)
        # open onto the near side, closed, half open: lifts, pushes and misses
        r_path, phi, gripper = np.array([0.26, 0.31, 0.285]), PHIS[[0, 3, 6]], np.array([2, 0, 1])
        plan = jax.tree.map(np.asarray, rollout.plan_batch(
            rollout.row_planner(cfg.scene, cfg.action), cfg.scene.objects, t, np.array([value]),
            np.zeros(3, int), np.zeros((3, 3)), r_path, phi, gripper))
        for i in range(3):
            args = (m, ctl, plan.qpos0[i].astype(np.float64),
                    plan.arm_targets[i].astype(np.float64), float(plan.finger_open[i]))
            fast, plain = c_engine.interaction(*args), plain_interaction(*args)
            for a, b in zip(fast, plain, strict=True):
                np.testing.assert_array_equal(a, b)
            checked += fast[1]
    assert checked >= 3  # the hand touched the object in some of them


def test_nan_max_is_numpy_maximum():
    from mjx_sim import c_engine

    values = [0.0, 1.5, -2.0, np.nan, np.inf]
    for a in values:
        for b in values:
            np.testing.assert_array_equal(c_engine.nan_max(a, b), np.maximum(a, b))
