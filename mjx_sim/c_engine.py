"""The C MuJoCo engine's control loop, one interaction at a time, on threads or processes.

The loop steps MuJoCo in C (`mj_step` releases the GIL) but runs its control law in Python
every control tick, under the GIL: 6-19 us a tick beside 53-108 us of physics (v3, one core
of a 2-core EPYC; 30-43 us written plainly with numpy, `benchmarks/experimental/c_tick.py`),
so threads stop scaling at a few cores; worker processes scale with the cores. This module
imports only numpy and mujoco, so that a spawned worker starts in a fraction of a second.
`rollout.make_c_engine` builds an engine from it.

Workers run on every CPU the process may use (`process_cpus`), not only on those of the thread
that starts them: a thread that loads an OpenMP runtime under OMP_PROC_BIND, OMP_PLACES or
GOMP_CPU_AFFINITY is pinned to one core, and the threads and processes it starts inherit the
pin. The sweep's fidelity report loads scikit-learn's OpenMP in its own thread and then starts
this engine's workers from it: pinned, 16 workers would share one core.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import math
import multiprocessing
import os
import pickle
import shutil
import sys
import tempfile
import types
import weakref

import mujoco
import numpy as np


def _thread_cpus() -> set[int] | None:
    return os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None


# the CPUs of the importing thread, before any OpenMP runtime could pin it (this module is
# imported with mjx_sim.rollout, ahead of scikit-learn)
_IMPORT_CPUS = _thread_cpus()


def process_cpus() -> set[int] | None:
    """The CPUs this process may run on: its main thread's and those of the thread that imported
    this module (None where the OS does not say)."""
    if _IMPORT_CPUS is None:
        return None
    return _IMPORT_CPUS | os.sched_getaffinity(os.getpid())  # the pid names the main thread


def _use_cpus(cpus: set[int] | None) -> None:
    """Lets the calling thread (a worker process's main thread: the process) run on `cpus`."""
    if cpus and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cpus)


# batches smaller than this run on threads: a process pool's start (about a second) and the
# models' transfer would cost more than the GIL does
PROCESS_MIN_ROWS = 64


def contact_pair_mask(mj_model: mujoco.MjModel, geom_pairs: np.ndarray) -> np.ndarray:
    """True where a (geom1, geom2) pair is gripper-vs-object (gripper geoms live in group 2)."""
    obj = mj_model.body("object").id
    is_hand = mj_model.geom_group[geom_pairs] == 2
    is_obj = mj_model.geom_bodyid[geom_pairs] == obj
    return (is_hand[:, 0] & is_obj[:, 1]) | (is_hand[:, 1] & is_obj[:, 0])


@dataclasses.dataclass(frozen=True)
class Control:
    """The control law's constants, the same for both engines (`rollout.control` makes them;
    plain numbers, so that a worker process receives them).

    substeps: physics steps per control tick; close: the fingers' closed target; step_close:
    how far the finger target moves a tick once the reflex fired (inf: all at once); qadr, vadr:
    the object joint's qpos and qvel addresses; tcp: the hand's site id; dt: the control tick
    (s); n_move: ticks of the move; check: whether the read-out waits for rest; rest_speed,
    rest_spin, hold_ticks: the rest check."""

    substeps: int
    close: float
    step_close: float
    qadr: int
    vadr: int
    tcp: int
    dt: float
    n_move: int
    check: bool
    rest_speed: float
    rest_spin: float
    hold_ticks: int

    def settle_s(self, tick: int) -> float:
        """Read-out time after the move for a read-out at the end of tick `tick` (0-based)."""
        return (tick + 1 - self.n_move) * self.dt


