"""Runs and interactions sharded over devices (mjx_sim.devices): same results as on one device.

The device count is fixed when jax starts, so the multi-device checks run this file as a script
in two subprocesses at once (4 host devices, 1 host device), which save their results for the
tests here to compare. Results are bit-identical across device counts, padding included, when
every device holds as many runs per call (the sweep's chunk); otherwise they agree to float32
rounding. Bit-identity needed one change: optax.adam divides by the scalar bias correction,
which XLA's single-device compile rewrites into a product with its reciprocal and its
multi-device (SPMD) compile does not; `im.minibatch.adam` writes the products itself (with
optax.adam, 4-device and 1-device results agreed only to float32 rounding).
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

N_POOL, IN, OUT = 64, 13, 5
XLA_FLAGS = "--xla_force_host_platform_device_count={} --xla_cpu_use_fusion_emitters=false"


def _explorer_setup():
    import jax.numpy as jnp

    from im.config import ExplorationConfig
    from im.exploration import make_explorer

    cfg = ExplorationConfig(steps=3, k=4, initial_samples=8, hidden=8, n_regions=2, theta=2)
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (N_POOL, IN)).astype(np.float32)
    y = np.tanh(x @ rng.normal(size=(IN, OUT))).astype(np.float32)
    region = (x[:, 0] > 0.5).astype(np.int32)
    test = rng.uniform(size=N_POOL) < 0.2
    return make_explorer(cfg, IN, OUT), jnp.asarray(x), jnp.asarray(y), region, test


def _run_inputs(n, region, test):
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.key(1), n)
    regions = jnp.asarray(np.stack([(region + i) % 2 for i in range(n)]))
    tests = jnp.asarray(np.stack([np.roll(test, i) for i in range(n)]))
    return keys, regions, tests


def _flat(tree, prefix):
    """{name: numpy array} of a pytree's leaves (typed PRNG keys as their raw data)."""
    import jax

    out = {}
    for path, a in jax.tree_util.tree_leaves_with_path(tree):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a = jax.random.key_data(a)
        out[prefix + jax.tree_util.keystr(path)] = np.asarray(a)
    return out


def _helper_fn(key, x):
    """A per-element function with a scan, a typed key and a closed-over constant."""
    import jax
    import jax.numpy as jnp

    table = jnp.arange(4.0)

    def body(c, t):
        return c * 0.5 + t, c

    c, ys = jax.lax.scan(body, x, table)
    return {"value": c + jax.random.uniform(key, ()), "trace": ys,
            "index": jnp.round(x).astype(jnp.int32) * 2}


def _explore_parts_results():
    """The sweep's path (experiments.pipeline) with a chunk of 4 runs per device, at a width
    (hidden 64) where a device's share of runs changes XLA's float32 rounding (splitting each
    call of 4 runs over 4 devices changed both methods' MSE here): 5 runs of two methods make
    3 calls of 4 (the last padded) on one device, 1 call of 16 on four."""
    import dataclasses

    from experiments import pipeline
    from im.config import ExplorationConfig

    rng = np.random.default_rng(3)
    n = 96
    scaled = tuple(rng.random((n, d)).astype(np.float32) for d in (8, 5, 5))
    pool = pipeline.Pool(np.arange(n), *scaled, scaled)
    cfg = dataclasses.replace(ExplorationConfig(), steps=3, k=4, initial_samples=8, hidden=64,
                              n_regions=2, theta=2)
    labels = {m: rng.integers(0, 2, (5, n)) for m in ("latent", "random")}
    tests = rng.random((5, n)) < 0.2
    res = pipeline.explore_methods(cfg, pool, labels, tests, pipeline.RunKeys(0), "s", chunk=4)
    return {f"parts[{m}.{f}]": np.asarray(v) for m, d in res.items() for f, v in d.items()}


