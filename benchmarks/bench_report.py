"""Shared by the benchmark scripts: write a report as JSON (run as scripts, so imported by name)."""

import json
import os


def write_json(report: dict, path: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {path}")
