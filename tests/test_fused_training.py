"""The fused training kernel (im/fused_training.py) against the XLA minibatch loop it replaces.

On the CPU the kernel runs in Pallas' interpreter: the same kernel code, so a wrong gradient,
mask, shuffle or Adam step shows here. That it also lowers for CUDA (to Triton IR) is checked
without a GPU; its speed is the business of benchmarks/experimental/update_cost.py and
benchmarks/exploration_scan.py.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from im import fused_training, local_models
from im.config import ExplorationConfig
from im.exploration import make_explorer
from im.synthetic import synthetic_pool

IN, OUT, N = 13, 5, 300
CFG = ExplorationConfig(steps=6, hidden=32, initial_samples=16, k=8, theta=3, n_regions=3,
                        batch_size=16)


@pytest.fixture(scope="module")
def data():
    x, y = synthetic_pool(N, CFG.n_regions)[:2]
    buffer = np.random.default_rng(1).integers(0, N, CFG.buffer_size).astype(np.int32)
    return x, y, jnp.asarray(buffer)


@pytest.fixture(autouse=True)
def full_precision():
    # the XLA side's matmuls in full float32, like the kernel's under this setting
    with jax.default_matmul_precision("highest"):
        yield


def trainers(**changes):
    cfg = dataclasses.replace(CFG, **changes)
    init, _, _, xla = local_models.make_local_models(cfg, IN, OUT)
    _, _, _, fused = local_models.make_local_models(
        dataclasses.replace(cfg, train_kernel="fused"), IN, OUT)
    return init, xla, fused


def max_abs_diff(a, b):
    return max(float(jnp.max(jnp.abs(u - v))) for u, v in
               zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@pytest.mark.parametrize("changes", [
    {},  # the paper's: ReLU, Adam
    {"activation": "linear", "optimizer": "sgd", "learning_rate": 0.05},
    {"max_batches_per_epoch": 2},
    {"fused_moments_in_memory": True},
    {"fused_hidden_chunk": 16, "fused_moments_in_memory": True},  # 32 hidden: two chunks
    {"fused_hidden_chunk": 16, "activation": "linear"},
])
def test_fused_matches_xla_loop(data, changes):
    x, y, buffer = data
    init, xla, fused = trainers(**changes)
    params, opt = init(jax.random.key(0))
    key = jax.random.key(1)

    # compiled once each; the count is traced
    calls = [jax.jit(lambda p, o, c, train=train: train(p, o, 1, x, y, buffer, c, key, 3))
             for train in (xla, fused)]

    def both(count):
        return tuple(call(params, opt, count) for call in calls)

    for count in (0, 5, 16, 37):  # none, a partial minibatch, exactly one, several
        a, b = both(count)
        assert jax.tree.structure(a) == jax.tree.structure(b)
        assert max_abs_diff(a, b) < 1e-6, (changes, count)
        if changes.get("optimizer", "adam") == "adam":  # the optimiser's count: each update
            np.testing.assert_array_equal(a[1].count, b[1].count)
        moved = max_abs_diff(a[0], (params, opt)[0])
        assert (moved > 1e-4) == (count > 0)  # it trained (or did nothing, with no data)
    # every other region bit for bit as it was
    a, b = both(37)
    for r in (0, 2):
        assert all(jax.tree.leaves(jax.tree.map(
            lambda u, v, r=r: bool(jnp.array_equal(u[r], v[r])), (params, opt), b)))


def test_fused_under_vmap_matches_per_run(data):
    """vmap over runs turns into the kernel's grid, one program per run, each its own count."""
    x, y, buffer = data
    init, xla, fused = trainers()
    runs = 3
    keys = jax.random.split(jax.random.key(2), runs)
    params, opt = jax.vmap(init)(keys)
    counts = jnp.array([3, 40, 0], jnp.int32)
    region = jnp.array([0, 2, 1], jnp.int32)
    buffers = jnp.stack([buffer, jnp.roll(buffer, 7), buffer[::-1]])

    def batched(train):
        return jax.jit(jax.vmap(lambda p, o, r, b, c, k: train(p, o, r, x, y, b, c, k, 2)))(
            params, opt, region, buffers, counts, keys)

    assert max_abs_diff(batched(xla), batched(fused)) < 1e-6


