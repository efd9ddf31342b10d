"""The physical-fidelity report (mjx_sim.fidelity) and the physics variants (mjx_sim.physics):
known answers for the geometry, real C-engine interactions under v2 (a grasp that holds, a push
that comes to rest), the chaos index and learnability floor on cases with known answers, and the
CLI's bad input."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import configs as cfg_mod
from mjx_sim import actions, dataset, fidelity, physics, rollout

TINY = dataset.DatasetConfig(n_object_values=2, n_path_radii=1, n_directions=4, engine="c",
                             batch_size=72, physics="v2")


def _quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]


def test_tilt_and_yaw_of_known_rotations():
    assert fidelity.tilt_deg(_quat([1, 0, 0], np.pi / 2)) == pytest.approx(90.0)
    assert fidelity.tilt_deg(_quat([0, 1, 0], np.radians(30))) == pytest.approx(30.0)
    assert fidelity.tilt_deg(_quat([0, 0, 1], 2.0)) == pytest.approx(0.0, abs=1e-6)
    q0, q1 = _quat([0, 0, 1], np.radians(350)), _quat([0, 0, 1], np.radians(10))
    assert fidelity.abs_dyaw_deg(q0, q1) == pytest.approx(20.0)  # across the wrap
    assert fidelity.abs_dyaw_deg(q0, q0) == pytest.approx(0.0, abs=1e-9)
    assert fidelity.abs_dyaw_deg(_quat([0, 0, 1], 0.0), _quat([0, 0, 1], np.pi)) == \
        pytest.approx(180.0)


@pytest.fixture(scope="module")
def v2_configs():
    return dataset.StageConfigs.for_dataset(dataset.DatasetConfig(physics="v2"))


@pytest.fixture(scope="module")
def v2_plan(v2_configs):
    planner = rollout.row_planner(v2_configs.scene, v2_configs.action)

    def make(object_type, value, phis, gripper):
        n = len(phis)
        return rollout.plan_batch(planner, v2_configs.scene.objects, object_type,
                                  np.array([value]), np.zeros(n, int), np.zeros((n, 3)),
                                  np.full(n, 0.28), np.asarray(phis), np.full(n, gripper))

    return make


def _c_engine(configs, object_type, value):
    models = dataset.object_models(configs, object_type, np.array([value]))
    return rollout.make_c_engine(models, configs.scene, configs.action,
                                 rollout_cfg=configs.rollout)


def test_v2_grasp_of_a_cylinder_stays_upright_through_the_lift(v2_configs, v2_plan):
    phis = np.linspace(0, 2 * np.pi, 4, endpoint=False)
    res = _c_engine(v2_configs, "cylinder", 0.03)(v2_plan("cylinder", 0.03, phis, 2))
    _, lifted, valid = rollout.outcomes(res, v2_configs.rollout)
    assert valid.all() and lifted.all()
    q0, q1 = np.asarray(res.object_qpos0)[:, 3:], np.asarray(res.object_qpos)[:, 3:]
    np.testing.assert_array_less(fidelity.tilt_deg(q1), fidelity.HOLD_DEG)
    np.testing.assert_array_less(fidelity.abs_dyaw_deg(q0, q1), fidelity.HOLD_DEG)
    # the reach slowed before contact: the hand met the cylinder at the slow speed
    np.testing.assert_allclose(res.contact_speed, v2_configs.action.slow_speed, atol=0.05)


def test_v2_pushed_sphere_comes_to_rest_within_the_bound(v2_configs, v2_plan):
    res = _c_engine(v2_configs, "sphere", 0.05)(v2_plan("sphere", 0.05, [0.0, 2.0], 0))
    outcome, lifted, valid = rollout.outcomes(res, v2_configs.rollout)
    assert valid.all() and not lifted.any()
    assert np.all(np.linalg.norm(outcome[:, :2], axis=1) > 0.02)  # it was pushed
    assert np.all(res.settle_s < v2_configs.action.settle_time)  # read before the bound
    np.testing.assert_array_less(np.linalg.norm(res.object_qvel[:, :3], axis=1),
                                 v2_configs.rollout.rest_speed)


def test_fingers_closing_at_1_m_s_hold_a_thin_cylinder_that_v2s_slam_squeezes_out():
    """A 1.5 cm cylinder, open gripper, eight directions, C MuJoCo: v2's fingers reach several
    m/s within a tick and pass through it (they end closed on nothing, past the axis, and the
    cylinder lies on the table); v3's hold it in every direction."""

    lifted, fingers = {}, {}
    for name in ("v2", "v3"):
        cfg = dataset.StageConfigs.for_dataset(dataset.DatasetConfig(physics=name))
        planner = rollout.row_planner(cfg.scene, cfg.action)
        phis = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        plan = rollout.plan_batch(planner, cfg.scene.objects, "cylinder", np.array([0.015]),
                                  np.zeros(8, int), np.zeros((8, 3)), np.full(8, 0.27), phis,
                                  np.full(8, 2))
        res = _c_engine(cfg, "cylinder", 0.015)(plan)
        _, lifted[name], valid = rollout.outcomes(res, cfg.rollout)
        assert valid.all()
        fingers[name] = np.asarray(res.final_qpos)[:, 6]  # the left finger's half gap (m)
    assert lifted["v3"].all() and np.all(fingers["v3"] > 0.005)
    assert lifted["v2"].sum() <= 2 and np.sum(fingers["v2"] < 0) >= 6


