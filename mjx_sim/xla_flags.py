"""XLA flags for a CPU-only install: entry points call `set_cpu_flags()` before jax's first
computation (XLA reads XLA_FLAGS when its backend starts, not when jax is imported).

Without `--xla_cpu_use_fusion_emitters=false`, XLA's CPU backend takes time exponential in the depth
of the kinematic tree (shared/notes/mjx.md: 320 ms vs 0.37 ms per step at depth 7). Newer jaxlib
releases dropped the flag and abort on unknown flags, so it is only added where it exists.

`--xla_backend_optimization_level=1` (LLVM's -O1 instead of XLA's default 3) cuts compile time
without slowing the programs down. Measured on a 2-core AMD EPYC, 2026-12-17: compiling
`jax.random.bits` of 288 values 2.15 s at 3, 0.19 s at 1 (small shapes are unrolled); the smoke
sweep from an empty cache 209.5 s at 3, 156.1 s at 1; the fast test tier 452 s against 410 s;
the exploration scan (8 runs x 50 steps) and the planner ran as fast within their spread. It
changes the last bits: the tiny sweep's final MSEs differ by up to 2e-6 relative between the two
levels. A level already in XLA_FLAGS is kept (`--xla_backend_optimization_level=3` reproduces a
run made at XLA's default). Accelerator installs get neither flag, and a machine with a GPU's
device files not the level (it would reach the GPU kernels' LLVM too).
"""

import functools
import os
from importlib import metadata

# compiler options (`jax.jit(..., compiler_options=UNTUNED)`) for programs that run a few
# times, or whose kernels are too small for the choice to matter: XLA's GPU autotuning, which
# times candidate kernels on the device while it compiles, then costs more than it can save,
# and far more while the device is busy. The CAE's BatchNorm recalibration compiled in 71.2 s
# beside the dataset's simulation and in 3.4 s with nothing beside it, and the VAE fits of the
# regions in 39.7 s against 3.2 s (NVIDIA H200, 2026-12-24, docs/performance.md). Other
# backends ignore it.
UNTUNED = {"xla_gpu_autotune_level": 0}


class _Untuned:
    """`jit_untuned`'s function: the UNTUNED jit where called at the top level, a plain jit
    inside another trace (jit, vmap, eval_shape), where JAX refuses compiler options and the
    outer program's own options apply. Attributes (lower, trace, ...) are the UNTUNED jit's."""

    def __init__(self, fn, **jit_kwargs):
        import jax

        self._top = jax.jit(fn, compiler_options=UNTUNED, **jit_kwargs)
        self._nested = jax.jit(fn, **jit_kwargs)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        import jax

        inner = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((args, kwargs)))
        return (self._nested if inner else self._top)(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._top, name)


def jit_untuned(fn=None, **jit_kwargs):
    """`jax.jit(fn, compiler_options=UNTUNED, **jit_kwargs)`, callable inside other traces too
    (there as a plain jit). Usable as a decorator, with or without arguments."""
    if fn is None:
        return functools.partial(jit_untuned, **jit_kwargs)
    return _Untuned(fn, **jit_kwargs)


CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
OPT_LEVEL_FLAG = "--xla_backend_optimization_level"
CPU_OPT_LEVEL = 1


def _jaxlib_version() -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def _has_gpu_plugin() -> bool:
    """A CUDA/ROCm plugin means MJX runs on the accelerator, where the CPU flag is irrelevant."""
    names = {d.metadata["Name"].lower() for d in metadata.distributions()}
    return any(n.startswith(("jax-cuda", "jax_cuda", "jax-rocm")) for n in names)


def _has_gpu_device() -> bool:
    """An NVIDIA or AMD GPU's device files: the level flag would reach its kernels' LLVM too."""
    return any(os.path.exists(p) for p in ("/dev/nvidiactl", "/dev/nvidia0", "/dev/kfd"))


def set_cpu_flags() -> None:
    if _has_gpu_plugin():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if CPU_FUSION_FLAG not in flags and _jaxlib_version() < (0, 12):
        flags = f"{flags} {CPU_FUSION_FLAG}"
    if OPT_LEVEL_FLAG not in flags and not _has_gpu_device():
        flags = f"{flags} {OPT_LEVEL_FLAG}={CPU_OPT_LEVEL}"
    os.environ["XLA_FLAGS"] = flags.strip()

