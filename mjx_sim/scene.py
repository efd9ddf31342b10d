"""The table-top scene as MJCF: a table, a UR10 arm with a two-finger gripper, and one object.

Collision design (MJX's JAX engine computes every candidate pair every step, and has no
cylinder-box pair): only the gripper (capsules) and the object collide with each other, and the
object with the table plane. Arm links are visual only. Geom groups: 0 = table and object (what the
depth camera sees), 1 = arm visuals, 2 = gripper collision geoms.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjx_sim.kinematics import UR10_DH_A, UR10_DH_ALPHA, UR10_DH_D

OBJECT_TYPES = ("cup", "cylinder", "sphere")

# contype/conaffinity bits: the table touches objects, the gripper touches objects, nothing else.
_TABLE_BIT, _OBJECT_BIT, _HAND_BIT = 1, 2, 4

# UR10 link masses (kg) from Universal Robots' URDF, and rough link radii for visuals and inertia.
_UR10_MASS = (7.778, 12.93, 3.87, 1.96, 1.96, 0.202)
_UR10_RADIUS = (0.075, 0.06, 0.05, 0.045, 0.045, 0.045)


@dataclasses.dataclass(frozen=True)
class ObjectConfig:
    """Object geometry from the paper (metres) and material.

    The cup's handle is a vertical capsule whose outer surface is `cup_handle_outer` from the cup's
    axis, `cup_handle_length` long, joined to the body by two horizontal capsules.

    cylinder_collider: how cylinders (and the cup's body) collide. "mesh": a convex prism of
    `mesh_sides` sides (vertices on the true radius), while an exact cylinder, which does not
    collide, carries the mass and is what the depth camera sees. "primitive": MuJoCo's cylinder
    geom. MJX collides capsule-cylinder with an approximate signed-distance search, C MuJoCo
    differently, and grasps of primitive cylinders disagreed between the two engines (lifted in
    83% of the same interactions); capsule-vs-convex-mesh is analytic in both.

    friction, torsional_friction, rolling_friction: MuJoCo's three coefficients (sliding,
    dimensionless; torsional and rolling, metres); a contact takes each pair's larger value and
    the larger condim. condim 3 has sliding friction only, 4 adds torsion, 6 adds rolling.
    """

    cup_radius: float = 0.075
    cup_height: float = 0.15
    cup_handle_outer: float = 0.125
    cup_handle_length: float = 0.10
    cup_handle_radius: float = 0.01
    cylinder_height: float = 0.15
    cylinder_radius_range: tuple[float, float] = (0.015, 0.075)
    sphere_radius_range: tuple[float, float] = (0.03, 0.075)
    density: float = 250.0
    friction: float = 1.0
    cylinder_collider: str = "mesh"
    mesh_sides: int = 20
    condim: int = dataclasses.field(default=3, metadata={"omit_when_default": True})
    torsional_friction: float = dataclasses.field(default=0.005,
                                                  metadata={"omit_when_default": True})
    rolling_friction: float = dataclasses.field(default=0.0001,
                                                metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.cylinder_collider not in ("mesh", "primitive"):
            raise ValueError("cylinder_collider must be 'mesh' or 'primitive', "
                             f"got {self.cylinder_collider!r}")
        if self.mesh_sides < 6:
            raise ValueError(f"mesh_sides must be >= 6, got {self.mesh_sides}")
        _check_contact("ObjectConfig", self.condim, self.friction, self.torsional_friction,
                       self.rolling_friction)


def _check_contact(owner: str, condim: int, *friction: float) -> None:
    if condim not in (1, 3, 4, 6):
        raise ValueError(f"{owner}.condim must be 1, 3, 4 or 6, got {condim}")
    if min(friction) < 0:
        raise ValueError(f"{owner}: friction coefficients must be >= 0, got {friction}")


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """Two parallel fingers, each two capsules, closing along the tool x axis.

    half_gaps: distance from the tool axis to each finger's inner surface for the closed,
    half-open and open states (m). On contact with the object the fingers are driven to
    `close_target` with at most `max_force` newtons each. finger_shape: "capsules" (two capsules
    per finger, `finger_spread` either side of its axis) or "pad" (one flat box per finger of
    the same extent: thickness 2 finger_radius, width 2 (finger_spread + finger_radius), length
    finger_length), whose face touches an object over a patch of several contact points, which
    resists rotation about the grip axis as a real finger pad does. condim and the friction
    coefficients are the finger and palm geoms' (see ObjectConfig); solimp, when set, their
    contact impedance (MuJoCo's dmin, dmax, width; None: MuJoCo's default). close_speed: the
    fastest the fingers' position target moves towards `close_target` once the reflex fires
    (m/s per finger); None: the target jumps there at once, and the force-limited fingers
    slam shut at several m/s.
    """

    finger_length: float = 0.10
    finger_radius: float = 0.01
    finger_spread: float = 0.01
    palm_offset: float = 0.03
    palm_radius: float = 0.015
    tcp_depth: float = 0.03
    half_gaps: tuple[float, float, float] = (0.0, 0.05, 0.10)
    close_target: float = -0.02
    kp: float = 1000.0
    max_force: float = 20.0
    finger_mass: float = 0.1
    finger_shape: str = dataclasses.field(default="capsules",
                                          metadata={"omit_when_default": True})
    condim: int = dataclasses.field(default=3, metadata={"omit_when_default": True})
    friction: float = dataclasses.field(default=1.0, metadata={"omit_when_default": True})
    torsional_friction: float = dataclasses.field(default=0.005,
                                                  metadata={"omit_when_default": True})
    rolling_friction: float = dataclasses.field(default=0.0001,
                                                metadata={"omit_when_default": True})
    solimp: tuple[float, float, float] | None = dataclasses.field(
        default=None, metadata={"omit_when_default": True})
    close_speed: float | None = dataclasses.field(default=None,
                                                  metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.close_speed is not None and not self.close_speed > 0:
            raise ValueError(f"GripperConfig.close_speed must be > 0 (m/s) or None, got "
                             f"{self.close_speed}")
        if self.solimp is not None and not (
                len(self.solimp) == 3 and 0 < self.solimp[0] <= self.solimp[1] < 1
                and self.solimp[2] > 0):
            raise ValueError(f"GripperConfig.solimp must be (dmin, dmax, width) with "
                             f"0 < dmin <= dmax < 1 and width > 0, got {self.solimp}")
        if self.finger_shape not in ("capsules", "pad"):
            raise ValueError(f"finger_shape must be 'capsules' or 'pad', got "
                             f"{self.finger_shape!r}")
        if self.max_force <= 0:
            raise ValueError(f"GripperConfig.max_force must be > 0, got {self.max_force}")
        _check_contact("GripperConfig", self.condim, self.friction, self.torsional_friction,
                       self.rolling_friction)

    @property
    def tcp_offset(self) -> np.ndarray:
        """Tool centre point in the flange frame: between the fingers, `tcp_depth` in front of the
        palm, so that at the lowest point of the path the palm meets the object's near side."""
        return np.array([0.0, 0.0, self.palm_offset + self.tcp_depth])


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Physics options and layout.

    Solver: Newton, implicitfast. cone and impratio: MuJoCo's friction cone ("pyramidal" or
    "elliptic") and the ratio of frictional to normal constraint impedance (> 1 makes friction
    harder, so that grasps slip less); a higher impratio needs more solver iterations to stay
    stable at a 5 ms step. table_friction: the sliding coefficient of table-object contacts.
    """

    object_xy: tuple[float, float] = (0.75, 0.0)
    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    timestep: float = 0.005
    iterations: int = 4
    ls_iterations: int = 8
    arm_kp: tuple[float, ...] = (20000.0, 20000.0, 10000.0, 2000.0, 2000.0, 2000.0)
    arm_armature: tuple[float, ...] = (1.0, 1.0, 0.5, 0.2, 0.2, 0.2)
    objects: ObjectConfig = ObjectConfig()
    gripper: GripperConfig = GripperConfig()
    cone: str = dataclasses.field(default="pyramidal", metadata={"omit_when_default": True})
    impratio: float = dataclasses.field(default=1.0, metadata={"omit_when_default": True})
    table_friction: float = dataclasses.field(default=1.0, metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"cone must be 'pyramidal' or 'elliptic', got {self.cone!r}")
        if self.impratio < 1:
            raise ValueError(f"impratio must be >= 1, got {self.impratio}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("iterations and ls_iterations must be >= 1")
        if self.table_friction < 0:
            raise ValueError(f"table_friction must be >= 0, got {self.table_friction}")


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _quat_rx(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])


def _link_inertial(i: int, seg: np.ndarray) -> str:
    """Point the COM at the middle of the link segment; inertia of a rod of the link's size."""
    mass, radius = _UR10_MASS[i], _UR10_RADIUS[i]
    length = max(float(np.linalg.norm(seg)), 2 * radius)
    i_axial = 0.5 * mass * radius**2
    i_perp = mass * (3 * radius**2 + length**2) / 12
    return (f'<inertial pos="{_fmt(seg / 2)}" mass="{mass}" '
            f'diaginertia="{_fmt([i_perp, i_perp, i_axial])}"/>')


