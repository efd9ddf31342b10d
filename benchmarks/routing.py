"""Routing of test rows by their inputs (`latent.routing`): the scikit-learn k-d tree on the
host against the JAX brute force on the device, on a pool shaped as the paper's.

The pool: every (object, action) of a dataset grid (`--dataset`, the paper's 46,656 rows), or
a synthetic grid of the paper's shape (36 objects x 1,296 actions); each object gets a fixed
random 8-D code (a stand-in for its CAE code: the distances, and so the ties, keep the grid's
structure) beside its 5-D action, min-max scaled like the models' inputs. Each run holds its
own test rows (the preset's test fraction) and region labels (the nearest of 5 random centres,
as regions cut the input space). Times: the whole `route_tests` of every run per engine; JAX's
first call (compile and run) and a second (run only). Both engines' labels are compared
under the quantised metric (identical by construction) and under the raw inputs (levels 0), and
the quantised metric's labels against the raw inputs' (scikit-learn's).

    python benchmarks/routing.py --runs 200 --out results/bench/routing.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
from bench_report import write_json  # noqa: E402


def paper_shaped_inputs(dataset: str | None, seed: int = 0) -> np.ndarray:
    """[N, 13] float32 inputs in [0, 1]: a per-object code and the action of every row."""
    rng = np.random.default_rng(seed)
    if dataset:
        from mjx_sim import dataset as ds

        data = ds.load(dataset)
        objects, actions = np.asarray(data.image_index), np.asarray(data.action, np.float64)
    else:  # 36 objects x (6 radii x 72 directions x 3 gripper states)
        objects = np.repeat(np.arange(36), 1296)
        r, phi, g = np.meshgrid(np.linspace(0.26, 0.31, 6), np.linspace(0, 2 * np.pi, 72,
                                endpoint=False), np.arange(3), indexing="ij")
        one = np.stack([r.ravel(), np.cos(phi.ravel()), np.sin(phi.ravel()), g.ravel(),
                        np.zeros(r.size)], axis=1)
        actions = np.tile(one, (36, 1))
    codes = rng.uniform(size=(int(objects.max()) + 1, 8))[objects]
    x = np.concatenate([codes, actions], axis=1)
    lo, span = x.min(axis=0), np.ptp(x, axis=0)
    return ((x - lo) / np.where(span > 0, span, 1.0)).astype(np.float32)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="runs routed (methods x runs)")
    parser.add_argument("--dataset", default=None, help="a dataset grid (default: synthetic)")
    parser.add_argument("--test-fraction", type=float, default=0.2)
    parser.add_argument("--neighbours", type=int, default=15)
    parser.add_argument("--out", default="results/bench/routing.json")
    args = parser.parse_args(argv)
    if args.runs < 1 or not 0 < args.test_fraction < 1:
        parser.error("--runs must be >= 1 and --test-fraction in (0, 1)")

    import jax

    from latent.routing import RoutingConfig, route_tests_jax, route_tests_sklearn

    x = paper_shaped_inputs(args.dataset)
    rng = np.random.default_rng(1)
    tests = rng.uniform(size=(args.runs, len(x))) < args.test_fraction
    centres = rng.uniform(size=(args.runs, 5, x.shape[1]))
    labels = np.stack([np.argmin(((x[:, None] - c[None]) ** 2).sum(-1), axis=1)
                       for c in centres])
    cfg = RoutingConfig(neighbours=args.neighbours)

    t0 = time.perf_counter()
    by_sklearn = route_tests_sklearn(labels, tests, x, cfg)
    sklearn_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    route_tests_jax(labels, tests, x, cfg)
    jax_first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    by_jax = route_tests_jax(labels, tests, x, cfg)
    jax_s = time.perf_counter() - t0
    raw = RoutingConfig(neighbours=args.neighbours, levels=0)
    raw_sklearn = route_tests_sklearn(labels, tests, x, raw)
    raw_differ = int((raw_sklearn != route_tests_jax(labels, tests, x, raw)).sum())
    n_test = int(tests.sum())
    result = {
        "device": jax.devices()[0].device_kind, "platform": jax.default_backend(),
        "runs": args.runs, "pool": len(x), "test_rows": n_test,
        "inputs": "dataset" if args.dataset else "synthetic", "neighbours": args.neighbours,
        "levels": cfg.levels, "sklearn_s": sklearn_s, "jax_s": jax_s,
        "jax_first_s": jax_first_s,
        "labels_differing": int((by_sklearn != by_jax).sum()),
        "raw_labels_differing": raw_differ,
        "quantised_vs_raw_differing": int((by_sklearn != raw_sklearn).sum())}
    write_json(result, args.out)
    print(f"routing {args.runs} runs x {n_test // args.runs:,} test rows of {len(x):,}: "
          f"sklearn {sklearn_s:.1f} s, jax {jax_s:.2f} s (first call, compile included: "
          f"{jax_first_s:.1f} s); labels differing {result['labels_differing']} "
          f"(raw inputs: {raw_differ})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
