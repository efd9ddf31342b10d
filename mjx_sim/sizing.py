"""An object's MJX model as a function of its radius, traceable: one compiled program simulates
cylinders and spheres of any radius (the live exploration's candidates), not one model per size.

MuJoCo derives an object's mass and inertia from its geometry, and from them the constants the
solver uses (`body_invweight0`, `dof_invweight0`, `dof_M0`, subtree masses), when it compiles a
model; a vmapped `geom_size` changes none of them (mujoco issue 1607). `make_sizer` returns
`sized(radius) -> mjx.Model`: a reference model with every field that depends on the object's
radius recomputed from the radius (`scene.object_mass_inertia` for mass and inertia), equal to
the model MuJoCo compiles at that radius (tests/test_sizing.py checks every field against
`mujoco.MjSpec`-compiled models). Fields MJX does not read (`stat.extent`, `stat.center`,
`stat.meansize`, `light_poscom0`: visualisation) keep the reference's values.

The invariants it relies on: the object is a child of the world on a free joint whose principal
axes are its frame's (`body_iquat` = identity), so its block of the mass matrix at qpos0 is
diag(m, m, m, I); a mesh collider is the `scene` prism with its vertices on the true radius, so
its vertices, faces and bounding box scale with the radius in x and y and its normals do not.
"""

from __future__ import annotations

import contextlib
import io

import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_sim import scene

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

SIZED_TYPES = ("cylinder", "sphere")


def reference_radius(objects: scene.ObjectConfig, object_type: str) -> float:
    """The radius of the reference model: the middle of the type's range."""
    lo, hi = {"cylinder": objects.cylinder_radius_range,
              "sphere": objects.sphere_radius_range}[object_type]
    return (lo + hi) / 2


def make_sizer(scene_cfg: scene.SceneConfig, object_type: str):
    """Returns (reference MjModel, sized(radius) -> mjx.Model) for a cylinder or sphere scene.

    sized is traceable (jit, vmap over radius); the radius need not lie on the dataset's grid,
    and outside the type's range it is still the exact model of that radius.
    """
    if object_type not in SIZED_TYPES:
        raise ValueError(f"only {SIZED_TYPES} have a size to vary, got {object_type!r}")
    objects = scene_cfg.objects
    r_ref = reference_radius(objects, object_type)
    model = mujoco.MjModel.from_xml_string(scene.scene_xml(scene_cfg, object_type, r_ref))
    mx = mjx.put_model(model)
    body = model.body("object").id
    if model.body_parentid[body] != 0 or not np.allclose(model.body_iquat[body], [1, 0, 0, 0]):
        raise ValueError("the object must hang from the world with principal axes on its frame")
    jnt = model.joint("object")
    qadr, dadr = int(jnt.qposadr[0]), int(jnt.dofadr[0])
    others_mass = float(model.body_mass.sum() - model.body_mass[body])
    collider = model.geom("obj_body").id
    mesh = model.geom_type[collider] == mujoco.mjtGeom.mjGEOM_MESH
    half_height = objects.cylinder_height / 2
    xy = jnp.asarray([1.0, 1.0, 0.0])  # what scales with the radius: x and y, not z

    def sized(radius) -> mjx.Model:
        r = jnp.asarray(radius, jnp.float32)
        mass, inertia = scene.object_mass_inertia(objects, object_type, r, xp=jnp)
        body_mass = mx.body_mass.at[body].set(mass)
        inv_rot = jnp.mean(1.0 / inertia)
        dof_m0 = mx.dof_M0.at[dadr:dadr + 6].set(jnp.concatenate([jnp.stack([mass] * 3),
                                                                   inertia]))
        fields = dict(
            body_mass=body_mass,
            body_inertia=mx.body_inertia.at[body].set(inertia),
            body_subtreemass=mx.body_subtreemass.at[0].set(others_mass + mass).at[body].set(mass),
            body_invweight0=mx.body_invweight0.at[body].set(jnp.stack([1.0 / mass, inv_rot])),
            dof_invweight0=mx.dof_invweight0.at[dadr:dadr + 3].set(1.0 / mass)
            .at[dadr + 3:dadr + 6].set(inv_rot),
            dof_M0=dof_m0,
            stat=mx.stat.replace(meaninertia=jnp.mean(dof_m0), meanmass=jnp.mean(body_mass[1:])),
        )
        size, aabb, rbound = mx.geom_size, mx.geom_aabb, mx.geom_rbound
        if object_type == "sphere":
            size = size.at[collider, 0].set(r)
            aabb = aabb.at[collider, 3:].set(r)
            rbound = rbound.at[collider].set(r)
            # the sphere rests on its radius: the body's default pose sits at that height
            fields.update(body_pos=mx.body_pos.at[body, 2].set(r),
                          qpos0=mx.qpos0.at[qadr + 2].set(r),
                          qpos_spring=mx.qpos_spring.at[qadr + 2].set(r))
        else:
            exact = model.geom("obj_visual").id if mesh else collider
            size = size.at[exact, 0].set(r)
            aabb = aabb.at[exact, 3:5].set(r)
            rbound = rbound.at[exact].set(jnp.sqrt(r * r + half_height**2))
        if mesh:
            scale = 1.0 + (r / r_ref - 1.0) * xy  # [s, s, 1]
            size = size.at[collider].set(mx.geom_size[collider] * scale)
            box = mx.geom_aabb[collider] * jnp.concatenate([scale, scale])
            aabb = aabb.at[collider].set(box)
            rbound = rbound.at[collider].set(jnp.linalg.norm(box[3:]))
            fields["geom_pos"] = mx.geom_pos.at[collider].set(mx.geom_pos[collider] * scale)
            convex = list(mx._impl.mesh_convex)
            i = int(model.geom_dataid[collider])
            convex[i] = convex[i].replace(vert=convex[i].vert * scale,
                                          face=convex[i].face * scale)
            fields["_impl"] = mx._impl.replace(mesh_convex=tuple(convex))
        return mx.replace(geom_size=size, geom_aabb=aabb, geom_rbound=rbound, **fields)

    return model, sized