def _gripper_xml(g: GripperConfig) -> str:
    h = g.half_gaps[-1] + g.finger_radius
    palm_z = g.palm_offset - g.palm_radius
    hand = (f'contype="{_HAND_BIT}" conaffinity="{_OBJECT_BIT}" group="2" condim="{g.condim}" '
            f'friction="{_fmt([g.friction, g.torsional_friction, g.rolling_friction])}" '
            + (f'solimp="{_fmt(g.solimp)}" ' if g.solimp else "") + 'rgba=".2 .2 .25 1"')
    fingers = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        x = sign * g.finger_radius
        if g.finger_shape == "pad":
            half = [g.finger_radius, g.finger_spread + g.finger_radius, g.finger_length / 2]
            caps = (f'<geom name="finger_{side}_0" type="box" size="{_fmt(half)}" '
                    f'pos="{_fmt([x, 0.0, g.finger_length / 2])}" mass="{g.finger_mass}" '
                    f'{hand}/>')
        else:
            caps = "".join(
                f'<geom name="finger_{side}_{k}" type="capsule" size="{g.finger_radius}" '
                f'fromto="{_fmt([x, s, 0.0, x, s, g.finger_length])}" '
                f'mass="{g.finger_mass / 2}" {hand}/>'
                for k, s in enumerate((-g.finger_spread, g.finger_spread))
            )
        fingers.append(
            f'<body name="finger_{side}" pos="0 0 {g.palm_offset}" gravcomp="1">'
            f'<joint name="finger_{side}" type="slide" axis="{_fmt([sign, 0, 0])}" '
            f'range="0 {g.half_gaps[-1] + 0.005}" damping="5" armature="0.01"/>{caps}</body>'
        )
    return (
        f'<geom name="palm" type="capsule" size="{g.palm_radius}" '
        f'fromto="{_fmt([-h, 0, palm_z, h, 0, palm_z])}"'
        f' mass="0.5" {hand}/>'
        f'<site name="tcp" pos="{_fmt(g.tcp_offset)}" size="0.005" rgba="1 0 0 1"/>'
        + "".join(fingers)
    )


