"""A batched, jittable top-down depth camera by analytic ray casting in JAX.

Why not ``mjx.ray``: in MJX 3.17 it has no cylinder intersection (cylinders are invisible to it)
and it crashes on geoms without a material. Here every pixel's ray is intersected analytically with
every rendered geom, fully vectorised over pixels and geoms, so the renderer can be ``jax.vmap``-ed
over thousands of scenes.

Conventions
-----------
* The camera sits at ``CameraConfig.position`` and looks straight down, along world -z.
* Image orientation: row 0 is the top of the image; "up" in the image is world +x and "right" is
  world -y. This is an ordinary (unmirrored) view from above, the same image as a MuJoCo camera
  ``<camera pos="..." xyaxes="0 -1 0 1 0 0" fovy="..."/>`` would give.
* Rays go through pixel centres of a pinhole camera with square pixels; ``fovy_deg`` is the full
  vertical field of view between the outer pixel *edges*.
* Depth is z-depth (like a Kinect): the distance along the optical axis, i.e. the ray distance
  times the cosine of the angle between the ray and the axis. A plane at height ``z0`` therefore
  reads ``camera_z - z0`` in every pixel. ``ray_distance=True`` gives the raw distance along the
  ray instead, which is what ``mujoco.mj_ray`` returns for unit directions.
* ``far`` is the sensor's range: rays hitting nothing, or hitting only beyond ``far``, read ``far``.

Which geoms are rendered is decided once, from the ``mujoco.MjModel``, the way ``mujoco.mj_ray``
decides it with ``flg_static=1`` and no excluded body: geoms whose group (clamped to 0..5, as
MuJoCo does) is in ``CameraConfig.geomgroups`` and which are not fully transparent (alpha 0 in
the geom's rgba, or in its material's rgba when it has one).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Directions closer to parallel with a face than this are treated as parallel (no hit), so no
# division by zero happens. Directions are unit vectors, so this is an absolute threshold.
_PARALLEL_EPS = 1e-12

_GT = mujoco.mjtGeom


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """A top-down pinhole depth camera.

    Attributes:
      width, height: image size in pixels.
      fovy_deg: full vertical field of view in degrees (45 is Kinect-like); the horizontal one
        follows from square pixels.
      position: camera centre in world coordinates (m). It looks along world -z; image up is
        world +x, image right is world -y.
      far: maximum range (m); rays that hit nothing, or hit only beyond it, read `far`.
      geomgroups: geom groups (0..5) that are rendered; geoms of other groups (e.g. the robot) are
        invisible to the camera.
    """

    width: int = 128
    height: int = 128
    fovy_deg: float = 45.0
    position: tuple[float, float, float] = (0.75, 0.0, 0.75)
    far: float = 2.0
    geomgroups: tuple[int, ...] = (0,)

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value <= 0:
                raise ValueError(f"CameraConfig.{name} must be a positive integer, got {value!r}")
        if not 0.0 < self.fovy_deg < 180.0:
            raise ValueError(f"CameraConfig.fovy_deg must be in (0, 180), got {self.fovy_deg!r}")
        if len(self.position) != 3 or not all(math.isfinite(p) for p in self.position):
            raise ValueError(
                f"CameraConfig.position must be 3 finite numbers, got {self.position!r}"
            )
        if not (math.isfinite(self.far) and self.far > 0.0):
            raise ValueError(f"CameraConfig.far must be positive and finite, got {self.far!r}")
        if not self.geomgroups:
            raise ValueError("CameraConfig.geomgroups is empty: the camera would see nothing")
        bad = [g for g in self.geomgroups if not 0 <= g < mujoco.mjNGROUP]
        if bad:
            raise ValueError(
                f"CameraConfig.geomgroups must be in 0..{mujoco.mjNGROUP - 1}, got {bad}"
            )


def camera_rays(cfg: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole rays through pixel centres.

    Returns:
      origin: [3] camera centre (world, m).
      dirs: [height, width, 3] unit ray directions (world); dirs[i, j] is row i (0 = top), column j
        (0 = left).
    """
    focal = 0.5 * cfg.height / math.tan(math.radians(cfg.fovy_deg) / 2)  # in pixels
    up = (0.5 * cfg.height - (np.arange(cfg.height) + 0.5)) / focal  # rows go down the image
    right = ((np.arange(cfg.width) + 0.5) - 0.5 * cfg.width) / focal
    up, right = np.meshgrid(up, right, indexing="ij")
    # Image up is world +x, image right is world -y, forward is world -z.
    dirs = np.stack([up, -right, -np.ones_like(up)], axis=-1)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return np.asarray(cfg.position, dtype=np.float64), dirs


