"""Writing files atomically: a temporary file in the same folder, flushed to disk, then renamed
over the target, so that a reader (or a crash) sees the old file or the new one, never a part.
Every package writes its files through here."""

from __future__ import annotations

import json
import os
import tempfile


def atomic_write(path, write) -> str:
    """Call write(binary file) into a temporary file beside `path`, then rename it to `path`
    (its folder is created); on any error the temporary file is removed. Returns the path."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path, obj) -> str:
    return atomic_write(path, lambda f: f.write(
        (json.dumps(obj, indent=1, allow_nan=True) + "\n").encode()))


def write_text(path, text: str) -> str:
    return atomic_write(path, lambda f: f.write(text.encode()))


def write_figure(fig, path, dpi: int = 120) -> str:
    """A matplotlib figure as `path`, in the format its extension names (png without one)."""
    fmt = os.path.splitext(os.fspath(path))[1][1:] or "png"
    return atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=dpi))


def save_figure(fig, stem: str, formats=("png", "pdf"), dpi: int = 120) -> list[str]:
    """A matplotlib figure as stem.<format> for each format, each written atomically."""
    return [write_figure(fig, f"{stem}.{fmt}", dpi) for fmt in formats]