def _arm_xml(cfg: SceneConfig) -> str:
    """Nested DH bodies: body i turns about its own z axis (joint i); the next body sits at the
    DH offset (a_i, 0, d_i) rotated by Rx(alpha_i), so body frames equal the DH frames."""
    inner = _gripper_xml(cfg.gripper)
    for i in reversed(range(6)):
        seg = np.array([UR10_DH_A[i], 0.0, UR10_DH_D[i]])
        name = "flange" if i == 5 else f"link{i + 2}"
        child = (f'<body name="{name}" pos="{_fmt(seg)}" quat="{_fmt(_quat_rx(UR10_DH_ALPHA[i]))}"'
                 f' gravcomp="1">{inner}</body>')
        visual = (f'<geom type="capsule" size="{_UR10_RADIUS[i]}" fromto="0 0 0 {_fmt(seg)}" '
                  f'contype="0" conaffinity="0" group="1" rgba=".7 .7 .75 1"/>')
        inner = (f'<joint name="q{i + 1}" axis="0 0 1" range="-6.2832 6.2832" '
                 f'armature="{cfg.arm_armature[i]}"/>{_link_inertial(i, seg)}{visual}{child}')
    return f'<body name="link1" pos="{_fmt(cfg.base_pos)}" gravcomp="1">{inner}</body>'