# ------------------------------------------------------------------------------------------------
# Ray-primitive intersections in the geom's local frame.
#
# Every function takes `pnt` [..., 3] (ray origin), `vec` [..., 3] (unit ray direction) and `size`
# [..., 3] (MuJoCo geom_size), broadcasting over the leading axes, and returns the distance to the
# nearest intersection at or after the origin, or +inf for a miss. Misses are handled by masking
# with jnp.where (no NaN/inf enters arithmetic), so the functions are safe under jit and vmap.
# Rays that start inside a geom return whatever root is next; the camera never does that.
# ------------------------------------------------------------------------------------------------


def _closest(*candidates: tuple[jax.Array, jax.Array]) -> jax.Array:
    """Smallest distance among (distance, hit) candidates, +inf where none hit."""
    best = None
    for t, hit in candidates:
        t = jnp.where(hit, t, jnp.inf)
        best = t if best is None else jnp.minimum(best, t)
    return best


def _nearest_root(a: jax.Array, b: jax.Array, det: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Nearest non-negative root of a t^2 + 2 b t + c = 0, given det = b^2 - a c.

    Returns (t, hit); t is finite (0) where there is no hit, so callers may use it in arithmetic.
    """
    ok = (det > 0) & (a > _PARALLEL_EPS)
    a = jnp.where(ok, a, 1.0)
    sq = jnp.sqrt(jnp.where(ok, det, 0.0))
    t0, t1 = (-b - sq) / a, (-b + sq) / a
    t = jnp.where(t0 >= 0, t0, t1)
    hit = ok & (t >= 0)
    return jnp.where(hit, t, 0.0), hit


def _sphere_root(pnt: jax.Array, vec: jax.Array, radius: jax.Array):
    """(t, hit) for a sphere of `radius` at the local origin.

    The discriminant is computed as a r^2 - |vec x pnt|^2 (Lagrange's identity) rather than
    b^2 - a c: the latter cancels catastrophically in float32 when the camera is far from a small
    sphere, which shows up as wrong depths near silhouettes.
    """
    a = jnp.sum(vec * vec, axis=-1)
    b = jnp.sum(vec * pnt, axis=-1)
    cross = jnp.cross(vec, pnt)
    det = a * radius**2 - jnp.sum(cross * cross, axis=-1)
    return _nearest_root(a, b, det)


def _tube_root(pnt: jax.Array, vec: jax.Array, radius: jax.Array, half_height: jax.Array):
    """(t, hit) for the round side of a z-aligned cylinder, |z| <= half_height (2-D quadratic)."""
    px, py, pz = pnt[..., 0], pnt[..., 1], pnt[..., 2]
    vx, vy, vz = vec[..., 0], vec[..., 1], vec[..., 2]
    a = vx * vx + vy * vy
    b = vx * px + vy * py
    cross = vx * py - vy * px
    t, hit = _nearest_root(a, b, a * radius**2 - cross**2)
    return t, hit & (jnp.abs(pz + t * vz) <= half_height)


def _disk_root(pnt: jax.Array, vec: jax.Array, radius: jax.Array, z0: jax.Array):
    """(t, hit) for the disk x^2 + y^2 <= radius^2 in the plane z = z0 (a cylinder cap)."""
    vz = vec[..., 2]
    ok = jnp.abs(vz) > _PARALLEL_EPS
    t = (z0 - pnt[..., 2]) / jnp.where(ok, vz, 1.0)
    x = pnt[..., 0] + t * vec[..., 0]
    y = pnt[..., 1] + t * vec[..., 1]
    return t, ok & (t >= 0) & (x * x + y * y <= radius**2)


def ray_plane(pnt: jax.Array, vec: jax.Array, size: jax.Array) -> jax.Array:
    """Plane z = 0, seen from its front (+z) side only, like MuJoCo.

    As in mj_ray, size[0] / size[1] are half-extents along x / y, and a size <= 0 makes the plane
    infinite along that axis.
    """
    vz = vec[..., 2]
    ok = vz < -_PARALLEL_EPS  # MuJoCo's planes are one-sided: rays from below pass through
    t = -pnt[..., 2] / jnp.where(ok, vz, -1.0)
    x = pnt[..., 0] + t * vec[..., 0]
    y = pnt[..., 1] + t * vec[..., 1]
    in_x = (size[..., 0] <= 0) | (jnp.abs(x) <= size[..., 0])
    in_y = (size[..., 1] <= 0) | (jnp.abs(y) <= size[..., 1])
    return _closest((t, ok & (t >= 0) & in_x & in_y))


def ray_sphere(pnt: jax.Array, vec: jax.Array, size: jax.Array) -> jax.Array:
    """Sphere of radius size[0] at the origin."""
    return _closest(_sphere_root(pnt, vec, size[..., 0]))


def ray_ellipsoid(pnt: jax.Array, vec: jax.Array, size: jax.Array) -> jax.Array:
    """Axis-aligned ellipsoid with semi-axes size[0:3]: a unit sphere after scaling by 1/size.

    The ray parameter is unchanged by the scaling, so the sphere's root is the distance.
    """
    return _closest(_sphere_root(pnt / size, vec / size, jnp.ones_like(size[..., 0])))


def ray_cylinder(pnt: jax.Array, vec: jax.Array, size: jax.Array) -> jax.Array:
    """Cylinder along z, radius size[0], half-height size[1]: round side and both flat caps."""
    r, h = size[..., 0], size[..., 1]
    return _closest(
        _tube_root(pnt, vec, r, h),
        _disk_root(pnt, vec, r, h),
        _disk_root(pnt, vec, r, -h),
    )


def ray_capsule(pnt: jax.Array, vec: jax.Array, size: jax.Array) -> jax.Array:
    """Capsule along z, radius size[0], half-length size[1]: round side plus two end spheres.

    Each end sphere only counts on its outer half (beyond the side's end), as in MuJoCo.
    """
    r, h = size[..., 0], size[..., 1]
    offset = jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), h], axis=-1)
    t_top, hit_top = _sphere_root(pnt - offset, vec, r)
    t_bot, hit_bot = _sphere_root(pnt + offset, vec, r)
    z_top = pnt[..., 2] + t_top * vec[..., 2]
    z_bot = pnt[..., 2] + t_bot * vec[..., 2]
    return _closest(
        _tube_root(pnt, vec, r, h),
        (t_top, hit_top & (z_top >= h)),
        (t_bot, hit_bot & (z_bot <= -h)),
    )


def ray_box(pnt: jax.Array, vec: jax.Array, size: jax.Array) -> jax.Array:
    """Box with half-sides size[0:3], by the slab method."""
    parallel = jnp.abs(vec) <= _PARALLEL_EPS
    inv = 1.0 / jnp.where(parallel, 1.0, vec)
    t1, t2 = (-size - pnt) * inv, (size - pnt) * inv
    # A ray parallel to a slab is inside it for all t, or for none.
    t_lo = jnp.where(parallel, -jnp.inf, jnp.minimum(t1, t2))
    t_hi = jnp.where(parallel, jnp.inf, jnp.maximum(t1, t2))
    in_parallel_slabs = jnp.all(~parallel | (jnp.abs(pnt) <= size), axis=-1)
    t_enter, t_exit = jnp.max(t_lo, axis=-1), jnp.min(t_hi, axis=-1)
    hit = in_parallel_slabs & (t_enter <= t_exit) & (t_exit >= 0)
    t = jnp.where(t_enter >= 0, t_enter, t_exit)
    return _closest((t, hit))


_INTERSECTORS: dict[int, Callable[[jax.Array, jax.Array, jax.Array], jax.Array]] = {
    int(_GT.mjGEOM_PLANE): ray_plane,
    int(_GT.mjGEOM_SPHERE): ray_sphere,
    int(_GT.mjGEOM_CAPSULE): ray_capsule,
    int(_GT.mjGEOM_ELLIPSOID): ray_ellipsoid,
    int(_GT.mjGEOM_CYLINDER): ray_cylinder,
    int(_GT.mjGEOM_BOX): ray_box,
}


# ------------------------------------------------------------------------------------------------
# Renderer
# ------------------------------------------------------------------------------------------------


def _is_transparent(mj_model: mujoco.MjModel, geom: int) -> bool:
    """True if mj_ray would skip the geom as invisible (alpha 0 in its rgba or material's)."""
    mat = mj_model.geom_matid[geom]
    rgba = mj_model.mat_rgba[mat] if mat >= 0 else mj_model.geom_rgba[geom]
    return bool(rgba[3] == 0)


def rendered_geoms(mj_model: mujoco.MjModel, cfg: CameraConfig) -> dict[int, np.ndarray]:
    """Geom ids the camera sees, grouped by geom type: {mjtGeom value: int array of ids}.

    Raises ValueError for a rendered geom of a type the camera cannot intersect.
    """
    by_type: dict[int, list[int]] = {}
    for geom in range(mj_model.ngeom):
        group = min(max(int(mj_model.geom_group[geom]), 0), mujoco.mjNGROUP - 1)
        if group not in cfg.geomgroups or _is_transparent(mj_model, geom):
            continue
        gtype = int(mj_model.geom_type[geom])
        if gtype not in _INTERSECTORS:
            name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, geom) or "<unnamed>"
            raise ValueError(
                f"geom {geom} ({name!r}) in group {group} has type {_GT(gtype).name}, which the "
                f"depth camera cannot render; supported types: "
                f"{', '.join(_GT(t).name for t in _INTERSECTORS)}. Move it to a group not in "
                f"CameraConfig.geomgroups={cfg.geomgroups}."
            )
        by_type.setdefault(gtype, []).append(geom)
    return {t: np.asarray(ids, dtype=np.int32) for t, ids in by_type.items()}


def _world_to_local(v: jax.Array, rot: jax.Array) -> jax.Array:
    """R^T v for rotations `rot` [..., 3, 3] (columns = geom axes in world) and vectors [..., 3].

    Written as elementwise products rather than an einsum: XLA can then fuse it into the
    intersection code instead of materialising a [pixels, geoms, 3] array per scene (which matters
    under vmap over thousands of scenes), and on GPUs it cannot silently run in TF32.
    """
    return (
        v[..., 0:1] * rot[..., 0, :] + v[..., 1:2] * rot[..., 1, :] + v[..., 2:3] * rot[..., 2, :]
    )


def _check_shape(name: str, x: jax.Array, shapes: tuple[tuple[int, ...], ...]) -> None:
    if tuple(x.shape) not in shapes:
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}, expected one of {list(shapes)} "
            "(call the renderer on one scene; jax.vmap it for batches)"
        )


def make_depth_renderer(
    mj_model: mujoco.MjModel, cfg: CameraConfig | None = None, *, ray_distance: bool = False
) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """Build `render(geom_xpos, geom_xmat, geom_size) -> depth[height, width]` (float32).

    Args:
      mj_model: fixes which geoms are rendered and their types (static); see `rendered_geoms`.
      cfg: the camera (default: CameraConfig()).
      ray_distance: if True, return the distance along each ray instead of z-depth.

    The returned function is pure JAX, for one scene: geom_xpos [ngeom, 3], geom_xmat [ngeom, 3, 3]
    or [ngeom, 9] (as in mjx.Data), geom_size [ngeom, 3] (as in mjx.Model; passed in so sizes may
    be randomised per scene). Wrap it in jax.jit / jax.vmap as needed. Computation runs in the
    inputs' float precision (float32 unless x64 is enabled).
    """
    cfg = CameraConfig() if cfg is None else cfg
    groups = rendered_geoms(mj_model, cfg)
    ngeom = mj_model.ngeom
    origin_np, dirs_np = camera_rays(cfg)
    dirs_np = dirs_np.reshape(-1, 3)
    cos_np = -dirs_np[:, 2]  # cosine between each ray and the optical axis (world -z)

    def render(geom_xpos: jax.Array, geom_xmat: jax.Array, geom_size: jax.Array) -> jax.Array:
        geom_xpos, geom_xmat, geom_size = map(jnp.asarray, (geom_xpos, geom_xmat, geom_size))
        _check_shape("geom_xpos", geom_xpos, ((ngeom, 3),))
        _check_shape("geom_xmat", geom_xmat, ((ngeom, 3, 3), (ngeom, 9)))
        _check_shape("geom_size", geom_size, ((ngeom, 3),))
        dtype = jnp.promote_types(geom_xpos.dtype, jnp.float32)
        origin = jnp.asarray(origin_np, dtype)
        dirs = jnp.asarray(dirs_np, dtype)
        xmat = geom_xmat.reshape(ngeom, 3, 3).astype(dtype)

        dist = jnp.full(dirs.shape[:1], jnp.inf, dtype)
        for gtype, ids in groups.items():  # static loop over geom types, not pixels or geoms
            rot = xmat[ids]  # [n, 3, 3], columns are the geom's axes in world coordinates
            pnt = _world_to_local(origin - geom_xpos[ids].astype(dtype), rot)  # [n, 3]
            vec = _world_to_local(dirs[:, None, :], rot[None])  # [pixels, n, 3]
            size = geom_size[ids].astype(dtype)
            t = _INTERSECTORS[gtype](pnt[None], vec, size[None])  # [pixels, n]
            dist = jnp.minimum(dist, jnp.min(t, axis=-1))

        if not ray_distance:
            dist = dist * jnp.asarray(cos_np, dtype)
        depth = jnp.where(dist < cfg.far, dist, cfg.far)  # also maps misses (+inf) to far
        return depth.reshape(cfg.height, cfg.width).astype(jnp.float32)

    return render


def make_ray_distance_renderer(
    mj_model: mujoco.MjModel, cfg: CameraConfig | None = None
) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """Like `make_depth_renderer`, but each pixel is the distance along its ray (as mj_ray)."""
    return make_depth_renderer(mj_model, cfg, ray_distance=True)
