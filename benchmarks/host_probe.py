"""`python -m benchmarks.host_probe`: how fast this host's CPU is right now, on two fixed
pieces of work, so that CPU timings taken at different hours can be compared.

A shared host's speed drifts: the smoke sweep from an empty compilation cache took 91 s and
133 s an hour apart on one 2-core AMD EPYC with the same commit (2026-12-25,
docs/performance_record.md). The benchmark runner therefore probes the host before each
command and after each suite and keeps the figures in run.json beside the suite's own.

- `python_s`: a fixed pure-Python loop (what JAX's tracing and the C engine's control law
  cost on the host), one thread.
- `compile_s`: XLA compiling a fixed program for the CPU (a scan of dense layers; the
  compilation cache off), what dominates a cold sweep on a CPU.

Each is the median of `REPEATS` timings. The probe runs in a process of its own on the
CPU backend (it would otherwise take an accelerator's memory), about 3 s with the process's
start (2-core EPYC).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

REPEATS = 3
PYTHON_LOOP = 1_000_000  # iterations of the Python loop
LAYERS = 24  # dense layers in the compiled program's scan body


def _python_work() -> int:
    total = 0
    for i in range(PYTHON_LOOP):
        total += (i * i) % 7
    return total


def _program(k: int):
    """A fixed program, different for each k (so that no compile is reused): a scan whose
    body chains LAYERS dense layers of 64 units."""
    import jax
    import jax.numpy as jnp

    def f(x):
        def body(c, _):
            for i in range(LAYERS):
                c = jnp.tanh(c @ c.T * (0.5 + 1e-3 * i + 1e-6 * k)) + jnp.sin(c)
            return c, c.sum()

        return jax.lax.scan(body, x, None, length=4)

    return jax.jit(f).lower(jax.ShapeDtypeStruct((64, 64), jnp.float32))


def measure() -> dict:
    """{"python_s", "compile_s"}: the median seconds of each piece of work, in this
    process (the caller's JAX backend must be the CPU for compile_s to mean the CPU's)."""
    import jax

    cached = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)  # every compile a real one
    py, xla = [], []
    try:
        for k in range(REPEATS):
            t0 = time.perf_counter()
            _python_work()
            py.append(time.perf_counter() - t0)
            lowered = _program(k)
            t0 = time.perf_counter()
            lowered.compile()
            xla.append(time.perf_counter() - t0)
    finally:
        jax.config.update("jax_enable_compilation_cache", cached)
    return {"python_s": round(statistics.median(py), 4),
            "compile_s": round(statistics.median(xla), 4)}


def probe() -> dict | None:
    """`measure()` in a process of its own on the CPU backend; None where it fails (the
    reason on stderr: a probe never stops a benchmark)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # the same compiler options in every probe
    r = subprocess.run([sys.executable, "-m", "benchmarks.host_probe"], capture_output=True,
                       text=True, env=env, cwd=os.path.dirname(os.path.dirname(
                           os.path.abspath(__file__))))
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["?"])[-1]
        print(f"warning: host probe failed: {last}", file=sys.stderr)
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    print(json.dumps(measure()))