def object_size_values(objects: ObjectConfig, object_type: str, n: int) -> np.ndarray:
    """The grid of the object parameter: cup yaw in [0, 2 pi), else radius over its range."""
    if object_type == "cup":
        return np.arange(n) * (2 * np.pi / n)
    lo, hi = {"cylinder": objects.cylinder_radius_range, "sphere": objects.sphere_radius_range}[
        _check_type(object_type)]
    return np.linspace(lo, hi, n)


def _check_type(object_type: str) -> str:
    if object_type not in OBJECT_TYPES:
        raise ValueError(f"unknown object type {object_type!r}; expected one of {OBJECT_TYPES}")
    return object_type


def object_rest_height(objects: ObjectConfig, object_type: str, radius: float) -> float:
    """Height of the object's frame when it rests upright on the table."""
    if object_type == "sphere":
        return radius
    return (objects.cup_height if object_type == "cup" else objects.cylinder_height) / 2


def object_mass_inertia(objects: ObjectConfig, object_type: str, radius, xp=np) -> tuple:
    """(mass kg, principal inertia [..., 3] kg m^2 about the centre, axes x y z) of a cylinder
    or sphere of any radius (array-like, so sizes off the grid too), as MuJoCo computes them
    from the geometry and `objects.density`: the cylinder's mass is its exact cylinder's (its
    mesh collider has no mass). MuJoCo does not recompute these for a vmapped geom size.
    xp: the array module (numpy, float64; or jax.numpy, traceable)."""
    if _check_type(object_type) == "cup":
        raise ValueError("the cup has one size; its mass and inertia are the compiled model's")
    r = np.asarray(radius, np.float64) if xp is np else xp.asarray(radius)
    if object_type == "sphere":
        mass = objects.density * 4.0 / 3.0 * np.pi * r**3
        return mass, xp.stack([0.4 * mass * r**2] * 3, axis=-1)
    h = objects.cylinder_height
    mass = objects.density * np.pi * r**2 * h
    side = mass * (3.0 * r**2 + h**2) / 12.0
    return mass, xp.stack([side, side, 0.5 * mass * r**2], axis=-1)


def _prism_mesh(name: str, radius: float, half_height: float, sides: int) -> str:
    angles = np.arange(sides) * (2 * np.pi / sides)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    verts = np.concatenate([np.c_[ring, np.full(sides, -half_height)],
                            np.c_[ring, np.full(sides, half_height)]])
    return f'<mesh name="{name}" vertex="{_fmt(verts.reshape(-1))}"/>'


def _cylinder_body(objects: ObjectConfig, radius: float, half_height: float, rgba: str,
                   common: str) -> tuple[str, str]:
    """(asset, geoms) of a cylinder body: a primitive, or an exact visual plus a mesh collider."""
    size = f'size="{radius} {half_height}"'
    if objects.cylinder_collider == "primitive":
        return "", f'<geom name="obj_body" type="cylinder" {size} {rgba} {common}/>'
    collide = common.replace('group="0"', 'group="3"').replace(
        f'density="{objects.density}"', 'density="0"')
    visual = common.replace(f'contype="{_OBJECT_BIT}" conaffinity="{_TABLE_BIT | _HAND_BIT}"',
                            'contype="0" conaffinity="0"')
    asset = _prism_mesh("obj_prism", radius, half_height, objects.mesh_sides)
    return asset, (f'<geom name="obj_body" type="mesh" mesh="obj_prism" {collide}/>'
                   f'<geom name="obj_visual" type="cylinder" {size} {rgba} {visual}/>')


