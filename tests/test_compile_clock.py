"""The compile clock: programs, phases and threads tallied from JAX's monitoring events."""

import threading

import numpy as np
import pytest

from experiments.compile_clock import CompileClock, covered_seconds, program_name


def test_compile_clock_counts_programs_and_host_arrays_put_on_the_device_compile_none():
    """A new program's trace, lower and compile are tallied under its name; a host array
    through jax.device_put compiles none, through jnp.asarray one per shape (why the pipeline
    puts its arrays); another thread's compiles count, and `keep` picks threads and times."""
    import jax
    import jax.numpy as jnp

    clock = CompileClock
    x = np.arange(5 * 3 * 11, dtype=np.float32).reshape(5, 3, 11)  # a shape no other test uses

    def triple_plus_one(a):
        return a * 3.0 + 1.0

    mark = clock.mark()
    f = jax.jit(triple_plus_one)
    f(x)
    first = clock.since(mark)
    assert first.programs == 1 and set(first.by_name) == {"triple_plus_one"}
    assert first.seconds == pytest.approx(first.by_name["triple_plus_one"]) and first.seconds > 0
    assert first.seconds == pytest.approx(sum(first.phases.values()))
    assert set(first.phases) == {"trace", "lower", "compile"} and first.phases["compile"] > 0
    # one thread's phases (trace, lower, compile) follow each other: their wall time is at most
    # their sum
    assert 0 < first.wall_seconds <= first.seconds + 1e-6
    f(x)
    jax.device_put(x)
    assert clock.since(mark).programs == 1
    jnp.asarray(x)
    assert clock.since(mark).programs == 2
    # another thread's compile counts for everyone, and `keep` picks the threads and times
    mark = clock.mark()
    worker = threading.Thread(target=lambda: jax.jit(triple_plus_one)(x[:2]))
    worker.start()
    worker.join()
    me = threading.get_ident()
    assert clock.since(mark).programs == 1
    assert clock.since(mark, keep=lambda thread, at: thread == me).programs == 0
    assert clock.since(mark, keep=lambda thread, at: thread == worker.ident).programs == 1
    assert clock.since(mark, keep=lambda thread, at: at < 0).programs == 0


def test_covered_seconds_is_the_length_of_a_union_of_intervals():
    assert covered_seconds([]) == 0.0
    assert covered_seconds([(0.0, 2.0), (1.0, 3.0), (5.0, 6.0)]) == pytest.approx(4.0)  # overlap
    assert covered_seconds([(0.0, 10.0), (2.0, 3.0), (4.0, 5.0)]) == pytest.approx(10.0)  # nested
    assert covered_seconds([(3.0, 4.0), (0.0, 1.0)]) == pytest.approx(2.0)  # any order


def test_program_name_is_one_name_across_jax_events():
    assert program_name("jit(run)") == program_name("jit_run") == program_name("run") == "run"
    assert program_name(None) == "?"