def worker(n_devices: int, out: str):
    """Runs in a subprocess with `n_devices` host devices; saves the results to `out` (npz)."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec

    from im import exploration
    from mjx_sim import devices

    assert len(jax.devices()) == n_devices
    explorer, x, y, region, test = _explorer_setup()
    res = {}
    for n in (6, 3):
        keys, regions, tests = _run_inputs(n, region, test)
        res |= _flat(exploration.run_many(explorer, keys, x, y, regions, tests), f"runs{n}")
    res |= _explore_parts_results()
    if n_devices == 4:
        keys, regions, tests = _run_inputs(6, region, test)
        # 2 devices x 2 runs per call, two calls (the second padded): same runs per device as
        # 4 devices x 2 (6 runs padded to 8)
        res |= _flat(exploration.run_many(explorer, keys, x, y, regions, tests, chunk=4,
                                          devices=jax.devices()[:2]), "runs6_2dev")
        # the compiled chunk really is split over the 4 devices
        mesh = devices.runs_mesh()
        k, r, t = devices.pad_batch((keys, regions, tests), 8)
        eps = jnp.full((8,), explorer.cfg.epsilon)
        # the test rows by region, as run_many passes them
        rows = jnp.asarray(exploration.evaluation_rows(t, regions=np.asarray(r),
                                                       n_regions=explorer.cfg.n_regions))
        th = jnp.full((8,), explorer.cfg.theta, jnp.int32)
        leak = jnp.zeros((8,))
        window = jnp.tile(exploration.window_setting(explorer.cfg), (8, 1))
        raw = exploration._sharded_run(explorer.run, mesh)(k, x, y, r, t, eps, rows, th, None,
                                                           leak, None, window)
        mse = raw[1].mse
        assert mse.sharding.spec == PartitionSpec("runs") and len(mse.sharding.device_set) == 4
        assert [s.data.shape[0] for s in mse.addressable_shards] == [2, 2, 2, 2]
        # the padding rows repeat the first run
        np.testing.assert_array_equal(np.asarray(mse[6:]), np.asarray(mse[:1]).repeat(2, 0))
        # the helper the MJX engine uses, against a plain jit(vmap)
        run = devices.jit_sharded_batch(lambda b: _helper_fn(b["key"], b["x"]), mesh)
        plain = jax.jit(jax.vmap(_helper_fn))
        for n in (6, 3, 4, 1):
            batch = {"key": jax.random.split(jax.random.key(2), n),
                     "x": jnp.linspace(-2.0, 3.0, n)}
            res |= _flat(run(batch), f"helper{n}")
            res |= _flat(plain(batch["key"], batch["x"]), f"plain{n}")
        compiled = run.lower(batch).compile()  # the dataset stage's ahead-of-time path
        res |= _flat(compiled(batch), "helper1_aot")
    np.savez(out, **res)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Both subprocesses, run concurrently (each compiles its own programs)."""
    tmp = tmp_path_factory.mktemp("sharding")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = {}
    for n in (4, 1):
        env = dict(os.environ, XLA_FLAGS=XLA_FLAGS.format(n), JAX_PLATFORMS="cpu")
        procs[n] = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "worker", str(n), str(tmp / f"{n}.npz")],
            cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = {}
    for n, p in procs.items():
        log, _ = p.communicate(timeout=600)
        assert p.returncode == 0, log[-4000:]
        out[n] = dict(np.load(tmp / f"{n}.npz"))
    return out


def _compare(a, b, prefix):
    names = sorted(k for k in a if k.startswith(prefix + "["))
    assert names and names == sorted(k for k in b if k.startswith(prefix + "["))
    for k in names:
        assert a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bit for bit, floats included


def _agree(a, b, prefix):
    """Integer fields (regions chosen, counts, keys) bit for bit; floats to float32 rounding."""
    names = sorted(k for k in a if k.startswith(prefix + "["))
    assert names and names == sorted(k for k in b if k.startswith(prefix + "["))
    for k in names:
        assert a[k].shape == b[k].shape, k
        if np.issubdtype(a[k].dtype, np.floating):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-8, err_msg=k)
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow  # about 45 s: four host devices in a subprocess
@pytest.mark.parametrize("n_runs", [6, 3])  # 6: not a multiple of 4; 3: fewer than the devices
def test_four_devices_match_one_device(results, n_runs):
    """Without a chunk a device's share of the runs depends on the device count (here 2 or 1
    runs against all on one device), and so may XLA's float32 rounding: on a 2-core AMD EPYC
    host (2026-12-17) 3 runs, one a device, differed from one device in 3 of 48 values of
    Adam's first moment by 1 ulp, where other hosts gave the same bits. The bit-for-bit
    guarantee is for equal shares (the tests below)."""
    four, one = results[4], results[1]
    _agree(four, one, f"runs{n_runs}")
    assert four[f"runs{n_runs}[1].mse"].shape == (n_runs, 3)


