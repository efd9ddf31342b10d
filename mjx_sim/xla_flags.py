"""XLA flags MJX needs on CPU: entry points call `set_cpu_flags()` before jax's first
computation (XLA reads XLA_FLAGS when its backend starts, not when jax is imported).

Without `--xla_cpu_use_fusion_emitters=false`, XLA's CPU backend takes time exponential in the depth
of the kinematic tree (shared/notes/mjx.md: 320 ms vs 0.37 ms per step at depth 7). Newer jaxlib
releases dropped the flag and abort on unknown flags, so it is only added where it exists.
"""

import os
from importlib import metadata

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_version() -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def _has_gpu_plugin() -> bool:
    """A CUDA/ROCm plugin means MJX runs on the accelerator, where the CPU flag is irrelevant."""
    names = {d.metadata["Name"].lower() for d in metadata.distributions()}
    return any(n.startswith(("jax-cuda", "jax_cuda", "jax-rocm")) for n in names)


def set_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if CPU_FUSION_FLAG not in flags and _jaxlib_version() < (0, 12) and not _has_gpu_plugin():
        os.environ["XLA_FLAGS"] = f"{flags} {CPU_FUSION_FLAG}".strip()

