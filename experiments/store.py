"""The sweep directory: atomic files, stage records, and the guard against mixing two sweeps.

Every file is written to a temporary name in its folder and renamed into place
(`mjx_sim.files`, whose writers this module passes on to the experiments), so a crash
(even `kill -9`) leaves either the old file or the new one, never half of one. A stage's outputs
count as done only once its record `<name>.stage.json` exists with the hash of the stage's config;
the record is written last. Nothing here reads pickles: npz files are opened with
allow_pickle=False.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from mjx_sim.files import atomic_write, save_figure, write_json, write_text  # noqa: F401

SWEEP_FORMAT = 1
MANIFEST = "sweep.json"


class SweepError(RuntimeError):
    """A problem with the sweep's inputs or directory, reported in one line."""


def read_json(path: str):
    with open(path) as f:
        return json.load(f)


def write_npz(path: str, arrays: dict) -> str:
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def read_npz(path: str) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def device_name() -> str:
    import jax

    dev = jax.devices()[0]
    return f"{dev.platform}:{dev.device_kind} x{jax.device_count()}"


def stage_records(root: str) -> dict:
    """Every stage record under root: {relative name: record}, leaving out the sweeps nested
    in it (a folder with its own manifest, e.g. the physics study's variants)."""
    out = {}
    for folder, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if not os.path.exists(os.path.join(folder, d, MANIFEST))]
        for f in sorted(files):
            if f.endswith(".stage.json"):
                rel = os.path.relpath(os.path.join(folder, f), root)[: -len(".stage.json")]
                try:
                    out[rel] = read_json(os.path.join(folder, f))
                except (OSError, ValueError):
                    continue
    return dict(sorted(out.items()))


class SweepDir:
    """DIR of one sweep. `claim` refuses a directory that holds another preset's or seed's
    results (or anything that is not a sweep); stage records say what is done."""

    def __init__(self, root: str):
        self.root = os.fspath(root)

    def path(self, *parts) -> str:
        return os.path.join(self.root, *parts)

    def claim(self, preset: str, seed: int) -> None:
        manifest = self.path(MANIFEST)
        if os.path.exists(manifest):
            try:
                m = read_json(manifest)
            except (OSError, ValueError) as e:
                raise SweepError(f"{manifest} is unreadable ({e}); use another --out") from None
            if (m.get("preset"), m.get("seed"), m.get("format")) != (preset, seed, SWEEP_FORMAT):
                raise SweepError(
                    f"{self.root} holds another sweep (preset {m.get('preset')!r}, seed "
                    f"{m.get('seed')}, format {m.get('format')}); use another --out")
            return
        if os.path.isdir(self.root) and os.listdir(self.root):
            raise SweepError(f"{self.root} is not empty and holds no {MANIFEST}: not a sweep "
                             f"directory; use another --out")
        write_json(manifest, {"preset": preset, "seed": seed, "format": SWEEP_FORMAT,
                              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})

    def note(self, **fields) -> None:
        """Merge `fields` into the manifest (after `claim`): e.g. the `--set` overrides of the
        latest invocation."""
        manifest = self.path(MANIFEST)
        write_json(manifest, {**read_json(manifest), **fields})

    def _record(self, name: str) -> str:
        return self.path(f"{name}.stage.json")

    def recorded(self, name: str) -> bool:
        """Whether stage `name` has a record here (finished with some config)."""
        return os.path.isfile(self._record(name))

    def done(self, name: str, key: str, files=()) -> dict | None:
        """The record of stage `name` if it finished with config hash `key` and its files exist."""
        rec = self._record(name)
        if not os.path.exists(rec):
            return None
        try:
            r = read_json(rec)
        except (OSError, ValueError):
            return None
        if r.get("key") != key:
            return None
        if not all(os.path.exists(self.path(f)) for f in r.get("files", files)):
            return None
        return r

    def finish(self, name: str, key: str, files, seconds: float, **info) -> dict:
        """Record a stage as done (last, after its files): hash, files, compute seconds, the
        device that computed it."""
        r = {"key": key, "files": list(files), "seconds": seconds, "device": device_name(),
             **info,
             "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        write_json(self._record(name), r)
        return r

    def forget(self, name: str) -> None:
        """Drop a stage's record first when it is redone, so a crash mid-way is not 'done'."""
        rec = self._record(name)
        if os.path.exists(rec):
            os.unlink(rec)


# an experiment's results, {method: {field: array}}, as one flat npz and back
def flatten(res: dict) -> dict:
    return {f"{m}__{k}": v for m, r in res.items() for k, v in r.items()}


def unflatten(arrays: dict) -> dict:
    out: dict = {}
    for k, v in arrays.items():
        m, field = k.split("__", 1)
        out.setdefault(m, {})[field] = v
    return out


def check_finite(res: dict, experiment: str, variant: str, seed: int, log) -> list:
    """Runs whose MSE curve holds NaN/inf: reported (id, seed) and returned; the statistics
    leave them out."""
    bad = []
    for m, r in res.items():
        for run in np.flatnonzero(~np.isfinite(r["mse"]).all(axis=1)):
            bad.append({"method": m, "run": int(run), "seed": seed})
    if bad:
        log(f"WARNING {experiment}/{variant}: {len(bad)} runs diverged (NaN/inf MSE), left out "
            f"of the statistics: " + ", ".join(f"{b['method']} run {b['run']}" for b in bad[:10])
            + f" (seed {seed})")
    return bad
