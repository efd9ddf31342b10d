"""MJX's contacts made to match C MuJoCo's: each contact point of a geom pair reported once.

MJX's colliders return a fixed number of contact slots per geom pair (4 for box-convex and
convex-convex, 2 for capsule-convex, ...). Where the contact has fewer points they repeat some:
a finger pad's face on a vertical edge of the objects' prism collider touches along a segment
whose two ends C MuJoCo reports once each, and MJX reports four times in all, at the same two
points (two and two, or three and one; `tests/test_contacts.py`). Each repeat is one more
constraint row at that point, so MJX's grip was stiffer than C MuJoCo's: with the open gripper it
lifted more cups (0.775 against 0.696 on 1,080 sampled rows of v3, docs/simulation.md).

`unique_contacts()` switches the repeats off while an MJX program is traced: a contact slot
within `TOLERANCE` of an earlier slot of the same pair gets MJX's own "no contact" distance, so
it makes no constraint (MJX scales an inactive contact's constraint row by zero). The slots and
the program's shapes stay as they are.
"""

from __future__ import annotations

import contextlib
import threading

import jax.numpy as jnp
import numpy as np

TOLERANCE = 1e-6  # m; MJX's repeats are exact copies
# one thread's trace at a time (the dataset stage lowers its engines in threads), re-entrant
# (a traced program may enter the context again)
_lock = threading.RLock()


def _first_of_each_point(collide):
    """The collider `collide` (MJX's signature, `ncon` slots per pair) with every slot that
    repeats an earlier slot's point marked as no contact."""
    n = collide.ncon

    def unique(m, d, key, geom):
        dist, pos, frame = collide(m, d, key, geom)
        p = pos.reshape(-1, n, 3)
        close = jnp.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1) < TOLERANCE
        earlier = jnp.tril(jnp.ones((n, n), bool), -1)  # [j, k]: slot k comes before slot j
        repeat = (close & earlier).any(-1).reshape(dist.shape)
        return jnp.where(repeat, jnp.finfo(dist.dtype).max, dist), pos, frame

    unique.ncon = n
    unique.repeats_removed = True
    return unique


@contextlib.contextmanager
def unique_contacts(enabled: bool = True):
    """Within this context, MJX programs traced (mjx.step, mjx.forward, mjx.collision) report
    each contact point of a geom pair once. MJX looks its colliders up while it traces, so the
    compiled program keeps the behaviour after the context ends; programs traced outside are
    MJX's own. enabled=False: a context that changes nothing."""
    if not enabled:
        yield
        return
    from mujoco.mjx._src import collision_driver  # after mjx itself (rollout imports it quietly)

    table = getattr(collision_driver, "_COLLISION_FUNC", None)
    if not isinstance(table, dict):
        raise RuntimeError("mjx_contacts.unique_contacts needs MJX's collider table "
                           "(mujoco.mjx._src.collision_driver._COLLISION_FUNC, as in "
                           "mujoco-mjx 3.17), which this MJX does not have: pin mujoco-mjx "
                           "or build the engine with unique_contacts=False")
    with _lock:
        saved = dict(table)
        try:
            for k, fn in saved.items():
                if getattr(fn, "ncon", 1) > 1 and not getattr(fn, "repeats_removed", False):
                    table[k] = _first_of_each_point(fn)
            yield
        finally:
            table.clear()
            table.update(saved)


def contact_geoms(mx) -> np.ndarray | None:
    """The geom pair of each of `mjx.collision`'s contact slots for the MJX model `mx`, in its
    order ([ncon, 2]), read off MJX's static grouping without tracing or compiling anything:
    each collision group's pairs repeated by its collider's slots per pair, the groups by condim
    (ascending) in their order. None where the order is not static (a broad phase or contact
    cap, `max_geom_pairs` or `max_contact_points`, picks slots at run time) or where MJX lacks
    the grouping this reads (other than mujoco-mjx 3.17's)."""
    from mujoco.mjx._src import collision_driver as cd

    groups = getattr(cd, "_geom_groups", None)
    table = getattr(cd, "_COLLISION_FUNC", None)
    if not callable(groups) or not isinstance(table, dict):
        return None
    if cd._numeric(mx, "max_geom_pairs") > -1 or cd._numeric(mx, "max_contact_points") > -1:
        return None
    by_condim: dict = {}
    for key, geom_ids in groups(mx).items():
        pairs = np.asarray(geom_ids, np.int64).reshape(-1, 3)[:, :2]
        by_condim.setdefault(key.condim, []).append(np.repeat(pairs, table[key.types].ncon,
                                                              axis=0))
    slots = [a for condim in sorted(by_condim) for a in by_condim[condim]]
    return np.concatenate(slots) if slots else np.zeros((0, 2), np.int64)