@pytest.fixture(scope="module")
def tiny_v2(v2_configs):
    return dataset.generate(dataclasses.replace(v2_configs, dataset=TINY), progress=False,
                            log=None)


@pytest.mark.slow  # about 7 s
def test_chaos_index_of_a_deterministic_case_is_zero(tiny_v2):
    c = fidelity.chaos_index(tiny_v2, sample=12, displacement=0.0)
    assert c["valid_pairs"] == 12 and c["chaos_index"] == 0.0
    assert c["same_as_stored"] == 1.0  # the C engine reproduces the stored outcomes
    moved = fidelity.chaos_index(tiny_v2, sample=12, displacement=0.01)
    assert moved["chaos_index"] > 0.0


def _synthetic(outcome_fn, n=600, seed=0):
    rng = np.random.default_rng(seed)
    grip = rng.integers(0, 3, n)
    action = actions.action_vector(rng.uniform(0.26, 0.31, n), rng.uniform(0, 2 * np.pi, n),
                                   grip)
    types = rng.integers(0, 3, n).astype(np.int8)
    param = rng.uniform(0.03, 0.07, n).astype(np.float32)
    outcome = outcome_fn(rng, action, param).astype(np.float32)
    z = np.zeros(n, bool)
    return dataset.Dataset(
        object_type=types, object_index=np.zeros(n, np.int16), object_param=param,
        image_index=np.zeros(n, np.int32), action=action, outcome=outcome, lifted=z,
        valid=~z, touched=~z, noise=np.zeros((n, 3), np.float32),
        ik_error=np.zeros(n, np.float32), final_qpos=np.zeros((n, 15), np.float32),
        images=np.zeros((1, 4, 4), np.float32),
        metadata={"object_types": ["cup", "cylinder", "sphere"],
                  "gripper_states": list(actions.GRIPPER_STATES)})


def test_learnability_floor_separates_a_function_from_noise():
    def smooth(rng, a, p):
        return np.column_stack([np.cos(a[:, 1]), np.sin(a[:, 1]), 10 * p, a[:, 0], a[:, 3]])

    def noise(rng, a, p):
        return rng.uniform(0, 1, (len(a), 5))

    learnable = fidelity.learnability_floor(_synthetic(smooth))
    random = fidelity.learnability_floor(_synthetic(noise))
    # a function of the inputs is nearly learned; pure noise leaves its whole variance
    assert learnable["mse"] < 0.1 * learnable["outcome_variance"]
    assert random["mse"] > 0.9 * random["outcome_variance"]
    assert sum(random["share_by_dimension"].values()) == pytest.approx(1.0)


def test_the_floor_fits_on_the_threads_it_is_given(monkeypatch):
    """threads bounds the OpenMP pool of every fit (the sweep hands a share of the cores to
    the report beside its stages); below 10,000 rows the default is one thread."""
    import threadpoolctl

    seen = []
    monkeypatch.setattr(fidelity, "_fit_fold", lambda *a: seen.append(max(
        (p["num_threads"] for p in threadpoolctl.threadpool_info()
         if p["user_api"] == "openmp"), default=None)))
    data = _synthetic(lambda rng, a, p: rng.uniform(0, 1, (len(a), 5)))
    from sklearn.ensemble import HistGradientBoostingRegressor  # noqa: F401  (loads OpenMP)

    if not any(p["user_api"] == "openmp" for p in threadpoolctl.threadpool_info()):
        pytest.skip("scikit-learn without an OpenMP runtime")
    fidelity.learnability_floor(data, folds=2, threads=2)
    fidelity.learnability_floor(data, folds=2)
    assert seen == [2, 2, 1, 1]
    with pytest.raises(ValueError, match="threads must be >= 1"):
        fidelity.learnability_floor(data, threads=0)


def test_kinematic_report_of_a_generated_dataset(tiny_v2):
    r = fidelity.kinematic_report(tiny_v2)
    assert r["physics"] == "v2" and not r["missing_fields"]
    assert set(r["by_category"]) == set(fidelity.CATEGORIES)
    assert r["by_category"]["n_close"]["lifted"] == 0
    assert r["all"]["contact_speed_m_s"]["median"] < 0.25
    json.dumps(r)  # JSON-ready
    text = "\n".join(fidelity.markdown(r))
    assert "cylinder/open" in text and "held" in text


