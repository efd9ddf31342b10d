"""Contact sets of a finger pad against the object's convex prism, C MuJoCo against MJX.

The two engines' grasps of the cup differ with the open gripper (docs/simulation.md, "MJX
against C MuJoCo"). These tests pin down where: for a pad face on a prism face both engines find
the same four corners; for a pad face on a prism edge C MuJoCo finds the edge's two ends, MJX's
box-convex collider always fills its four contact slots and so repeats them, and every repeated
contact is one more constraint row at that point. `mjx_contacts.unique_contacts`, which the
project's MJX engine traces under, reports each point once, as C MuJoCo does. If a MuJoCo release
changes any of this, the parity figures in the docs need measuring again.
"""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_sim import mjx_contacts, physics, scene

PENETRATION = 0.001  # m


def _pad_and_prism(yaw_deg: float) -> mujoco.MjModel:
    """The cup body's collider (v3's prism) turned by yaw about its axis, and one v3 finger pad
    pressed 1 mm into it along +x, its face normal to x."""
    cfg = physics.get("v3").scene
    o, g = cfg.objects, cfg.gripper
    assert g.finger_shape == "pad" and o.cylinder_collider == "mesh"
    half_h = o.cup_height / 2
    mesh = scene._prism_mesh("prism", o.cup_radius, half_h, o.mesh_sides)
    angles = np.arange(o.mesh_sides) * 2 * np.pi / o.mesh_sides + np.deg2rad(yaw_deg)
    reach = o.cup_radius * np.cos(angles).max()  # the prism's extent along +x
    half = [g.finger_radius, g.finger_spread + g.finger_radius, g.finger_length / 2]
    xml = f"""<mujoco><asset>{mesh}</asset><worldbody>
      <body pos="0 0 {half_h}" euler="0 0 {yaw_deg}"><freejoint/>
        <geom type="mesh" mesh="prism" density="{o.density}"/></body>
      <body pos="{reach + half[0] - PENETRATION} 0 {half_h}">
        <geom type="box" size="{' '.join(map(str, half))}"/></body>
    </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _c_contacts(m):
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return np.array([d.contact[i].pos for i in range(d.ncon)])


def _collision(unique: bool):
    def collide(mx, dx):
        with mjx_contacts.unique_contacts(unique):
            return mjx.collision(mx, mjx.kinematics(mx, dx))

    return jax.jit(collide)


@pytest.fixture(scope="module")
def mjx_contacts_of():
    """(model, unique) -> the active contacts' positions in MJX; one compiled collision each way
    for every yaw (the models differ in the body's orientation only)."""
    compiled = {u: _collision(u) for u in (False, True)}

    def contacts(m, unique=False):
        mx = mjx.put_model(m)
        c = compiled[unique](mx, mjx.make_data(mx))._impl.contact
        return np.asarray(c.pos)[np.asarray(c.dist) < 0]

    return contacts


def _distinct(points, tol=1e-4):
    out = []
    for p in points:
        if not any(np.linalg.norm(p - q) < tol for q in out):
            out.append(p)
    return np.array(out)


def _same_set(a, b, tol=2e-3):
    """Each point of a within tol of one of b and back (the engines place a contact midway
    between the surfaces, to within the 1 mm penetration)."""
    close = np.linalg.norm(a[:, None] - b[None], axis=-1) < tol
    return close.any(1).all() and close.any(0).all()


@pytest.mark.parametrize("unique", [False, True])
def test_face_on_face_gives_the_same_four_corners(mjx_contacts_of, unique):
    """Yaw 9 degrees (half of the 20-gon's 18): a prism face parallel to the pad. Four distinct
    corners in both engines, which removing repeats leaves alone."""
    m = _pad_and_prism(9.0)
    c, x = _c_contacts(m), mjx_contacts_of(m, unique)
    assert len(c) == 4 and len(x) == 4
    assert len(_distinct(x)) == 4
    assert _same_set(c, x)


@pytest.mark.parametrize("yaw", [0.0, 3.0])
def test_face_on_edge_repeats_contacts_in_mjx_unless_unique(mjx_contacts_of, yaw):
    """Yaw 0 or 3 degrees: a vertical prism edge against the pad. C MuJoCo: the edge's two ends
    inside the pad, once each. MJX: four contacts at the same two points; with its repeats
    removed, the two points once each, as in C."""
    m = _pad_and_prism(yaw)
    c, x, u = _c_contacts(m), mjx_contacts_of(m), mjx_contacts_of(m, unique=True)
    assert len(c) == 2 and len(_distinct(c)) == 2
    assert len(x) == 4 and len(_distinct(x)) == 2
    assert _same_set(c, _distinct(x))
    assert len(u) == 2 and _same_set(c, u)
    # the two ends are the pad's top and bottom (10 cm apart along the edge)
    assert abs(c[0, 2] - c[1, 2]) == pytest.approx(physics.get("v3").scene.gripper.finger_length,
                                                   abs=2e-3)


def test_unique_contacts_restores_mjx_colliders():
    """The context changes MJX's collider table while it is open (nested too) and restores it."""
    from mujoco.mjx._src import collision_driver

    before = dict(collision_driver._COLLISION_FUNC)
    with mjx_contacts.unique_contacts():
        inside = dict(collision_driver._COLLISION_FUNC)
        with mjx_contacts.unique_contacts():
            assert dict(collision_driver._COLLISION_FUNC) == inside  # not wrapped twice
        with mjx_contacts.unique_contacts(False):
            assert dict(collision_driver._COLLISION_FUNC) == inside
    assert dict(collision_driver._COLLISION_FUNC) == before
    changed = {k for k in before if inside[k] is not before[k]}
    assert changed == {k for k, f in before.items() if f.ncon > 1}
    assert all(inside[k].ncon == before[k].ncon for k in before)


def test_unique_contacts_without_mjxs_table_is_a_clear_error(monkeypatch):
    from mujoco.mjx._src import collision_driver

    monkeypatch.delattr(collision_driver, "_COLLISION_FUNC")
    with pytest.raises(RuntimeError, match="unique_contacts=False"):
        with mjx_contacts.unique_contacts():
            pass
    with mjx_contacts.unique_contacts(False):  # switched off: nothing needed
        pass


def _collision_pass_geoms(m: mujoco.MjModel) -> np.ndarray:
    mx = mjx.put_model(m)
    return np.asarray(jax.jit(mjx.collision)(mx, mjx.make_data(mx))._impl.contact.geom)


def _scene_model(object_type: str) -> mujoco.MjModel:
    from mjx_sim import dataset

    configs = dataset.StageConfigs()
    values = scene.object_size_values(configs.scene.objects, object_type,
                                      configs.dataset.n_object_values)
    return dataset.object_models(configs, object_type, values[:1])[0]


@pytest.mark.parametrize("object_type", [
    "sphere", pytest.param("cup", marks=pytest.mark.slow),  # the cup's pass: ~9 s to compile
    pytest.param("cylinder", marks=pytest.mark.slow)])
def test_contact_slots_read_off_the_grouping_are_those_of_a_collision_pass(object_type):
    """The engine reads its contact slots' geom pairs off MJX's static grouping instead of
    compiling a collision pass: the same pairs in the same order, for each scene."""
    m = _scene_model(object_type)
    geoms = mjx_contacts.contact_geoms(mjx.put_model(m))
    np.testing.assert_array_equal(geoms, _collision_pass_geoms(m))
    assert len(geoms) > 0


def test_contact_slots_picked_at_run_time_are_not_read_off_the_grouping():
    """With a broad phase (max_geom_pairs) the slots are chosen while the program runs: no
    static list, so the engine falls back on a collision pass."""
    spec = mujoco.MjSpec.from_string(scene.scene_xml(physics.get("v3").scene, "sphere", 0.05))
    spec.add_numeric(name="max_geom_pairs", data=[2])
    assert mjx_contacts.contact_geoms(mjx.put_model(spec.compile())) is None
    assert mjx_contacts.contact_geoms(mjx.put_model(_scene_model("sphere"))) is not None