def _object_xml(objects: ObjectConfig, object_type: str, radius: float, xy) -> tuple[str, str]:
    """(asset, body) MJCF of the object on its free joint, resting upright at xy."""
    common = (f'contype="{_OBJECT_BIT}" conaffinity="{_TABLE_BIT | _HAND_BIT}" group="0" '
              f'density="{objects.density}" condim="{objects.condim}" friction="'
              f'{_fmt([objects.friction, objects.torsional_friction, objects.rolling_friction])}"')
    z = object_rest_height(objects, object_type, radius)
    asset = ""
    if object_type == "sphere":
        geoms = f'<geom name="obj_body" type="sphere" size="{radius}" rgba=".2 .6 .9 1" {common}/>'
    elif object_type == "cylinder":
        asset, geoms = _cylinder_body(objects, radius, objects.cylinder_height / 2,
                                      'rgba=".9 .6 .2 1"', common)
    else:
        o = objects
        x_bar = o.cup_handle_outer - o.cup_handle_radius
        hz = o.cup_handle_length / 2 - o.cup_handle_radius
        x_in = o.cup_radius - o.cup_handle_radius
        rgba = 'rgba=".8 .3 .3 1"'
        asset, body = _cylinder_body(o, o.cup_radius, o.cup_height / 2, rgba, common)
        geoms = (
            body +
            f'<geom name="obj_handle" type="capsule" size="{o.cup_handle_radius}" '
            f'fromto="{_fmt([x_bar, 0, -hz, x_bar, 0, hz])}" {rgba} {common}/>'
            + "".join(
                f'<geom name="obj_handle_{k}" type="capsule" size="{o.cup_handle_radius}" '
                f'fromto="{_fmt([x_in, 0, zz, x_bar, 0, zz])}" {rgba} {common}/>'
                for k, zz in enumerate((-hz, hz))
            )
        )
    return asset, (f'<body name="object" pos="{xy[0]} {xy[1]} {z}"><freejoint name="object"/>'
                   f'{geoms}</body>')


def scene_xml(cfg: SceneConfig, object_type: str, radius: float | None = None) -> str:
    """MJCF of the whole scene for one object type; `radius` is ignored for the cup."""
    _check_type(object_type)
    if object_type != "cup" and radius is None:
        raise ValueError(f"a {object_type} needs a radius")
    radius = cfg.objects.cup_radius if object_type == "cup" else float(radius)
    g = cfg.gripper
    arm_act = "".join(
        f'<position name="q{i + 1}" joint="q{i + 1}" kp="{cfg.arm_kp[i]}" dampratio="1" '
        f'ctrlrange="-6.2832 6.2832"/>' for i in range(6))
    finger_act = "".join(
        f'<position name="finger_{s}" joint="finger_{s}" kp="{g.kp}" dampratio="1" '
        f'ctrlrange="{g.close_target} {g.half_gaps[-1]}" '
        f'forcerange="{-g.max_force} {g.max_force}"/>' for s in ("left", "right"))
    obj_asset, obj_body = _object_xml(cfg.objects, object_type, radius, cfg.object_xy)
    # the table's priority makes its parameters those of every table-object contact (MuJoCo
    # would otherwise take the larger of the two sliding frictions, the object's): its own
    # sliding friction, the object's torsional and rolling friction and condim
    table_friction = [cfg.table_friction, cfg.objects.torsional_friction,
                      cfg.objects.rolling_friction]
    return f"""<mujoco model="latent_im_{object_type}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" iterations="{cfg.iterations}"
    ls_iterations="{cfg.ls_iterations}" solver="Newton" integrator="implicitfast"
    cone="{cfg.cone}" impratio="{cfg.impratio:.9g}"/>
  <asset><material name="table" rgba=".55 .45 .35 1"/>{obj_asset}</asset>
  <worldbody>
    <light pos="0.6 0 2" dir="0 0 -1"/>
    <geom name="table" type="plane" size="0 0 0.05" material="table" group="0"
      contype="{_TABLE_BIT}" conaffinity="{_OBJECT_BIT}" priority="1"
      condim="{cfg.objects.condim}" friction="{_fmt(table_friction)}"/>
    {_arm_xml(cfg)}
    {obj_body}
  </worldbody>
  <actuator>{arm_act}{finger_act}</actuator>
</mujoco>"""
