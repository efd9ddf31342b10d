"""MJX's Newton solver with the elliptic cones' Hessian assembled block by block.

For an elliptic friction cone, MJX 3.17 (`mujoco.mjx._src.solver._update_gradient`) builds the
constraint Hessian as J' C J with C a dense nefc x nefc matrix: the diagonal D * active plus one
condim x condim cone block per contact, written by a Python loop of `.at[].add` (one
dynamic-update-slice of the whole matrix per contact slot, in every solver iteration). MJX keeps
every contact slot of the model's geom pairs (inactive ones are scaled by zero), so a cup, with
its many collision geoms, has hundreds of constraint rows: the updates copy the batch's nefc^2
matrices again and again. On an H200 they were most of a cup's physics step at the live loop's
batch sizes (`benchmarks/experimental/solver_profile.py`, docs/performance.md).

C is block diagonal (the cone blocks lie on the diagonal, at each contact's rows), so

    J' C J = (J' * (D * active)) J + sum over cone contacts c of J_c' H_c J_c,

with J_c the contact's condim rows of J. `block_cone_hessian()` makes MJX compute it that way
(one gather and one contraction per distinct condim) while a program is traced: the same
matrix up to float rounding (tests/test_mjx_solver.py), without the nefc x nefc matrix. Other
cones and solvers go through MJX's own function.
"""

from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jnp
import numpy as np

# one thread's trace at a time (the dataset stage lowers its engines in threads), re-entrant
_lock = threading.RLock()


def _block_update_gradient(original):
    """MJX's `_update_gradient` with the elliptic Newton Hessian built from the cone blocks."""
    from mujoco.mjx._src import support
    from mujoco.mjx._src.types import ConeType, SolverType

    def update_gradient(m, d, ctx):
        if m.opt.solver != SolverType.NEWTON or m.opt.cone != ConeType.ELLIPTIC:
            return original(m, d, ctx)
        efc_j = d._impl.efc_J
        grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
        h = (efc_j.T * (d._impl.efc_D * ctx.active)) @ efc_j
        dim = np.asarray(d._impl.contact.dim)  # static: the model's contact slots
        cone = dim > 1
        dims, addrs = dim[cone], np.asarray(d._impl.contact.efc_address)[cone]
        for condim in np.unique(dims):
            which = np.flatnonzero(dims == condim)  # rows of ctx.h (cone contacts in order)
            rows = addrs[which, None] + np.arange(condim)  # [n, condim] constraint rows
            j_c = efc_j[rows]  # [n, condim, nv]
            h_c = ctx.h[which, :condim, :condim]
            h = h + jnp.einsum("cai,cab,cbj->ij", j_c, h_c, j_c)
        h = support.full_m(m, d) + h
        # symmetrised as MJX does, to reduce the chance of numerical issues in cholesky
        h_sym = (h + h.T) * 0.5
        mgrad = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(h_sym), grad)
        return ctx.replace(grad=grad, Mgrad=mgrad)

    update_gradient.blocks = True
    return update_gradient


@contextlib.contextmanager
def block_cone_hessian(enabled: bool = True):
    """Within this context, MJX programs traced (mjx.step, mjx.forward) assemble the elliptic
    cones' Newton Hessian from its blocks. MJX looks the function up while it traces, so a
    compiled program keeps it after the context ends. enabled=False: a context that changes
    nothing."""
    if not enabled:
        yield
        return
    from mujoco.mjx._src import solver

    with _lock:  # read under the lock: another thread's context may have swapped it
        original = getattr(solver, "_update_gradient", None)
        if original is None:
            raise RuntimeError("mjx_solver.block_cone_hessian needs MJX's "
                               "mujoco.mjx._src.solver._update_gradient (as in mujoco-mjx "
                               "3.17), which this MJX does not have: pin mujoco-mjx or build "
                               "the engine with block_hessian=False")
        if getattr(original, "blocks", False):  # already inside the context (this thread)
            yield
            return
        solver._update_gradient = _block_update_gradient(original)
        try:
            yield
        finally:
            solver._update_gradient = original
