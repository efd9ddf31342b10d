"""Exported programs kept beside the compilation cache (`mjx_sim.exported`): written once, read
back by a later call, keyed by what the program depends on, and computing what the traced
function does."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_sim import exported, rollout


def _plan(n=4):
    rng = np.random.default_rng(0)
    return rollout.Plan(variant=jnp.zeros(n, jnp.int32), radius=jnp.full(n, 0.03),
                        qpos0=jnp.asarray(rng.normal(size=(n, 14)), jnp.float32),
                        arm_targets=jnp.asarray(rng.normal(size=(n, 5, 6)), jnp.float32),
                        finger_open=jnp.full(n, 0.04), ik_error=jnp.zeros(n))


@jax.jit
def _engine(p: rollout.Plan) -> rollout.Result:
    """A stand-in engine of the real one's pytrees: Plan in, Result out."""
    q = jnp.tanh(p.qpos0 @ p.qpos0.T)[:, :7] + p.arm_targets.sum(axis=(1, 2))[:, None]
    return rollout.Result(object_qpos0=p.qpos0[:, :7], object_qpos=q, touched=q[:, 0] > 0,
                          max_speed=jnp.abs(q).max(axis=1), max_spin=p.radius * 2,
                          final_qpos=p.qpos0 * 2, object_qvel=q[:, :6],
                          contact_speed=p.finger_open, settle_s=p.ik_error + 1)


def _same(a, b) -> bool:
    """Bit for bit, NaN where NaN (a rollout's contact speed without a contact)."""
    return all(np.array_equal(np.asarray(x), np.asarray(y),
                              equal_nan=np.issubdtype(np.asarray(x).dtype, np.floating))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_engines_compiled_from_several_threads_register_the_pytrees_once(tmp_path):
    # first in the file: in a fresh test process the threads are the first to register
    import concurrent.futures

    plans = [_plan(n) for n in (2, 3, 6)]
    with concurrent.futures.ThreadPoolExecutor(3) as pool:
        runs = list(pool.map(lambda p: exported.compile(_engine, p, "threads",
                                                        folder=str(tmp_path)), plans))
    assert all(_same(run(p), _engine(p)) for run, p in zip(runs, plans, strict=True))
    assert len(os.listdir(tmp_path)) == 3


def test_a_program_is_exported_once_and_read_back_with_the_same_results(tmp_path, monkeypatch):
    plan = _plan()
    first = exported.compile(_engine, plan, "stand-in", 1, folder=str(tmp_path))
    kept = os.listdir(tmp_path)
    assert len(kept) == 1 and kept[0].endswith(exported.SUFFIX)
    # a later call reads the file instead of exporting: export would fail here
    monkeypatch.setattr(jax.export, "export", lambda fn: pytest.fail("exported again"))
    again = exported.compile(_engine, plan, "stand-in", 1, folder=str(tmp_path))
    out = again(plan)
    assert isinstance(out, rollout.Result)
    assert _same(out, first(plan)) and _same(out, _engine(plan))


def test_the_key_changes_with_the_parts_and_the_shapes_never_with_nothing():
    plan = _plan()
    k = exported.key(plan, "stand-in", 1)
    assert k == exported.key(_plan(), "stand-in", 1)
    assert k != exported.key(plan, "stand-in", 2)
    assert k != exported.key(_plan(5), "stand-in", 1)
    assert len(exported.source_digest()) == 64


def test_an_unreadable_entry_warns_once_and_is_exported_again(tmp_path, capsys):
    plan = _plan()
    path = tmp_path / (exported.key(plan, "corrupt") + exported.SUFFIX)
    path.write_bytes(b"not a program")
    exported._warned.clear()
    out = exported.compile(_engine, plan, "corrupt", folder=str(tmp_path))(plan)
    assert _same(out, _engine(plan))
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "unreadable exported program" in err
    assert path.read_bytes() != b"not a program"  # replaced by the program


def test_kept_by_default_on_a_cpu_and_as_the_environment_says(monkeypatch, tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        _check_enabled(monkeypatch, tmp_path)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def _check_enabled(monkeypatch, tmp_path):
    monkeypatch.delenv(exported.ENV, raising=False)
    assert jax.default_backend() == "cpu" and exported.enabled()
    assert exported.default_folder() == os.path.join(str(tmp_path), exported.FOLDER)
    monkeypatch.setenv(exported.ENV, "0")
    assert not exported.enabled() and exported.default_folder() is None
    monkeypatch.setenv(exported.ENV, "1")
    assert exported.enabled()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert exported.enabled()  # on where asked for
    monkeypatch.delenv(exported.ENV)
    assert not exported.enabled() and exported.default_folder() is None  # a GPU: off
    monkeypatch.setenv(exported.ENV, "yes")
    with pytest.raises(ValueError, match="MJX_SIM_EXPORTED must be 0 or 1"):
        exported.enabled()


def test_without_the_compilation_cache_nothing_is_kept():
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert exported.default_folder() is None
        plan = _plan()
        assert _same(exported.compile(_engine, plan, "off")(plan), _engine(plan))
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


@pytest.mark.slow
def test_the_mjx_engine_through_its_exported_program_gives_bit_identical_results(tmp_path):
    from mjx_sim import dataset, scene

    configs = dataset.StageConfigs()
    values = scene.object_size_values(configs.scene.objects, "sphere", 2)
    models = dataset.object_models(configs, "sphere", values)
    engine = rollout.make_mjx_engine(models, configs.scene, configs.action,
                                     rollout_cfg=configs.rollout)
    rng = np.random.default_rng(1)
    n = 4
    plan = rollout.plan_batch(rollout.row_planner(configs.scene, configs.action),
                              configs.scene.objects, "sphere", values, rng.integers(0, 2, n),
                              np.zeros((n, 3)), rng.uniform(0.26, 0.31, n),
                              rng.uniform(0, 2 * np.pi, n), rng.integers(0, 3, n))
    direct = engine.lower(plan).compile()(plan)
    through = exported.compile(engine, plan, "sphere test", folder=str(tmp_path))(plan)
    assert _same(direct, through)