@pytest.mark.slow  # about 10 s
def test_scan_with_fused_kernel_matches():
    """The whole exploration (init, scan of steps) with the fused kernel: the same choices and,
    to float rounding, the same errors as with the XLA loop."""
    pool = synthetic_pool(N, CFG.n_regions, seed=3)
    out = {}
    for kernel in ("xla", "fused"):
        explorer = make_explorer(dataclasses.replace(CFG, train_kernel=kernel), IN, OUT)
        out[kernel] = jax.jit(explorer.run)(jax.random.key(4), *pool)
    (_, rec_x, init_x), (_, rec_f, init_f) = out["xla"], out["fused"]
    np.testing.assert_array_equal(rec_x.region, rec_f.region)
    np.testing.assert_array_equal(rec_x.n_used, rec_f.n_used)
    np.testing.assert_allclose(rec_f.mse, rec_x.mse, rtol=1e-4)
    np.testing.assert_allclose(init_f, init_x, rtol=1e-5)


@pytest.mark.parametrize("in_memory, chunk", [(False, None), (True, 128)])
def test_lowers_for_cuda_as_one_program_per_run(in_memory, chunk):
    """Without a GPU: the vmapped kernel lowers to one Triton custom call whose grid is the run
    axis, with the pool passed once (not once per run), at the paper's sizes."""
    cfg = ExplorationConfig(train_kernel="fused", fused_moments_in_memory=in_memory,
                            fused_hidden_chunk=chunk)
    init, _, _, _ = local_models.make_local_models(cfg, IN, OUT)
    train = fused_training.make_fused_train(cfg, IN, OUT, interpret=False)
    runs, pool = 4, 1000
    keys = jax.random.split(jax.random.key(0), runs)
    params, opt = jax.vmap(init)(keys)
    x, y = jnp.zeros((pool, IN)), jnp.zeros((pool, OUT))
    fn = jax.jit(jax.vmap(lambda p, o, r, b, c, k: train(p, o, r, x, y, b, c, k, cfg.epochs)))
    args = (params, opt, jnp.zeros(runs, jnp.int32),
            jnp.zeros((runs, cfg.buffer_size), jnp.int32), jnp.full(runs, 100, jnp.int32), keys)
    exported = jax.export.export(fn, platforms=["cuda"], disabled_checks=[
        jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(*args)
    text = exported.mlir_module()
    calls = [line for line in text.splitlines()
             if "xla.gpu.triton" in line and "custom_call" in line]
    assert len(calls) == 1
    assert f"grid_x = {runs} : i32" in calls[0]
    assert f"tensor<{pool}x16xf32>" in calls[0]  # the padded pool, unbatched
    assert f"tensor<{runs}x16x512xf32>" in calls[0]  # each run's padded first layer


@pytest.mark.parametrize("changes, message", [
    ({"batch_size": 20}, "power of two"),
    ({"batch_size": 8}, "power of two"),
    ({"optimizer": "rmsprop"}, "supports optimizer"),
])
def test_fused_rejects_what_it_does_not_cover(changes, message):
    cfg = dataclasses.replace(CFG, train_kernel="fused", **changes)
    with pytest.raises(ValueError, match=message):
        local_models.make_local_models(cfg, IN, OUT)


def test_a_jax_without_pallas_triton_backend_is_a_clear_error(monkeypatch):
    """JAX 0.11 deprecates Pallas' Triton backend: where a JAX lacks it, asking for the fused
    kernel is one clear error that names the XLA loop, not an ImportError from inside."""
    import builtins
    import sys

    real_import = builtins.__import__

    def without_triton(name, *args, **kwargs):
        if name == "jax.experimental.pallas" and "triton" in (args[2] or ()):
            raise ImportError("cannot import name 'triton'")
        return real_import(name, *args, **kwargs)

    import im

    monkeypatch.delitem(sys.modules, "im.fused_training", raising=False)
    monkeypatch.delattr(im, "fused_training", raising=False)
    monkeypatch.setattr(builtins, "__import__", without_triton)
    with pytest.raises(ValueError, match="train_kernel='xla'"):
        local_models.make_local_models(dataclasses.replace(CFG, train_kernel="fused"), IN, OUT)


def test_config_checks_train_kernel():
    with pytest.raises(ValueError, match="train_kernel"):
        ExplorationConfig(train_kernel="triton")
    with pytest.raises(ValueError, match="fused_num_warps"):
        ExplorationConfig(fused_num_warps=6)
    for chunk in (24, 8):
        with pytest.raises(ValueError, match="fused_hidden_chunk"):
            ExplorationConfig(fused_hidden_chunk=chunk)