@pytest.mark.slow  # shares the subprocesses of the tests above
def test_the_sweeps_chunked_exploration_is_bit_identical_on_four_devices(results):
    """With a chunk every device runs one device's program: the same bits at hidden 64, where
    splitting one call's runs over the devices changes the float32 rounding."""
    _compare(results[4], results[1], "parts")


@pytest.mark.slow  # about 45 s: four host devices in a subprocess
def test_multi_device_results_are_bit_identical(results):
    """2 devices (chunked, padded) and 4 devices (padded), 2 runs per device: bit for bit."""
    four = results[4]
    names = [k for k in four if k.startswith("runs6[")]
    for k in names:
        np.testing.assert_array_equal(four[k], four[k.replace("runs6", "runs6_2dev")], err_msg=k)


@pytest.mark.slow  # shares the four-device subprocess of the tests above
@pytest.mark.parametrize("n", [6, 3, 4, 1])
def test_sharded_batch_helper_matches_vmap(results, n):
    four = results[4]
    for name in ("['index']", "['trace']", "['value']"):
        a, b = four[f"helper{n}{name}"], four[f"plain{n}{name}"]
        assert a.shape[0] == n
        np.testing.assert_array_equal(a, b, err_msg=name)
    np.testing.assert_array_equal(four["helper1['value']"], four["helper1_aot['value']"])


def test_padding_helpers():
    import jax
    import jax.numpy as jnp

    from mjx_sim import devices

    assert [devices.padded_size(n, 4) for n in (0, 1, 3, 4, 5, 8, 9)] == [0, 4, 4, 4, 8, 8, 12]
    assert devices.padded_size(7, 1) == 7
    for bad in ((-1, 4), (3, 0)):
        with pytest.raises(ValueError):
            devices.padded_size(*bad)
    keys = jax.random.split(jax.random.key(0), 3)
    tree = {"k": keys, "x": jnp.arange(6.0).reshape(3, 2), "i": jnp.array([5, 6, 7])}
    padded = devices.pad_batch(tree, 5)
    assert devices.batch_size(padded) == 5
    np.testing.assert_array_equal(padded["i"], [5, 6, 7, 5, 5])
    np.testing.assert_array_equal(padded["x"][3:], np.tile([0.0, 1.0], (2, 1)))
    np.testing.assert_array_equal(jax.random.key_data(padded["k"][4]),
                                  jax.random.key_data(keys[0]))
    assert devices.pad_batch(tree, 3) is tree  # nothing to pad
    back, want = _flat(devices.unpad(padded, 3), ""), _flat(tree, "")
    for k in want:
        np.testing.assert_array_equal(back[k], want[k])
    with pytest.raises(ValueError):
        devices.pad_batch(tree, 2)  # smaller than the batch
    with pytest.raises(ValueError):
        devices.pad_batch({"x": jnp.zeros((0, 2))}, 4)  # nothing to repeat
    with pytest.raises(ValueError):
        devices.batch_size({"a": jnp.zeros(3), "b": jnp.zeros(4)})
    with pytest.raises(ValueError):
        devices.runs_mesh([])
    with pytest.raises(ValueError):
        devices.sharded_vmap(lambda a: a, devices.runs_mesh(), in_axes=(1,))
    mesh = devices.runs_mesh()
    assert mesh.axis_names == ("runs",) and mesh.size == len(jax.devices())
    assert devices.maybe_initialize_distributed(False) is False


if __name__ == "__main__" and sys.argv[1:2] == ["worker"]:
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from mjx_sim import xla_flags

    xla_flags.set_cpu_flags()

    worker(int(sys.argv[2]), sys.argv[3])


@pytest.mark.slow  # about 90 s: the smoke preset up to its adaptive regions, in a subprocess
def test_adaptive_regions_on_two_cpu_devices_do_not_deadlock(tmp_path):
    """The adaptive refit once called LAPACK (eigh), whose CPU kernel waits on the thread pool
    it runs on: sharded over two CPU devices the smoke sweep hung there."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_cpu_use_fusion_emitters=false")
    r = subprocess.run([sys.executable, "-m", "experiments.sweep", "--preset", "smoke", "--out",
                        str(tmp_path / "s"), "--cpu-devices", "2", "--only", "adaptive_regions",
                        "--until", "explore", "--no-progress", "--no-compile-cache"],
                       cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "explore adaptive_regions/adaptive" in r.stdout