def _format_1_copy(src, dst):
    """A file as written before format 2: without the read-out fields."""
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if k not in dataset.ADDED_IN_FORMAT_2}
    meta = json.loads(str(arrays.pop("metadata")))
    meta["format_version"] = 1
    meta["checksum"] = dataset._checksum(arrays)
    with open(dst, "wb") as f:
        np.savez(f, metadata=np.array(json.dumps(meta)), **arrays)


def test_cli_bad_input_and_an_old_dataset(tiny_v2, tmp_path, capsys):
    assert fidelity.main([str(tmp_path / "missing.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert fidelity.main([str(tmp_path / "junk.npz")]) == 2
    path = str(tmp_path / "d.npz")
    dataset.save(tiny_v2, path)
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["outcome"] = arrays["outcome"] + 1.0
    with open(tmp_path / "tampered.npz", "wb") as f:
        np.savez(f, **arrays)
    assert fidelity.main([str(tmp_path / "tampered.npz")]) == 2
    assert "checksum" in capsys.readouterr().err
    old = str(tmp_path / "old.npz")
    _format_1_copy(path, old)
    out_json = tmp_path / "f.json"
    assert fidelity.main([old, "--sample", "0", "--no-floor", "--out", str(out_json)]) == 0
    captured = capsys.readouterr()
    assert "object_qvel, contact_speed, settle_s" in captured.err
    assert "cylinder/open" in captured.out
    r = json.loads(out_json.read_text())
    assert r["missing_fields"] == list(dataset.ADDED_IN_FORMAT_2) and "chaos" not in r
    assert "readout_speed_m_s" not in r["all"]  # what can't be measured is left out


def test_physics_variants_and_their_keys():
    assert physics.DEFAULT == "v3" and set(physics.VARIANTS) >= {
        "v1", "v2", "v2_table_friction_1", "v2_no_rolling", "v3"}
    with pytest.raises(ValueError, match="unknown physics"):
        dataset.DatasetConfig(physics="v9")
    # v3 is v2 with a finger closing speed, nothing else
    v2, v3 = physics.get("v2"), physics.get("v3")
    assert v2.scene.gripper.close_speed is None and v3.scene.gripper.close_speed == 1.0
    assert v3 == dataclasses.replace(v2, scene=dataclasses.replace(
        v2.scene, gripper=dataclasses.replace(v2.scene.gripper, close_speed=1.0)))
    v1 = physics.get("v1")
    assert v1.scene == dataset.StageConfigs.for_dataset(
        dataset.DatasetConfig(physics="v1")).scene
    # v1 keeps the dataset stage keys sweeps had before physics variants existed
    keys = {"tiny": "04d3287b8cbbd06a", "smoke": "46f26ca934ddf151",
            "paper": "ebba61b86a6dc747"}
    for name, key in keys.items():
        d = dataclasses.replace(cfg_mod.get_preset(name).dataset, physics="v1")
        stage = dataset.StageConfigs.for_dataset(d)
        assert cfg_mod.config_hash(d, dataclasses.replace(
            stage, dataset=dataset.DatasetConfig(physics="v1"))) == key
        v2 = cfg_mod.get_preset(name).dataset
        assert cfg_mod.config_hash(v2, dataset.StageConfigs.for_dataset(v2)) != key
    single = {n: physics.get(n) for n in ("v2_table_friction_1", "v2_no_rolling")}
    v2 = physics.get("v2")
    assert single["v2_table_friction_1"].scene.table_friction == 1.0 != v2.scene.table_friction
    assert single["v2_no_rolling"].scene.objects.rolling_friction == 0.0
    assert single["v2_no_rolling"].action == v2.action


def test_slow_ends_of_the_arc():
    cfg = physics.get("v2").action
    pos, _ = actions.tool_path(cfg, np.array([0.75, 0.0]), 0.28, 0.3)
    speed = np.linalg.norm(np.diff(np.asarray(pos), axis=0), axis=1) / cfg.control_dt
    lowest = int(round(cfg.reach_time / cfg.control_dt))
    slow_ticks = int(cfg.slow_descent / cfg.slow_speed / cfg.control_dt)
    np.testing.assert_allclose(speed[lowest - slow_ticks + 1:lowest - 1], cfg.slow_speed,
                               atol=2e-3)
    assert speed.max() < 1.0 and speed[0] < 0.01  # from rest, never at v1's 1 m/s
    with pytest.raises(ValueError, match="slow part"):
        dataclasses.replace(cfg, reach_time=0.5)
    with pytest.raises(ValueError, match="quarter arc"):
        dataclasses.replace(cfg, slow_descent=0.5)


def test_configs_of_rebuilds_the_stage_configs_and_refuses_unknown_fields(tiny_v2, v2_configs):
    assert dataset.configs_of(tiny_v2) == dataclasses.replace(v2_configs, dataset=TINY)
    configs = dict(tiny_v2.metadata["configs"])
    configs["scene"] = dict(configs["scene"], warp_drive=1)
    bad = dataclasses.replace(tiny_v2, metadata=dict(tiny_v2.metadata, configs=configs))
    with pytest.raises(dataset.DatasetError, match="does not know"):
        dataset.configs_of(bad)
