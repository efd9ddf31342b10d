"""Shared by the benchmark scripts: write a report as JSON (run as scripts, so imported by name)."""

import json
import os


def peak_device_bytes():
    """The process's peak device memory so far (None where the backend does not track it, e.g.
    CPU). JAX cannot reset the peak, so a benchmark reads it after each phase."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def write_json(report: dict, path: str) -> None:
    report.setdefault("peak_device_bytes", peak_device_bytes())
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {path}")
