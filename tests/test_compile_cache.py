"""The persistent compilation cache: a second process reuses it; bad directories only warn."""

import os
import subprocess
import sys

from mjx_sim import compile_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# one jitted program, compiled under the cache; prints how many compiles the cache answered
PROGRAM = """
import sys
import jax, jax.numpy as jnp
from jax import monitoring
from experiments.sweep import CompileClock
from mjx_sim import compile_cache
hits = []
monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
print("cache:", compile_cache.enable(sys.argv[1]))
x = jax.device_put(jnp.ones((32, 32)))
mark = CompileClock.mark()
jax.jit(lambda x: jnp.sin(x) @ x.T + jnp.cos(x).sum())(x).block_until_ready()
tally = CompileClock.since(mark)
print("hits:", len(hits))
print("tally:", tally.cache_hits, tally.cache_misses, tally.programs)
"""


def _run(cache, **env):
    env = {k: v for k, v in os.environ.items() if k != compile_cache.MIN_COMPILE_S_ENV} | env
    r = subprocess.run([sys.executable, "-c", PROGRAM, str(cache)], cwd=ROOT, text=True,
                       capture_output=True, env=dict(env, PYTHONPATH=ROOT))
    assert r.returncode == 0, r.stderr
    out = dict(line.split(": ", 1) for line in r.stdout.splitlines() if ": " in line)
    return out, [line for line in r.stderr.splitlines() if line.strip()]


def test_a_second_process_reuses_the_cache_and_corrupt_entries_warn_once(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _run(cache)
    assert first["cache"] == str(cache) and first["hits"] == "0"
    assert first["tally"] == "0 1 1"  # the sweep's clock: one program, written to the cache
    entries = [p for p in cache.iterdir() if not p.name.startswith(".")]
    assert entries  # a program compiled in milliseconds is kept
    second, _ = _run(cache)
    assert int(second["hits"]) >= 1
    assert second["tally"] == "1 0 1"  # read back: still one program, now a hit
    for p in entries:
        p.write_bytes(b"not a compiled program")
    third, err = _run(cache)
    assert third["hits"] == "0"
    assert len(err) == 1 and "unreadable entries" in err[0], err


def test_small_programs_are_stored_unless_jaxs_threshold_is_set(tmp_path):
    """The test's program compiles in well under a second: stored by default (the test above:
    JAX's own default would skip it), not under JAX's variable set to 5 s."""
    _run(tmp_path / "threshold", **{compile_cache.MIN_COMPILE_S_ENV: "5"})
    assert not [p for p in (tmp_path / "threshold").iterdir() if not p.name.startswith(".")]


def test_unwritable_directory_warns_once_and_runs_without(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert compile_cache.enable(str(blocker / "cache")) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be written" in err[0], err


def test_directory_resolution(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.resolve() == str(tmp_path / "latent_im" / "jax")
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.resolve() == str(tmp_path / "mine")
    assert compile_cache.resolve(str(tmp_path / "flag")) == str(tmp_path / "flag")
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.resolve() is None
    assert compile_cache.resolve(str(tmp_path / "flag"), enabled=False) is None
