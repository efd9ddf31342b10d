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
from experiments.compile_clock import CompileClock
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


def test_untuned_programs_compile_with_the_option_and_nest_inside_other_traces(monkeypatch):
    """`xla_flags.jit_untuned`: at the top level the program compiles with UNTUNED's options
    (an unknown option there is an error, so they reach XLA); inside jit, vmap and eval_shape,
    where JAX refuses compiler options on a nested jit, it is a plain jit, with equal results."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pytest

    from mjx_sim import xla_flags

    def f(x):
        return jnp.sin(x) @ x.T

    untuned = xla_flags.jit_untuned(f)
    x = jnp.arange(12.0).reshape(3, 4)
    want = np.asarray(jax.jit(f)(x))
    np.testing.assert_array_equal(np.asarray(untuned(x)), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda a: untuned(a))(x)), want)
    np.testing.assert_array_equal(np.asarray(jax.vmap(untuned)(x[None]))[0], want)
    assert jax.eval_shape(untuned, x).shape == (3, 3)
    assert untuned.__name__ == "f" and untuned.lower(x).compile() is not None
    monkeypatch.setattr(xla_flags, "UNTUNED", {"no_such_option_anywhere": 1})
    bogus = xla_flags.jit_untuned(f)
    with pytest.raises(Exception, match="no_such_option_anywhere"):
        bogus(x)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda a: bogus(a))(x)), want)
