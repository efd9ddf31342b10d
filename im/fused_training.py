"""The local models' training loop as one fused GPU kernel (Pallas, Triton backend).

Why: under jit(vmap) over runs, `local_models.train`'s XLA minibatch loop costs about 140 us per
lock-step update at 200 runs on an H100 (2026-12-14), against about 52 us for one run: every
update is a loop iteration of several kernel launches, and every run's model and Adam moments go
through GPU memory at each of them. Here one program per run (vmap over runs becomes the kernel's
grid) does a whole `train` call, every epoch and minibatch, with the trained region's parameters
and moments as the kernel's loop-carried values from the first update to the last (registers;
what spills goes to cached local memory).

The same algorithm as `local_models.train`: the same shuffle per epoch (computed outside the
kernel from the same keys), the same masked last minibatch, the same loss and its gradient
(written out by hand: 13 -> hidden -> 5, ReLU or linear), the same Adam, its bias corrections
computed outside by the same expression. Not bit-identical: the matmuls' summation order differs
(and so does TF32 where the matmul precision allows it). tests/test_fused_training.py checks it
against the XLA loop in Pallas' interpreter on the CPU and that it lowers for CUDA.

How it runs (`ExplorationConfig.fused_*`): warps per program; Adam's moments on chip or read and
written through GPU memory at every update; the hidden layer whole or in chunks, so that the
[batch, hidden] temporaries shrink (benchmarks/experimental/fused_kernel_resources.py counts
the registers and spills of each). The same values either way, to float rounding.

Shapes are padded to what Triton needs (powers of two, matmul sides of at least 16): inputs 13
-> 16, outputs 5 -> 16, the minibatch must be a power of two of at least 16. Padded inputs,
targets and parameters are zero and stay zero (their gradients are zero), so padding changes no
value.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from im import minibatch
from im.config import ExplorationConfig
from im.minibatch import ADAM_B1, ADAM_B2, ADAM_EPS

# Triton's smallest matmul side; tensor shapes must be powers of two
MIN_MATMUL_SIDE = 16
# matmul precisions (jax_default_matmul_precision) under which the kernel's matmuls are full
# float32 (Triton's "ieee"); any other setting allows TF32
FULL_PRECISION = ("highest", "float32", "high")


def _pow2(n: int, least: int = MIN_MATMUL_SIDE) -> int:
    p = least
    while p < n:
        p *= 2
    return p


def check_fusable(cfg: ExplorationConfig) -> None:
    """Clear errors for the settings the fused kernel does not cover."""
    if cfg.optimizer not in ("adam", "sgd"):
        raise ValueError(f"train_kernel='fused' supports optimizer 'adam' or 'sgd', got "
                         f"{cfg.optimizer!r}")
    b = cfg.batch_size
    if b < MIN_MATMUL_SIDE or b & (b - 1):
        raise ValueError(f"train_kernel='fused' needs batch_size a power of two >= "
                         f"{MIN_MATMUL_SIDE}, got {b}")


def _matmul(a, b, contract, precision):
    """a @ b contracting a's axis contract[0] with b's axis contract[1] (2-D, no batch)."""
    return jax.lax.dot_general(a, b, ((contract[:1], contract[1:]), ((), ())),
                               precision=precision, preferred_element_type=jnp.float32)


def make_fused_train(cfg: ExplorationConfig, in_dim: int, out_dim: int,
                     interpret: bool | None = None):
    """`local_models.make_local_models(...)`'s train, as one Pallas kernel per call.

    train(params, opt_state, r, x_all, y_all, buffer_r[cap], count_r, key, epochs)
      -> (params, opt_state), region r's model trained, every other region's untouched.
    interpret: run the kernel in Pallas' interpreter (None: wherever the default backend is not a
    GPU, so that CPU tests run the same kernel code).
    """
    check_fusable(cfg)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    batch, hidden = cfg.batch_size, cfg.hidden
    in_p, out_p, hid_p = _pow2(in_dim), _pow2(out_dim), _pow2(hidden)
    relu = cfg.activation == "relu"
    use_adam = cfg.optimizer == "adam"
    lr = cfg.learning_rate
    layout = _ParamLayout(in_dim, out_dim, hidden, in_p, out_p, hid_p)
    n_state = 12 if use_adam else 4  # (w1, b1, w2, b2) and, with Adam, both moments of each
    # Adam's moments read and written through GPU memory at every update (with a barrier) instead
    # of held on chip with the parameters: less register pressure, more memory traffic
    moments_in_memory = use_adam and cfg.fused_moments_in_memory
    # the hidden layer in chunks of `chunk` units: every [batch, hidden] temporary shrinks to
    # [batch, chunk] (the first layer is recomputed in the backward pass instead of kept)
    chunk = min(cfg.fused_hidden_chunk or hid_p, hid_p)  # a power of two >= 16 (config)
    n_chunks = hid_p // chunk
    hidden_slices = [pl.ds(c * chunk, chunk) for c in range(n_chunks)]
    # each parameter leaf's pieces as (leaf, index into its ref): w1 and w2 by hidden chunk
    pieces = ([(0, (slice(None), h)) for h in hidden_slices] + [(1, (h,)) for h in hidden_slices]
              + [(2, (h, slice(None))) for h in hidden_slices] + [(3, (slice(None),))])
    # the loop-carried values as (ref, index): the parameters' pieces, then (on chip) both
    # moments' pieces (refs 4-7 and 8-11); with the moments in memory they are updated in place
    # (aliased in to out) instead
    groups = (0,) if moments_in_memory or not use_adam else (0, 4, 8)
    carried = [(g + leaf, i) for g in groups for leaf, i in pieces]

    def make_kernel(epochs: int, stride: int, max_updates: int):
        def kernel(n_batches_ref, inv_c_ref, rows_ref, x_ref, y_ref, *refs):
            in_refs, out_refs = refs[:n_state], refs[n_state:]
            precision = (jax.lax.Precision.HIGHEST if _full_precision()
                         else jax.lax.Precision.DEFAULT)
            n_batches = n_batches_ref[0]

            def minibatch(e, b, state):
                params = state[:len(pieces)]
                w1, b1 = params[:n_chunks], params[n_chunks:2 * n_chunks]
                w2, b2 = params[2 * n_chunks:3 * n_chunks], params[-1]
                idx = rows_ref[pl.ds(e * stride + b * batch, batch)]
                valid = idx >= 0
                safe = jnp.maximum(idx, 0)
                xb = x_ref[safe, :]  # [batch, in_p], gathered from the pool
                yb = y_ref[safe, :]
                weight = valid.astype(jnp.float32)

                def first_layer(c):
                    z1 = _matmul(xb, w1[c], (1, 0), precision) + b1[c][None, :]
                    return z1, (jnp.maximum(z1, 0.0) if relu else z1)

                kept = [first_layer(c) for c in range(n_chunks)] if n_chunks == 1 else None
                pred = b2[None, :]
                for c in range(n_chunks):
                    _, h = kept[c] if kept else first_layer(c)
                    pred = pred + _matmul(h, w2[c], (1, 0), precision)
                # loss = sum_i w_i mean_j (pred - y)_ij^2 / max(sum_i w_i, 1)
                scale = weight * (2.0 / out_dim) / jnp.maximum(jnp.sum(weight), 1.0)
                d_pred = (pred - yb) * scale[:, None]
                g_w1, g_b1, g_w2 = [], [], []
                for c in range(n_chunks):
                    z1, h = kept[c] if kept else first_layer(c)  # recomputed: fewer registers
                    g_w2.append(_matmul(h, d_pred, (0, 0), precision))  # [chunk, out_p]
                    d_h = _matmul(d_pred, w2[c], (1, 1), precision)  # [batch, chunk]
                    d_z1 = jnp.where(z1 > 0.0, d_h, 0.0) if relu else d_h
                    g_w1.append(_matmul(xb, d_z1, (0, 0), precision))  # [in_p, chunk]
                    g_b1.append(jnp.sum(d_z1, axis=0))
                grads = (*g_w1, *g_b1, *g_w2, jnp.sum(d_pred, axis=0))
                if not use_adam:
                    return tuple(p + g * -lr for p, g in zip(params, grads, strict=True))
                u = e * n_batches + b
                inv_c1, inv_c2 = inv_c_ref[u], inv_c_ref[max_updates + u]
                if moments_in_memory:
                    mus = [out_refs[4 + leaf][i] for leaf, i in pieces]
                    nus = [out_refs[8 + leaf][i] for leaf, i in pieces]
                else:
                    mus, nus = state[len(pieces):2 * len(pieces)], state[2 * len(pieces):]
                new_p, new_mu, new_nu = [], [], []
                for p, g, m, v in zip(params, grads, mus, nus, strict=True):
                    # minibatch.adam's arithmetic, operation for operation
                    m = (1 - ADAM_B1) * g + ADAM_B1 * m
                    v = (1 - ADAM_B2) * (g * g) + ADAM_B2 * v
                    step = (m * inv_c1) / (jnp.sqrt(v * inv_c2) + ADAM_EPS) * -lr
                    new_p.append(p + step)
                    new_mu.append(m)
                    new_nu.append(v)
                if not moments_in_memory:
                    return (*new_p, *new_mu, *new_nu)
                for (leaf, i), m, v in zip(pieces, new_mu, new_nu, strict=True):
                    out_refs[4 + leaf][i] = m
                    out_refs[8 + leaf][i] = v
                if not interpret:
                    # the next update's threads may read what other threads of the program
                    # wrote: __syncthreads makes the block's global writes visible
                    pl_triton.debug_barrier()
                return tuple(new_p)

            def epoch(e, state):
                return jax.lax.fori_loop(0, n_batches, lambda b, s: minibatch(e, b, s), state)

            state = tuple(in_refs[ref][i] for ref, i in carried)
            state = jax.lax.fori_loop(0, epochs, epoch, state)
            for (ref, i), value in zip(carried, state, strict=True):
                out_refs[ref][i] = value

        return kernel

    def train(params, opt_state, r, x_all, y_all, buffer_r, count_r, key, epochs):
        if not epochs:  # static: nothing to train
            return params, opt_state
        cap = buffer_r.shape[0]
        n_batches = (count_r + batch - 1) // batch
        max_batches = -(-cap // batch)
        if cfg.max_batches_per_epoch is not None:
            n_batches = jnp.minimum(n_batches, cfg.max_batches_per_epoch)
            max_batches = min(max_batches, cfg.max_batches_per_epoch)
        n_batches = jnp.asarray(n_batches, jnp.int32)
        stride = cap + batch  # an epoch's rows, padded by one minibatch

        def epoch_rows(e):
            order = minibatch.epoch_order(key, e, count_r, cap)  # the XLA loop's shuffle
            rows = jnp.where(order < count_r, buffer_r[jnp.minimum(order, cap - 1)], -1)
            # padded, so that the last (partial) minibatch's slice stays in range
            return jnp.concatenate([rows, jnp.full((batch,), -1, rows.dtype)])

        rows = jnp.concatenate([epoch_rows(e) for e in range(epochs)]).astype(jnp.int32)
        p_r, o_r = minibatch.take(params, r), minibatch.take(opt_state, r)
        state = layout.pad(p_r)
        max_updates = epochs * max_batches
        if use_adam:
            # minibatch.adam's bias corrections, the same expression: the call's update u
            # (index e * n_batches + b) is the optimiser's (count + u + 1)-th
            counts = o_r.count + 1 + jnp.arange(max_updates, dtype=jnp.int32)
            inv_c = jnp.concatenate([1 / (1 - ADAM_B1 ** counts), 1 / (1 - ADAM_B2 ** counts)])
            state = state + layout.pad(o_r.mu) + layout.pad(o_r.nu)
        else:
            inv_c = jnp.zeros((2,), jnp.float32)
        x_p = jnp.pad(x_all, ((0, 0), (0, in_p - in_dim)))
        y_p = jnp.pad(y_all, ((0, 0), (0, out_p - out_dim)))
        out = pl.pallas_call(
            make_kernel(epochs, stride, max_updates),
            out_shape=[jax.ShapeDtypeStruct(a.shape, a.dtype) for a in state],
            interpret=interpret,
            compiler_params=None if interpret else pl_triton.CompilerParams(
                num_warps=cfg.fused_num_warps, num_stages=1),
            # inputs: n_batches, inv_c, rows, x, y, then the state
            input_output_aliases=({5 + i: i for i in range(4, n_state)} if moments_in_memory
                                  else {}),
            name="fused_local_model_training",
        )(n_batches[None], inv_c.astype(jnp.float32), rows, x_p, y_p, *state)
        p_new = layout.unpad(out[:4])
        if use_adam:
            o_new = o_r._replace(count=o_r.count + epochs * n_batches,
                                 mu=layout.unpad(out[4:8]), nu=layout.unpad(out[8:]))
        else:
            o_new = o_r  # plain SGD keeps no state
        return minibatch.put(params, r, p_new), minibatch.put(opt_state, r, o_new)

    return train


def _full_precision() -> bool:
    setting = jax.config.jax_default_matmul_precision
    return setting is not None and str(setting).lower() in FULL_PRECISION


class _ParamLayout:
    """Flax's {'params': {'Dense_0': {kernel, bias}, 'Dense_1': ...}} <-> the kernel's padded
    (w1 [in_p, hid_p], b1 [hid_p], w2 [hid_p, out_p], b2 [out_p])."""

    def __init__(self, in_dim, out_dim, hidden, in_p, out_p, hid_p):
        self.shapes = ((in_dim, hidden), (hidden,), (hidden, out_dim), (out_dim,))
        self.padded = ((in_p, hid_p), (hid_p,), (hid_p, out_p), (out_p,))

    @staticmethod
    def leaves(p):
        d0, d1 = p["params"]["Dense_0"], p["params"]["Dense_1"]
        return d0["kernel"], d0["bias"], d1["kernel"], d1["bias"]

    def pad(self, p):
        return tuple(jnp.pad(a, [(0, t - s) for s, t in zip(a.shape, target, strict=True)])
                     for a, target in zip(self.leaves(p), self.padded, strict=True))

    def unpad(self, arrays):
        w1, b1, w2, b2 = (a[tuple(slice(0, s) for s in shape)]
                          for a, shape in zip(arrays, self.shapes, strict=True))
        return {"params": {"Dense_0": {"kernel": w1, "bias": b1},
                           "Dense_1": {"kernel": w2, "bias": b2}}}
