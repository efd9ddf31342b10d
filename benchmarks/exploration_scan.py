"""Exploration-scan throughput: many runs of the IM loop as one vmapped, jitted scan.

Synthetic pool of the paper's shapes (46,656 interactions, 13 inputs, 5 outputs, 5 regions,
20% test) until the real latent stage exists. Compile time is reported apart.

  python benchmarks/exploration_scan.py --runs 200 --steps 400 --out results/bench/scan.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from im.config import ExplorationConfig  # noqa: E402
from im.exploration import make_explorer  # noqa: E402


def synthetic_pool(n, n_regions, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, (n, 13)).astype(np.float32)
    y = np.tanh(x @ rng.normal(size=(13, 5))).astype(np.float32)
    region = np.minimum((x[:, 0] * n_regions).astype(np.int32), n_regions - 1)
    test = rng.uniform(size=n) < 0.2
    return jnp.asarray(x), jnp.asarray(y), jnp.asarray(region), jnp.asarray(test)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--pool", type=int, default=46656)
    parser.add_argument("--max-batches", type=int, default=None)
    parser.add_argument("--out", default="results/bench/scan.json")
    args = parser.parse_args(argv)
    cfg = dataclasses.replace(ExplorationConfig(), steps=args.steps,
                              max_batches_per_epoch=args.max_batches)
    pool = synthetic_pool(args.pool, cfg.n_regions)
    run = jax.jit(jax.vmap(make_explorer(cfg, 13, 5).run, in_axes=(0, None, None, None, None)))
    keys = jax.random.split(jax.random.key(0), args.runs)
    t0 = time.perf_counter()
    compiled = run.lower(keys, *pool).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, rec, initial = jax.block_until_ready(compiled(keys, *pool))
    run_s = time.perf_counter() - t0
    report = {"device": jax.devices()[0].device_kind, "runs": args.runs, "steps": args.steps,
              "pool": args.pool, "max_batches_per_epoch": args.max_batches,
              "compile_s": compile_s, "run_s": run_s, "per_run_s": run_s / args.runs,
              "initial_mse": float(jnp.mean(initial)),
              "final_mse": float(jnp.mean(rec.mse[:, -1]))}
    print(json.dumps(report, indent=1))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
