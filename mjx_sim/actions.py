"""The parameterised "reach and enclose" action.

Our reading of the paper's Fig. 2 (the figure itself is not available): the tool point moves on a
vertical semicircle of radius r_path in the plane that contains the object's vertical axis and the
horizontal direction u = (cos phi_path, sin phi_path, 0). It starts at height z_low + r_path,
displaced by r_path along +u, passes its lowest point (height z_low, the fixed clearance above the
table) on the object's axis halfway through, and ends at the start height displaced by -u. The hand
thus approaches the object moving along -u: phi_path is the approach direction, and whatever is
grasped is carried up the far side of the arc. The gripper keeps a fixed orientation during the
action: fingers pointing along -u pitched down by `pitch`, fingers closing horizontally across u.

Timing: the reach (first quarter circle) and the withdrawal (second) each follow a minimum-jerk
profile, with a short pause at the lowest point in between. Contact with the object happens
before the lowest point, where a plain minimum-jerk reach is still fast (about 1 m/s), so the
profile can end the descent and begin the lift at a constant slow speed over given arc lengths
(`slow_descent`, `slow_lift`), as a human reach decelerates well before the hand meets the
object; the fast parts are quintics that join the slow parts with matching speed and zero
acceleration.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

GRIPPER_STATES = ("closed", "half_open", "open")


@dataclasses.dataclass(frozen=True)
class ActionConfig:
    """Action space and timing.

    r_path_range: semicircle radius (m), the paper's [26, 31] cm.
    z_low: height of the tool point above the table at the lowest point (m).
    pitch_deg: downward tilt of the fingers from horizontal.
    reach_time, enclose_time, withdraw_time: durations of the descent to the lowest point, the
      pause there, and the rise to the end point (s).
    settle_time: time after the move before the final pose is read (s).
    control_dt: controller period (s); targets and the grasp reflex update at this rate.
    slow_descent, slow_lift: arc lengths (m) at the end of the descent and the start of the lift
      that the tool point covers at `slow_speed` (m/s); 0 gives the plain minimum-jerk profile.
      The slow parts are included in reach_time and withdraw_time.
    """

    r_path_range: tuple[float, float] = (0.26, 0.31)
    z_low: float = 0.07
    pitch_deg: float = 40.0
    reach_time: float = 0.7
    enclose_time: float = 0.15
    withdraw_time: float = 0.7
    settle_time: float = 0.25
    control_dt: float = 0.02
    slow_descent: float = dataclasses.field(default=0.0, metadata={"omit_when_default": True})
    slow_lift: float = dataclasses.field(default=0.0, metadata={"omit_when_default": True})
    slow_speed: float = dataclasses.field(default=0.2, metadata={"omit_when_default": True})

    def __post_init__(self):
        lo, hi = self.r_path_range
        if not 0 < lo <= hi:
            raise ValueError(f"r_path_range must satisfy 0 < lo <= hi, got {self.r_path_range}")
        if min(self.reach_time, self.withdraw_time, self.control_dt) <= 0:
            raise ValueError("reach_time, withdraw_time and control_dt must be > 0")
        if min(self.enclose_time, self.settle_time) < 0:
            raise ValueError("enclose_time and settle_time must be >= 0")
        if min(self.slow_descent, self.slow_lift) < 0 or self.slow_speed <= 0:
            raise ValueError("slow_descent and slow_lift must be >= 0 and slow_speed > 0")
        quarter = 0.5 * np.pi * lo
        if max(self.slow_descent, self.slow_lift) >= quarter:
            raise ValueError(f"slow_descent and slow_lift must be shorter than the shortest "
                             f"quarter arc ({quarter:.3f} m)")
        for part, slow in (("reach_time", self.slow_descent), ("withdraw_time", self.slow_lift)):
            if getattr(self, part) <= slow / self.slow_speed:
                raise ValueError(f"{part} ({getattr(self, part)} s) must exceed the slow part's "
                                 f"{slow / self.slow_speed:.3f} s")

    @property
    def duration(self) -> float:
        return self.reach_time + self.enclose_time + self.withdraw_time + self.settle_time

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration / self.control_dt))


def action_vector(r_path, phi_path, gripper_state):
    """A = (r_path, phi_path, closed, half_open, open) with a one-hot gripper state index."""
    r_path = np.asarray(r_path, np.float32)
    one_hot = np.eye(len(GRIPPER_STATES), dtype=np.float32)[np.asarray(gripper_state)]
    return np.concatenate([r_path[..., None], np.asarray(phi_path, np.float32)[..., None], one_hot],
                          axis=-1)


def min_jerk(s):
    """Minimum-jerk time scaling on [0, 1]: zero velocity and acceleration at both ends."""
    s = jnp.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _arc_fraction_descent(t, total, slow, speed, arc):
    """Share of the quarter arc covered at time t of the descent: a quintic from rest that
    reaches `speed` with zero acceleration, then `slow` metres at `speed`."""
    fast = total - slow / speed
    tau = jnp.clip(t / fast, 0.0, 1.0)
    ends_at_speed = tau**3 * (-4.0 + 7.0 * tau - 3.0 * tau**2)  # s(1) = 0, s'(1) = 1
    s = (arc - slow) * min_jerk(tau) + speed * fast * ends_at_speed
    s = jnp.where(t > fast, arc - slow + speed * (t - fast), s)
    return jnp.clip(s, 0.0, arc) / arc


def _arc_fraction_lift(t, total, slow, speed, arc):
    """Share of the quarter arc covered at time t of the lift: `slow` metres at `speed`, then a
    quintic from `speed` that comes to rest with zero acceleration."""
    t = jnp.maximum(t, 0.0)
    fast = total - slow / speed
    tau = jnp.clip((t - slow / speed) / fast, 0.0, 1.0)
    starts_at_speed = tau - 6.0 * tau**3 + 8.0 * tau**4 - 3.0 * tau**5  # s'(0) = 1, s(1) = 0
    s = slow + (arc - slow) * min_jerk(tau) + speed * fast * starts_at_speed
    s = jnp.where(t < slow / speed, speed * t, s)
    return jnp.clip(s, 0.0, arc) / arc


def semicircle(center_xy, r_path, phi_path, theta, z_low):
    """Tool point on the semicircle at arc angle theta in [0, pi] (0 start, pi/2 lowest, pi end)."""
    u = jnp.array([jnp.cos(phi_path), jnp.sin(phi_path), 0.0])
    centre = jnp.array([center_xy[0], center_xy[1], z_low + r_path])
    return centre + r_path * jnp.cos(theta) * u - jnp.array([0.0, 0.0, r_path]) * jnp.sin(theta)


def tool_rotation(phi_path, pitch):
    """World rotation of the tool frame: z = finger direction, x = closing axis (horizontal)."""
    u = jnp.array([jnp.cos(phi_path), jnp.sin(phi_path), 0.0])
    z_axis = -jnp.cos(pitch) * u - jnp.sin(pitch) * jnp.array([0.0, 0.0, 1.0])
    x_axis = jnp.array([-jnp.sin(phi_path), jnp.cos(phi_path), 0.0])
    y_axis = jnp.cross(z_axis, x_axis)
    return jnp.stack([x_axis, y_axis, z_axis], axis=1)


def tool_path(cfg: ActionConfig, center_xy, r_path, phi_path):
    """Tool positions [n_ticks + 1, 3] and rotations [n_ticks + 1, 3, 3] at t = 0 and at the end of
    each control tick. During the settle ticks the tool holds the end of the arc.
    """
    t = jnp.arange(cfg.n_ticks + 1) * cfg.control_dt
    t_rise = cfg.reach_time + cfg.enclose_time
    if cfg.slow_descent == 0 and cfg.slow_lift == 0:
        theta = 0.5 * jnp.pi * (min_jerk(t / cfg.reach_time)
                                + min_jerk((t - t_rise) / cfg.withdraw_time))
    else:
        arc = 0.5 * jnp.pi * r_path
        theta = 0.5 * jnp.pi * (
            _arc_fraction_descent(t, cfg.reach_time, cfg.slow_descent, cfg.slow_speed, arc)
            + _arc_fraction_lift(t - t_rise, cfg.withdraw_time, cfg.slow_lift, cfg.slow_speed,
                                 arc))
    pos = jax.vmap(lambda th: semicircle(center_xy, r_path, phi_path, th, cfg.z_low))(theta)
    rot = tool_rotation(phi_path, jnp.deg2rad(cfg.pitch_deg))
    rot = jnp.broadcast_to(rot, (cfg.n_ticks + 1, 3, 3))
    return pos, rot

