"""JAX's persistent compilation cache: compiled programs kept on disk between processes, so that
a second run of a preset (another output directory, the same shapes) skips most compiles.

The directory, first found: an entry point's `--compile-cache DIR`; the environment variable
LATENT_IM_COMPILE_CACHE; $XDG_CACHE_HOME/latent_im/jax (default ~/.cache/latent_im/jax).
`--no-compile-cache`, or the variable set to "off", runs without it. Every program is stored,
the small ones too: JAX's default keeps only programs that took at least a second to compile
(`jax_persistent_cache_min_compile_time_secs`), which left a warm run compiling each small
program again (a sweep has about a hundred; the smoke sweep's cache holds 105 entries, 4.4 MB).
The environment variable JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS, where set, is JAX's and
is left to rule. The cache is keyed by JAX on the program, the jax/jaxlib versions, the device
and the XLA flags: a cache shared by machines or versions only misses.

A directory that cannot be written gives one warning line and the run goes on without the
cache; unreadable (corrupt) entries give one warning line and are compiled again.
"""

from __future__ import annotations

import os
import sys
import warnings

ENV = "LATENT_IM_COMPILE_CACHE"
MIN_COMPILE_S_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"  # JAX's own
OFF = ("off", "none", "0", "false")
_CORRUPT = "Error reading persistent compilation cache entry"


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "latent_im", "jax")


def resolve(path: str | None = None, enabled: bool = True) -> str | None:
    """The cache directory to use, or None when switched off."""
    if not enabled:
        return None
    if path is None:
        path = os.environ.get(ENV)
        if path is not None and path.strip().lower() in OFF:
            return None
    return os.path.abspath(os.path.expanduser(path or default_dir()))


def _writable(path: str) -> str | None:
    """None if `path` can hold the cache, else why not."""
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".probe-{os.getpid()}")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        return e.strerror or str(e)
    return None


def _warn_once_on_corrupt_entries(path: str) -> None:
    """JAX warns (two lines) for every unreadable entry and compiles it again; say it once."""
    shown = warnings.showwarning
    said = []

    def show(message, category, filename, lineno, file=None, line=None):
        if _CORRUPT in str(message):
            if not said:
                said.append(True)
                print(f"warning: the compilation cache {path} holds unreadable entries; "
                      f"those programs are compiled again", file=sys.stderr)
            return
        shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show


def enable(path: str | None = None, enabled: bool = True) -> str | None:
    """Switch JAX's persistent compilation cache on (before the first compile); returns its
    directory, or None when it is off or cannot be written (then one warning line)."""
    folder = resolve(path, enabled)
    if folder is None:
        return None
    why = _writable(folder)
    if why is not None:
        print(f"warning: the compilation cache {folder} cannot be written ({why}); running "
              f"without it", file=sys.stderr)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
    if MIN_COMPILE_S_ENV not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    _warn_once_on_corrupt_entries(folder)
    return folder


def add_arguments(parser) -> None:
    """--compile-cache DIR and --no-compile-cache, for an entry point's parser."""
    parser.add_argument("--compile-cache", metavar="DIR", default=None,
                        help=f"JAX's persistent compilation cache (default: ${ENV}, else "
                             f"{default_dir()})")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="run without the persistent compilation cache")


def from_args(args) -> str | None:
    return enable(args.compile_cache, not args.no_compile_cache)
