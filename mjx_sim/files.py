"""Writing files atomically: a temporary file in the same folder, flushed to disk, then renamed
over the target, so that a reader (or a crash) sees the old file or the new one, never a part.
Every package writes its files through here."""

from __future__ import annotations

import contextlib
import contextvars
import json
import os
import tempfile

FIGURE_FORMATS = ("png", "pdf", "svg")
DEFAULT_FIGURE_FORMATS = ("png", "pdf")
_formats = contextvars.ContextVar("figure_formats", default=DEFAULT_FIGURE_FORMATS)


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


def save_figure(fig, stem: str, formats=None, dpi: int = 120) -> list[str]:
    """A matplotlib figure as stem.<format> for each format, each written atomically; formats
    None: the current `figure_formats` (png and pdf unless set)."""
    formats = _formats.get() if formats is None else formats
    return [write_figure(fig, f"{stem}.{fmt}", dpi) for fmt in formats]


@contextlib.contextmanager
def figure_formats(formats):
    """Within the block, `save_figure` writes these formats by default (e.g. ("png",): a
    PDF costs more than its PNG to draw)."""
    formats = check_figure_formats(formats)
    token = _formats.set(formats)
    try:
        yield formats
    finally:
        _formats.reset(token)


def check_figure_formats(formats) -> tuple[str, ...]:
    """formats as a tuple; ValueError unless a non-empty list of FIGURE_FORMATS with png."""
    formats = (formats,) if isinstance(formats, str) else tuple(formats)
    unknown = [f for f in formats if f not in FIGURE_FORMATS]
    if unknown or "png" not in formats:
        raise ValueError(f"figure formats must include png (the report shows PNGs) and be "
                         f"among {', '.join(FIGURE_FORMATS)}; got {list(formats)}")
    return formats
