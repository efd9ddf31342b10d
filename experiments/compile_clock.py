"""What JAX spends compiling in this process, per thread and per stage: `CompileClock` listens
to jax.monitoring's duration events (tracing, lowering, XLA's compile) and the persistent
compilation cache's hit and miss events, and tallies them (`CompileTally`) between marks."""

from __future__ import annotations

import dataclasses
import threading
import time

# JAX's compile phases (tracing, lowering, XLA's compile), as jax.monitoring reports them
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration", BACKEND_COMPILE_EVENT)
PHASE_NAMES = ("trace", "lower", "compile")  # COMPILE_EVENTS' phases, in order
# the persistent compilation cache: an executable read back, one written
CACHE_EVENTS = ("/jax/compilation_cache/cache_hits", "/jax/compilation_cache/cache_misses")


class CompileClock:
    """What JAX has spent compiling in this process, from jax.monitoring's duration events
    (tracing, lowering, XLA's compile), which arrive in the compiling thread: `since(mark)`
    tallies the events after a `mark()`, of every thread (programs compiled concurrently count
    each their own time) or of those `keep` picks, and the wall-clock seconds during which at
    least one of them was compiling. Programs count XLA compiles, a compilation-cache hit
    included: every jitted function at a new shape, and every eager operation at a new shape
    (`jnp.asarray` of a host array is one). keep(thread id, perf_counter time): which events
    count (those of the threads working for a stage, while they do; None: all)."""

    # (thread id, program name, seconds, phase (COMPILE_EVENTS' index), perf_counter at its end)
    _log: list = []
    _cache_log: list = []  # (thread id, CACHE_EVENTS name, perf_counter)
    _listening = False
    _lock = threading.Lock()

    @classmethod
    def _listen(cls) -> None:
        with cls._lock:
            if cls._listening:
                return
            import jax

            def listen(event: str, duration: float, **kwargs) -> None:
                if event in COMPILE_EVENTS:
                    entry = (threading.get_ident(), program_name(kwargs.get("fun_name")),
                             duration, COMPILE_EVENTS.index(event), time.perf_counter())
                    with cls._lock:
                        cls._log.append(entry)

            def count(event: str, **kwargs) -> None:
                if event in CACHE_EVENTS:
                    entry = (threading.get_ident(), event, time.perf_counter())
                    with cls._lock:
                        cls._cache_log.append(entry)

            jax.monitoring.register_event_duration_secs_listener(listen)
            jax.monitoring.register_event_listener(count)
            cls._listening = True

    @classmethod
    def mark(cls) -> tuple[int, int]:
        cls._listen()
        with cls._lock:
            return len(cls._log), len(cls._cache_log)

    @classmethod
    def since(cls, mark: tuple[int, int] = (0, 0), keep=None) -> CompileTally:
        cls._listen()

        def counted(thread, at):
            return keep is None or keep(thread, at)

        with cls._lock:
            events = [e for e in cls._log[mark[0]:] if counted(e[0], e[4])]
            cache = [e[1] for e in cls._cache_log[mark[1]:] if counted(e[0], e[2])]
        by_name: dict = {}
        phases = dict.fromkeys(PHASE_NAMES, 0.0)
        for _, name, seconds, phase, _ in events:
            by_name[name] = by_name.get(name, 0.0) + seconds
            phases[PHASE_NAMES[phase]] += seconds
        return CompileTally(seconds=sum(e[2] for e in events),
                            programs=sum(1 for e in events if PHASE_NAMES[e[3]] == "compile"),
                            by_name=by_name,
                            wall_seconds=covered_seconds([(e[4] - e[2], e[4]) for e in events]),
                            phases=phases, cache_hits=cache.count(CACHE_EVENTS[0]),
                            cache_misses=cache.count(CACHE_EVENTS[1]))


def covered_seconds(intervals) -> float:
    """The length of the union of (start, end) intervals."""
    total, reach = 0.0, -float("inf")
    for start, end in sorted(intervals):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


@dataclasses.dataclass(frozen=True)
class CompileTally:
    """seconds: tracing, lowering and XLA compile summed; programs: XLA compiles; by_name:
    seconds per program name; wall_seconds: the wall-clock time during which at least one of
    them ran (less than `seconds` where threads compiled at once); phases: `seconds` split
    into trace, lower and compile (XLA's, or reading its result from the persistent cache);
    cache_hits, cache_misses: executables read from and written to the persistent cache."""

    seconds: float
    programs: int
    by_name: dict
    wall_seconds: float = 0.0
    phases: dict = dataclasses.field(default_factory=dict)
    cache_hits: int = 0
    cache_misses: int = 0


def program_name(fun_name) -> str:
    """One name for a program across JAX's events ("jit(run)", "jit_run" and "run")."""
    name = str(fun_name or "?")
    if name.startswith("jit(") and name.endswith(")"):
        return name[4:-1]
    return name.removeprefix("jit_")


SLOWEST = 5  # programs named in a stage's timings, by compile seconds


def working_in(window, thread: int, at: float) -> bool:
    """Whether a window of work (thread, stage, start, end or None while open) had `thread`
    working in it at time `at`: a `CompileClock.since` keep, for the compiles of the threads
    that worked for a stage beside the others."""
    return window[0] == thread and window[2] <= at and (window[3] is None or at <= window[3])
