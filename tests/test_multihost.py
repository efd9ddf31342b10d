"""Two JAX processes on this machine stand in for two hosts (`jax.distributed`, CPU, gloo).

What broke the sweep's `--distributed` run before (docs/multi_host.md): reading memory stats of
`jax.devices()[0]`, which is the other process's device on process 1, and orbax refusing to save
host-local jax.Arrays across processes (the CAE checkpoint), and numpy region models of
adaptive regions, which a multi-process jit refuses. Each worker saves a checkpoint,
overwrites it, restores it and gathers a sharded exploration result; the test compares both.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # about 25 s: two JAX processes
def test_two_processes_checkpoint_and_explore(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    port = _free_port()
    procs = []
    for i in range(2):
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i),
                   JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                   XLA_FLAGS="--xla_force_host_platform_device_count=1")
        procs.append(subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "worker", str(tmp_path)], cwd=root,
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    for p in procs:
        log, _ = p.communicate(timeout=300)
        assert p.returncode == 0, log[-4000:]
    out = [json.load(open(tmp_path / f"worker{i}.json")) for i in range(2)]
    for o in out:
        assert o["restored"] == [10.0, 11.0, 12.0, 13.0]  # the overwritten values
        assert o["metadata"] == {"version": 2}
        assert o["peak"] is None  # CPU does not track it; the point is that it does not raise
    # both processes hold every run's result (all-gathered), and the same one
    assert len(out[0]["mse"]) == 3
    np.testing.assert_array_equal(out[0]["mse"], out[1]["mse"])
    # adaptive regions' numpy region models reach the multi-process program
    assert len(out[0]["mse_adaptive"]) == 4
    np.testing.assert_array_equal(out[0]["mse_adaptive"], out[1]["mse_adaptive"])
    # the checkpoint directory holds one checkpoint, no leftovers of the swap
    assert sorted(os.listdir(tmp_path / "ckpt_parent")) == ["ckpt"]


def _worker(folder: str) -> None:
    from mjx_sim import devices

    assert devices.maybe_initialize_distributed(True)
    import dataclasses

    import jax
    import jax.numpy as jnp

    from experiments.sweep import peak_device_bytes
    from im.config import ExplorationConfig
    from im.exploration import make_explorer, region_model, run_many
    from latent import checkpoint
    from latent.clustering import ClusterParams

    assert jax.process_count() == 2 and len(jax.devices()) == 2
    path = os.path.join(folder, "ckpt_parent", "ckpt")
    checkpoint.save(path, {"w": jnp.arange(4.0)}, {"version": 1})
    checkpoint.save(path, {"w": jnp.arange(4.0) + 10}, {"version": 2}, overwrite=True)
    restored, meta = checkpoint.restore(path, {"w": jax.ShapeDtypeStruct((4,), jnp.float32)})
    # three runs over the two processes' devices (padded to four), gathered to both
    cfg = dataclasses.replace(ExplorationConfig(), n_regions=2, steps=2, hidden=8, k=4,
                              initial_samples=8, epochs=1, initial_epochs=1, theta=1)
    key = jax.random.key(0)
    x = jax.random.uniform(key, (64, 3))
    y = jnp.sin(x[:, :2])
    region = (x[:, 0] > 0.5).astype(jnp.int32)
    test = jnp.arange(64) % 5 == 0
    keys = jax.random.split(key, 3)
    _, rec, _ = run_many(make_explorer(cfg, 3, 2), keys, x, y, jnp.stack([region] * 3),
                         jnp.stack([test] * 3))
    # adaptive regions: each run's region model as numpy arrays, as the sweep builds them
    adaptive = dataclasses.replace(cfg, steps=4, regions_mode="adaptive", refit_period=2,
                                   split_min_points=16)
    points = np.asarray(x[:, :2])
    r = np.asarray(region)
    clusters = ClusterParams(
        np.log(np.bincount(r, minlength=2) / len(r)).astype(np.float32),
        np.stack([points[r == k].mean(axis=0) for k in range(2)]).astype(np.float32),
        np.stack([np.eye(2, dtype=np.float32) * 4.0] * 2))
    one = region_model(points, clusters, adaptive.region_slots)
    # four runs: no padding, which would have turned them into jax arrays
    models = jax.tree.map(lambda a: np.stack([np.asarray(a)] * 4), one)
    _, rec_adaptive, _ = run_many(make_explorer(adaptive, 3, 2), jax.random.split(key, 4), x,
                                  y, jnp.stack([region] * 4), jnp.stack([test] * 4),
                                  region_models=models)
    with open(os.path.join(folder, f"worker{jax.process_index()}.json"), "w") as f:
        json.dump({"restored": np.asarray(restored["w"]).tolist(), "metadata": meta,
                   "peak": peak_device_bytes(), "mse": np.asarray(rec.mse).tolist(),
                   "mse_adaptive": np.asarray(rec_adaptive.mse).tolist()}, f)


if __name__ == "__main__" and sys.argv[1:2] == ["worker"]:
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    _worker(sys.argv[2])
