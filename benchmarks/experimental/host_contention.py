"""The CAE's training with and without a busy Python thread beside it, as in a sweep where the
CAE trains while the dataset stage traces its engines (pure Python, holding the GIL).

Two ways of running the same epochs (one step each, the paper's 36 images in batches of 32):
`fit_cae` (an epoch is one program, run up to `fit.EPOCHS_IN_FLIGHT` ahead of the host), and
the host-synchronous loop it replaced, rebuilt from public pieces (per epoch: fold_in, the
order, the step, the mean, each dispatched from Python, then the loss read back). Each is timed
alone and beside a thread that runs Python bytecode until it is stopped; every timing is taken
after a warm-up that compiles every program, and the final parameters of both ways are compared
bit for bit. Also timed: starting the C engine's worker pool (one worker per CPU) for the 12
cylinder models, alone and beside the busy thread.

  python benchmarks/experimental/host_contention.py --out results/bench/host_contention.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
import time

_BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(_BENCH), _BENCH]  # the repository and bench_report

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_report import write_json  # noqa: E402

from latent import cae  # noqa: E402
from latent.cae.fit import fit_cae  # noqa: E402


class BusyThread:
    """A thread running Python bytecode (so holding the GIL most of the time) while inside."""

    def __enter__(self):
        self._stop = threading.Event()

        def spin():
            x = 0
            while not self._stop.is_set():
                for i in range(1000):
                    x += i * i

        self._thread = threading.Thread(target=spin, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def host_synchronous_fit(images, cfg: cae.CAEConfig):
    """The epochs as a Python loop of small dispatches with the loss read after each epoch."""
    trainer = cae.make_cae_trainer(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    init_key, train_key = jax.random.split(key)
    state = trainer.init(init_key, images[:1])
    x = jnp.asarray(images)
    b = min(cfg.batch_size, len(images))
    for epoch in range(cfg.epochs):
        k = jax.random.fold_in(train_key, epoch)
        order = jax.random.permutation(k, len(images))[:b]
        state, loss = trainer.train_step(state, x[order])
        float(jnp.mean(jnp.stack([loss])))
    return state


def timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t0, out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench/host_contention.json")
    parser.add_argument("--epochs", type=int, default=None,
                        help="default: 100 at the paper's width on an accelerator, 150 at a "
                             "narrow width (16, 8, 8 channels, 32 px) on a CPU")
    args = parser.parse_args(argv)
    gpu = jax.default_backend() != "cpu"
    cfg = (cae.CAEConfig() if gpu else
           cae.CAEConfig(channels=(16, 8, 8), image_size=32, code_dim=8, batch_size=32))
    cfg = dataclasses.replace(cfg, epochs=args.epochs or (100 if gpu else 150))
    images = np.random.default_rng(0).uniform(
        0.0, 0.1, (36, cfg.image_size, cfg.image_size)).astype(np.float32)
    ways = {"fit_cae": lambda: fit_cae(images, cfg, progress=False)[0],
            "host_synchronous": lambda: host_synchronous_fit(images, cfg)}
    warm = dataclasses.replace(cfg, epochs=2)
    fit_cae(images, warm, progress=False)
    host_synchronous_fit(images, warm)
    for fn in ways.values():  # the epoch keys' program is compiled per epoch count
        fn()
    rows, states = [], {}
    for way, fn in ways.items():
        for beside in (False, True):
            if beside:
                with BusyThread():
                    seconds, state = timed(fn)
            else:
                seconds, state = timed(fn)
            states[way] = state
            rows.append({"what": "cae", "way": way, "beside_busy_thread": beside,
                         "epochs": cfg.epochs, "seconds": seconds,
                         "epoch_ms": 1e3 * seconds / cfg.epochs})
            print(f"  CAE {way:17s} {'beside' if beside else 'alone ':6s}: {seconds:6.2f} s "
                  f"({1e3 * seconds / cfg.epochs:.1f} ms an epoch)")
    same = jax.tree.all(jax.tree.map(lambda u, v: bool(jnp.array_equal(u, v)),
                                     states["fit_cae"].params,
                                     states["host_synchronous"].params))
    print(f"  the same parameters bit for bit: {same}")
    rows += pool_rows()
    write_json({"device": jax.devices()[0].device_kind, "platform": jax.default_backend(),
                "cpu_count": os.cpu_count(), "cae": dataclasses.asdict(cfg),
                "same_parameters": bool(same), "rows": rows}, args.out)


def pool_rows() -> list[dict]:
    from mjx_sim import c_engine, dataset, rollout, scene

    configs = dataset.StageConfigs()  # the paper's
    values = scene.object_size_values(configs.scene.objects, "cylinder",
                                      configs.dataset.n_object_values)
    models = dataset.object_models(configs, "cylinder", values)
    ctl = rollout.control(models[0], configs.scene, configs.action, configs.rollout)
    rows = []
    for beside in (False, True):
        runner = c_engine.Runner(models, ctl)
        if beside:
            with BusyThread():
                seconds, _ = timed(runner.start)
        else:
            seconds, _ = timed(runner.start)
        runner.close()
        rows.append({"what": "c_engine_pool_start", "workers": runner.workers,
                     "models": len(models), "beside_busy_thread": beside, "seconds": seconds})
        print(f"  C engine pool of {runner.workers} {'beside' if beside else 'alone ':6s}: "
              f"{seconds:.2f} s")
    return rows


if __name__ == "__main__":
    main()
