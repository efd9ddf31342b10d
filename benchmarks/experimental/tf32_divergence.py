"""How far TF32's rounding alone moves the local models' trained parameters, emulated on a CPU.

On an H100 (2026-12-15, `update_cost.py`, TF32) the fused kernel's trained parameters differed
from the XLA loop's by up to 7.6e-2 after 500 Adam updates over 200 runs, against 6.6e-7 at full
float32 on the CPU. Both sides round matmul operands to TF32 (10 mantissa bits), but each its own
way (Triton's dot and cuBLAS's), and training amplifies any difference. This script trains the
same models as update_cost.py (`local_models.train` under jit(vmap), paper sizes, the same
synthetic pool, buffers, counts and keys) three times on the CPU:

- float32: plain matmuls;
- tf32_rne: every matmul of the forward and backward pass with both operands rounded to TF32,
  round to nearest even, products summed in float32;
- tf32_trunc: the same with the operands truncated instead (another TF32 conversion),

and reports the largest parameter differences between them, beside the parameters' own size.
If the two TF32 emulations differ by about as much as the GPU's two sides did, rounding alone
explains that difference. An emulation: a GPU's TF32 units may also sum in another order.

  python benchmarks/experimental/tf32_divergence.py --runs 200 \
      --out results/bench/tf32_divergence.json
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

_BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(_BENCH), _BENCH]  # the repository and bench_report

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_report import training_inputs, write_json  # noqa: E402

from im import local_models  # noqa: E402
from im.config import ExplorationConfig  # noqa: E402
from im.synthetic import synthetic_pool  # noqa: E402

TF32_DROPPED_BITS = 13  # float32 keeps 23 mantissa bits, TF32 10


def to_tf32(x, mode: str):
    """x (float32) with its mantissa cut to TF32's 10 bits: "rne" rounds to nearest even,
    "trunc" drops the low bits."""
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    low = jnp.uint32((1 << TF32_DROPPED_BITS) - 1)
    if mode == "rne":
        odd = (bits >> TF32_DROPPED_BITS) & jnp.uint32(1)
        bits = bits + (low >> 1) + odd
    return jax.lax.bitcast_convert_type(bits & ~low, jnp.float32)


def tf32_matmul(mode: str):
    """A dense layer's dot_general (x[..., k] . w[k, n]) with TF32 operands in the forward
    pass and in both products of its backward pass, summed in float32."""

    @jax.custom_vjp
    def matmul(x, w):
        return jnp.matmul(to_tf32(x, mode), to_tf32(w, mode),
                          precision=jax.lax.Precision.HIGHEST)

    def fwd(x, w):
        return matmul(x, w), (x, w)

    def bwd(res, g):
        x, w = res
        xr, wr, gr = to_tf32(x, mode), to_tf32(w, mode), to_tf32(g, mode)
        hi = jax.lax.Precision.HIGHEST
        gx = jnp.matmul(gr, wr.T, precision=hi)
        gw = jnp.matmul(xr.reshape(-1, x.shape[-1]).T, gr.reshape(-1, g.shape[-1]),
                        precision=hi)
        return gx, gw

    matmul.defvjp(fwd, bwd)
    return matmul


@contextlib.contextmanager
def dense_matmuls_in_tf32(mode: str):
    """Flax's Dense calls jax.lax.dot_general at apply time: swapped for the emulation while
    the training function is traced (this process only)."""
    original = jax.lax.dot_general
    matmul = tf32_matmul(mode)

    def dot_general(lhs, rhs, dimension_numbers, *args, **kwargs):
        (contract_l, contract_r), (batch_l, batch_r) = dimension_numbers
        if (tuple(contract_l), tuple(contract_r)) != ((lhs.ndim - 1,), (0,)) or batch_l \
                or batch_r or rhs.ndim != 2:
            raise NotImplementedError(f"only x[..., k] . w[k, n], got {dimension_numbers}")
        return matmul(lhs, rhs)

    jax.lax.dot_general = dot_general
    try:
        yield
    finally:
        jax.lax.dot_general = original


def train_all(runs: int, count: int, epochs: int, pool, mode: str | None):
    """The trained parameters of `runs` runs (update_cost.py's inputs), with the dense
    layers' matmuls as `mode` says (None: plain float32)."""
    cfg = ExplorationConfig()
    init, _, _, train = local_models.make_local_models(cfg, 13, 5)
    x, y = pool
    buffers, counts, keys = training_inputs(runs, count, x.shape[0], cfg.buffer_size)
    params, opt = jax.vmap(init)(keys)
    fn = jax.jit(jax.vmap(lambda p, o, b, c, k: train(p, o, 0, x, y, b, c, k, epochs)))
    with dense_matmuls_in_tf32(mode) if mode else contextlib.nullcontext():
        compiled = fn.lower(params, opt, buffers, counts, keys).compile()
    return jax.block_until_ready(compiled(params, opt, buffers, counts, keys))[0]


def max_abs_diff(a, b) -> float:
    return max(float(jnp.max(jnp.abs(u - v)))
               for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--count", type=int, default=3200,
                        help="interactions in the trained region (update_cost.py's default)")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--pool", type=int, default=46656)
    parser.add_argument("--out", default="results/bench/tf32_divergence.json")
    args = parser.parse_args(argv)
    if min(args.runs, args.count, args.epochs) < 1:
        parser.error("--runs, --count and --epochs must be at least 1")
    jax.config.update("jax_default_matmul_precision", "highest")
    pool = synthetic_pool(args.pool, ExplorationConfig().n_regions)[:2]
    trained, seconds = {}, {}
    for mode in (None, "rne", "trunc"):
        t0 = time.perf_counter()
        trained[mode or "float32"] = train_all(args.runs, args.count, args.epochs, pool, mode)
        seconds[mode or "float32"] = time.perf_counter() - t0
    names = {"float32": "float32", "rne": "tf32_rne", "trunc": "tf32_trunc"}
    trained = {names[k]: v for k, v in trained.items()}
    pairs = [("float32", "tf32_rne"), ("float32", "tf32_trunc"), ("tf32_rne", "tf32_trunc")]
    diffs = {f"{a} vs {b}": max_abs_diff(trained[a], trained[b]) for a, b in pairs}
    scale = max(float(jnp.max(jnp.abs(leaf))) for leaf in jax.tree.leaves(trained["float32"]))
    batches = -(-args.count // ExplorationConfig().batch_size)
    print(f"{args.runs} runs, region of {args.count}, {args.epochs} epochs "
          f"({batches * args.epochs} updates), largest |parameter| {scale:.3f}")
    print(f"{'pair':>24} {'max |diff|':>10}")
    for name, d in diffs.items():
        print(f"{name:>24} {d:>10.1e}")
    write_json({"device": jax.devices()[0].device_kind, "runs": args.runs,
                "count": args.count, "epochs": args.epochs,
                "updates": batches * args.epochs, "max_abs_param": scale,
                "max_abs_diff": diffs, "seconds": {names[k]: v for k, v in seconds.items()},
                "gpu_reference": "update_cost.py on an H100 2026-12-15, TF32: fused kernel vs "
                "XLA loop 7.6e-2 at 200 runs, 2.3e-2 at 1 run"}, args.out)


if __name__ == "__main__":
    main()