def interaction(m: mujoco.MjModel, ctl: Control, qpos0, targets, finger_open):
    """One interaction: (final qpos, touched, [max speed, max spin], object qvel at the
    read-out, hand speed at first contact, settle seconds).

    The tick's Python is kept small, since it holds the GIL (module docstring): MjData's
    arrays are bound once (they are views of its buffers), the speeds are computed on Python
    floats (the same bits as np.linalg.norm of a 3-vector: the sum of squares in order, then
    the square root), and the contacts are looked up in the set of gripper-object geom pairs,
    built once."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.ctrl[:] = np.concatenate([qpos0[:6], [finger_open] * 2])
    mujoco.mj_forward(m, d)
    ctrl, qvel, tcp = d.ctrl, d.qvel, d.site_xpos[ctl.tcp]
    hand_object = _hand_object_pairs(m)
    touched, contact_speed, still, tcp_before = False, np.nan, 0, None
    max_speed = max_spin = 0.0
    finger = finger_open
    vadr, substeps, close, step_close = ctl.vadr, ctl.substeps, ctl.close, ctl.step_close
    i = -1
    for i, target in enumerate(targets):
        if touched:
            finger = max(close, finger - step_close)
        ctrl[:6] = target
        ctrl[6] = ctrl[7] = finger
        if not touched:
            tcp_before = tcp.copy()
        mujoco.mj_step(m, d, nstep=substeps)
        if not touched and d.ncon:
            n, contact = d.ncon, d.contact
            if any(dist < 0 and (g1, g2) in hand_object for (g1, g2), dist in
                   zip(contact.geom[:n].tolist(), contact.dist[:n].tolist(), strict=True)):
                touched = True
                contact_speed = np.linalg.norm(tcp - tcp_before) / ctl.dt
        vx, vy, vz, wx, wy, wz = qvel[vadr:vadr + 6].tolist()
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        spin = math.sqrt(wx * wx + wy * wy + wz * wz)
        max_speed, max_spin = nan_max(max_speed, speed), nan_max(max_spin, spin)
        if ctl.check:
            still = still + 1 if speed < ctl.rest_speed and spin < ctl.rest_spin else 0
            if i + 1 >= ctl.n_move and still >= ctl.hold_ticks:
                break
    return (d.qpos.copy(), touched, np.array([max_speed, max_spin]),
            qvel[vadr:vadr + 6].copy(), contact_speed, ctl.settle_s(i))


def nan_max(a: float, b: float) -> float:
    """np.maximum of two floats: NaN when either is NaN (so an exploded speed stays recorded)."""
    return b if a == a and not b <= a else a


def _hand_object_pairs(m: mujoco.MjModel) -> set[tuple[int, int]]:
    """The (geom1, geom2) pairs, of every pair of the model's geoms, that `contact_pair_mask`
    selects."""
    pairs = np.indices((m.ngeom, m.ngeom)).reshape(2, -1).T
    return set(map(tuple, pairs[contact_pair_mask(m, pairs)].tolist()))


# a worker process's models, set once by its initializer
_worker_models: list[mujoco.MjModel] | None = None


def _init_worker(models_path, cpus):
    global _worker_models
    with open(models_path, "rb") as f:
        _worker_models = pickle.load(f)
    _use_cpus(cpus)


def _worker_cpus(_):
    """A worker's pid and the CPUs it may run on."""
    return os.getpid(), _thread_cpus()


@contextlib.contextmanager
def _bare_main():
    """While worker processes start: a __main__ with neither a name nor a file, so that spawn
    does not run the parent's main module again in each worker (a sweep's imports JAX, seconds
    a worker); the workers need this module alone."""
    main = sys.modules["__main__"]
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        sys.modules["__main__"] = main


def _worker_interaction(args):
    ctl, variant, qpos0, targets, finger_open = args
    return interaction(_worker_models[variant], ctl, qpos0, targets, finger_open)


class Runner:
    """Runs interactions over `workers` cores: threads for batches under PROCESS_MIN_ROWS (or
    with processes=False), else a pool of spawned worker processes, started on first use and
    kept for later batches. Either way each interaction is the same computation, so results
    are identical bit for bit."""

    def __init__(self, variants: list[mujoco.MjModel], ctl: Control, workers: int | None = None,
                 processes: bool = True):
        self.variants, self.ctl = variants, ctl
        self.cpus = process_cpus()
        self.workers = workers or (len(self.cpus) if self.cpus else os.cpu_count()) or 1
        self.processes = processes and self.workers > 1
        self._pool = None
        self.worker_cpus: dict[int, set[int] | None] = {}  # pid -> CPUs of the workers up at start

    def __call__(self, variant, qpos0, targets, finger_open) -> list:
        n = len(variant)
        args = [(self.ctl, int(variant[i]), qpos0[i].astype(np.float64),
                 targets[i].astype(np.float64), float(finger_open[i])) for i in range(n)]
        if self.processes and n >= PROCESS_MIN_ROWS:
            if self._pool is None:
                self.start()
            chunk = max(1, n // (4 * self.workers))
            return list(self._pool.map(_worker_interaction, args, chunksize=chunk))
        with concurrent.futures.ThreadPoolExecutor(self.workers, initializer=_use_cpus,
                                                   initargs=(self.cpus,)) as pool:
            return list(pool.map(lambda a: interaction(self.variants[a[1]], a[0], *a[2:]),
                                 args))

    def start(self) -> None:
        """Starts the worker processes now (else on the first batch that needs them)."""
        # spawn, not fork: the parent runs JAX's threads, which a fork would copy. The pool
        # spawns a worker per task submitted while none is idle: one no-op task per worker
        # spawns them all here, within _bare_main. The models go to the workers as a file, not
        # as the initializer's arguments: a spawn writes those into a pipe that the new process
        # reads once its interpreter is up, so past the pipe's buffer (64 KiB; 12 cylinder
        # models pickle to 470 KB) each spawn waited for the last worker's start. Workers may
        # still be starting when the no-op tasks are done (the first ones up can run them
        # all), so the file stays until close() or the runner's collection
        tmp = tempfile.mkdtemp(prefix="c_engine_")
        self._models_dir = weakref.finalize(self, shutil.rmtree, tmp, ignore_errors=True)
        models_path = os.path.join(tmp, "models.pkl")
        with open(models_path, "wb") as f:
            pickle.dump(self.variants, f)
        with _bare_main():
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker, initargs=(models_path, self.cpus))
            self.worker_cpus = dict(self._pool.map(_worker_cpus, range(self.workers)))

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
            self._models_dir()
