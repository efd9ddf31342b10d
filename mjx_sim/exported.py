"""Programs kept as serialised StableHLO (`jax.export`) beside JAX's compilation cache, so that a
later process skips tracing and lowering them, which the compilation cache does not: it keeps
XLA's executables, keyed by the lowered program, so every process still traces and lowers the
MJX engines (Python work: about 15 s an engine on the GPU host, 21 s for a sphere engine of 8 on a
2-core CPU) before it can look one up.

`compile(fn, args, *parts)`: where the compilation cache is on (`compile_cache.enable`), the
exported program of `fn` at `args`' shapes is read from DIR/exported/KEY.jaxexport, or exported
and written there, and the compiled program is that of the exported one (so a cold run fills
the compilation cache with the executable a warm run looks up). KEY hashes the caller's `parts`
(what the traced program depends on that is not in the code: configs, model values), the
shapes, every source file of `mjx_sim`, the jax, jaxlib and mujoco versions, the backend, the
devices and the matmul precision; a change to any of them is another key, never a stale
program. With the cache off, in a multi-process run, on a GPU unless `MJX_SIM_EXPORTED=1`
(`enabled`), or without the `flatbuffers` package
(jax.export's serialisation; one warning line), `fn` is lowered and compiled as usual; an entry
that cannot be read gives one warning line and is exported again. The exported program computes
what `fn` does: the same StableHLO, compiled by the same XLA (the MJX engine's results are
bit-identical either way, tests/test_exported.py).
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import threading

import jax

from mjx_sim import files

FOLDER = "exported"
SUFFIX = ".jaxexport"
_PACKAGE = os.path.dirname(os.path.abspath(__file__))
_warned: set = set()


_registered: list = []
_register_lock = threading.Lock()


def _register() -> None:
    """The engines' pytrees (flax struct dataclasses without static fields) as jax.export can
    serialise them; once per process (the dataset compiles its engines from several threads,
    and jax refuses a second registration)."""
    from mjx_sim import rollout

    with _register_lock:
        if _registered:
            return
        for cls in (rollout.Plan, rollout.Result):
            jax.export.register_pytree_node_serialization(
                cls, serialized_name=f"{cls.__module__}.{cls.__name__}",
                serialize_auxdata=_no_auxdata, deserialize_auxdata=lambda _: ())
        _registered.append(True)


def _no_auxdata(aux) -> bytes:
    if aux != ():
        raise ValueError(f"cannot serialise a pytree node with static fields {aux!r}")
    return b""


@functools.cache
def source_digest() -> str:
    """sha256 over the names and bytes of this package's Python files (the traced code)."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(_PACKAGE)):
        if name.endswith(".py"):
            with open(os.path.join(_PACKAGE, name), "rb") as f:
                h.update(name.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


@functools.cache
def _can_serialise() -> bool:
    try:
        import flatbuffers  # noqa: F401
    except ImportError:
        return False
    return True


ENV = "MJX_SIM_EXPORTED"  # "1": on, "0": off; unset: on where the backend is a CPU


def enabled() -> bool:
    """Whether programs are kept: `MJX_SIM_EXPORTED` if set ("1" or "0"), else on a CPU only.
    On a GPU they are off by default: with them on, the paper grid's dataset stage stalled on
    an H200 compiling the arm planner after its engines (2026-12-24; the planner now compiles
    without autotuning, which timed kernels on a device busy simulating: a candidate cause,
    not yet measured), and what they save there is not yet measured."""
    value = os.environ.get(ENV)
    if value is None:
        return jax.default_backend() == "cpu"
    if value not in ("0", "1"):
        raise ValueError(f"{ENV} must be 0 or 1, not {value!r}")
    return value == "1"


def default_folder() -> str | None:
    """DIR/exported under the compilation cache DIR; None where the cache is off, JAX runs
    over several processes (their programs span every process's devices), or `enabled()` is
    false."""
    cache = jax.config.jax_compilation_cache_dir
    if not cache or jax.process_count() > 1 or not enabled():
        return None
    return os.path.join(cache, FOLDER)


def key(args, *parts) -> str:
    """The entry's name: a hash of parts, args' shapes and what else the program depends on."""
    import jaxlib
    import mujoco

    devices = jax.devices()
    shapes = jax.tree.map(lambda a: (tuple(a.shape), str(a.dtype)), args)
    what = (parts, jax.tree.structure(args), jax.tree.leaves(shapes), jax.__version__,
            jaxlib.__version__, mujoco.__version__, source_digest(), jax.default_backend(),
            devices[0].device_kind, len(devices), str(jax.config.jax_default_matmul_precision),
            bool(jax.config.jax_enable_x64))
    return hashlib.sha256(repr(what).encode()).hexdigest()[:32]


def _warn_once(what: str, message: str) -> None:
    """One warning line per kind of trouble (`what`) in a process."""
    if what not in _warned:
        _warned.add(what)
        print(f"warning: {message}", file=sys.stderr)


def _load(path: str):
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except FileNotFoundError:
        return None
    except OSError as e:
        _warn_once("read", f"cannot read the exported program {path} ({e.strerror or e}); "
                   "exporting it again")
        return None
    try:
        return jax.export.deserialize(bytearray(blob))
    except Exception as e:  # a truncated or foreign file: any parse error
        _warn_once("parse", f"unreadable exported program {path} ({type(e).__name__}); "
                   "exporting it again")
        return None


def compile(fn, args, *parts, folder: str | None = None):
    """fn (a jax.jit function of one pytree) compiled for args' shapes (a pytree of arrays or
    ShapeDtypeStructs): through its exported program under `folder` (default
    `default_folder()`) where there is one, else `fn.lower(args).compile()`. parts: what
    else the traced program depends on (hashable, with a stable repr). Returns a callable of
    a pytree like args."""
    folder = default_folder() if folder is None else folder
    if folder is not None and not _can_serialise():
        _warn_once("flatbuffers", "jax.export cannot serialise programs without the "
                   "flatbuffers package; each run traces and lowers them again")
        folder = None
    if folder is None:
        return fn.lower(args).compile()
    _register()
    path = os.path.join(folder, key(args, *parts) + SUFFIX)
    exp = _load(path)
    if exp is None:
        exp = jax.export.export(fn)(args)
        try:
            files.atomic_write(path, lambda f: f.write(exp.serialize()))
        except OSError as e:
            _warn_once("write", f"cannot write the exported program {path} "
                       f"({e.strerror or e}); a later run traces it again")
    return jax.jit(exp.call).lower(args).compile()
