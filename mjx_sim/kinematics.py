"""UR10 kinematics in JAX: Denavit-Hartenberg forward kinematics and batched inverse kinematics.

The MJCF arm in `mjx_sim.scene` is built from the same DH table, so the frames here and MuJoCo's
body frames coincide (checked in tests/test_kinematics.py).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

# Universal Robots' published DH parameters for the UR10 (metres, radians).
UR10_DH_D = (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922)
UR10_DH_A = (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0)
UR10_DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Damped least squares inverse kinematics.

    damping: Levenberg-Marquardt damping (m^2); keeps steps finite near singularities.
    iterations: Gauss-Newton steps per waypoint, warm-started from the previous waypoint.
    first_iterations: steps for the first waypoint, which starts from `seed`.
    rot_weight: metres of position error that one radian of orientation error counts as.
    seed: joint angles the first waypoint starts from (an elbow-up UR10 posture); the base joint
      is turned towards the first target.
    """

    damping: float = 1e-4
    iterations: int = 3
    first_iterations: int = 60
    rot_weight: float = 0.3
    seed: tuple[float, ...] = (0.0, -2.0, -1.8, -0.9, 1.57, 0.0)


def dh_transform(q: jax.Array, d: float, a: float, alpha: float) -> jax.Array:
    """Rz(q) Tz(d) Tx(a) Rx(alpha) as a 4x4 matrix."""
    cq, sq = jnp.cos(q), jnp.sin(q)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return jnp.array(
        [
            [cq, -sq * ca, sq * sa, a * cq],
            [sq, cq * ca, -cq * sa, a * sq],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward(q: jax.Array, base_pos: jax.Array,
            tool_offset: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World pose (position, rotation matrix) of the tool point for joint angles q[6].

    base_pos: world position of the arm's base frame (axes aligned with the world).
    tool_offset: tool point in the flange frame (frame 6).
    """
    t = jnp.eye(4).at[:3, 3].set(base_pos)
    for i in range(6):
        t = t @ dh_transform(q[i], UR10_DH_D[i], UR10_DH_A[i], UR10_DH_ALPHA[i])
    rot = t[:3, :3]
    return t[:3, 3] + rot @ tool_offset, rot


def _rotation_error(rot: jax.Array, rot_target: jax.Array) -> jax.Array:
    """Column differences of the two rotations (9 values).

    Their squared norm, 2 (3 - trace(R_t^T R)), vanishes only at R = R_t. The common axis error
    sum(r_i x r_t,i) also vanishes at a half-turn away, where Gauss-Newton can stall.
    """
    return (rot_target - rot).reshape(-1)


def make_ik_solver(base_pos, tool_offset, cfg: IKConfig = IKConfig()):
    """Returns solve(pos_targets[T,3], rot_targets[T,3,3]) -> (q[T,6], err[T]).

    Each waypoint is solved by damped least squares starting from the previous solution, so a
    smooth path gives a smooth joint trajectory. err is the final weighted pose residual (m).
    """
    base_pos = jnp.asarray(base_pos, jnp.float32)
    tool_offset = jnp.asarray(tool_offset, jnp.float32)

    def residual(q, pos_t, rot_t):
        pos, rot = forward(q, base_pos, tool_offset)
        return jnp.concatenate([pos_t - pos, cfg.rot_weight * _rotation_error(rot, rot_t)])

    def gn_step(q, pos_t, rot_t):
        r = residual(q, pos_t, rot_t)
        jac = -jax.jacfwd(residual)(q, pos_t, rot_t)
        dq = jnp.linalg.solve(jac.T @ jac + cfg.damping * jnp.eye(6), jac.T @ r)
        return q + dq

    def solve_point(q, pos_t, rot_t, iterations):
        q = jax.lax.fori_loop(0, iterations, lambda _, q: gn_step(q, pos_t, rot_t), q)
        r = residual(q, pos_t, rot_t)
        # summed in a fixed order (a vectorised reduction's order varies with the batch
        # length), so that a path's residual does not depend on the batch it is solved in
        return q, jnp.sqrt(functools.reduce(lambda a, b: a + b, [x * x for x in r]))

    def solve(pos_targets, rot_targets):
        seed = jnp.asarray(cfg.seed, jnp.float32)
        rel = pos_targets[0] - base_pos
        seed = seed.at[0].set(jnp.arctan2(rel[1], rel[0]))
        q0, _ = solve_point(seed, pos_targets[0], rot_targets[0], cfg.first_iterations)
        # Long solves can wander by whole turns; joint limits are +-2 pi, so start near zero.
        q0 = jnp.mod(q0 + jnp.pi, 2 * jnp.pi) - jnp.pi

        def body(q, target):
            q, err = solve_point(q, *target, cfg.iterations)
            return q, (q, err)

        _, (qs, errs) = jax.lax.scan(body, q0, (pos_targets, rot_targets))
        return qs, errs

    return solve
