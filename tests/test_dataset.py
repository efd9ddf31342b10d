"""The dataset: grid, generation, depth images stored once, file format, integrity checks."""

import dataclasses
import functools
import json
import zipfile

import numpy as np
import pytest

from experiments import dataset as dataset_cli
from mjx_sim import dataset, scene

TINY = dataset.DatasetConfig(n_object_values=2, n_path_radii=1, n_directions=3, engine="c",
                             seed=3)


@pytest.fixture(scope="module")
def tiny(configs):
    return dataset.generate(dataclasses.replace(configs, dataset=TINY), progress=False, log=None)


def test_grid_size_and_presets():
    assert dataset.PRESETS["paper"].n_interactions == 46_656 == 3 * 3 * 5184
    assert TINY.n_interactions == 3 * 3 * 2 * 1 * 3
    t, g, v, r, p = dataset.grid(TINY)
    assert len(set(zip(t, g, v, r, p, strict=True))) == TINY.n_interactions


@pytest.mark.parametrize("kwargs", [dict(n_directions=0), dict(engine="gpu"),
                                    dict(object_types=("teapot",)), dict(noise_xy=-1.0),
                                    dict(gripper_states=("fist",))])
def test_bad_dataset_config(kwargs):
    with pytest.raises(ValueError):
        dataset.DatasetConfig(**kwargs)


def test_generated_arrays(tiny):
    n = TINY.n_interactions
    assert len(tiny) == n
    assert tiny.action.shape == (n, 5) and tiny.outcome.shape == (n, 5)
    np.testing.assert_array_equal(tiny.action[:, 2:].sum(1), 1.0)
    assert tiny.images.shape == (3 * TINY.n_object_values, 128, 128)  # once per object
    assert np.isfinite(tiny.outcome[tiny.valid]).all()
    np.testing.assert_allclose(np.square(tiny.outcome[tiny.valid, 3:]).sum(1), 1.0, atol=1e-5)
    assert tiny.metadata["engine"] == "c" and tiny.metadata["seed"] == 3
    assert "mjx_contacts" not in tiny.metadata  # an MJX option: C files stay as they were
    assert not tiny.lifted[tiny.gripper == 0].any()
    # noise is per interaction and seeded
    assert np.std(tiny.noise[:, 0]) > 0 and abs(np.std(tiny.noise[:, 0]) - 0.005) < 0.003


def test_images_belong_to_their_objects(tiny, configs):
    """Each interaction's image shows its own object: sphere tops at camera height - 2r,
    cylinder tops at camera height - h, and the cup's handle turns with its yaw."""
    cam_z = configs.camera.position[2]
    centre = configs.camera.height // 2
    for i in np.flatnonzero(tiny.object_type == scene.OBJECT_TYPES.index("sphere")):
        img = tiny.images[tiny.image_index[i]]
        assert img.min() == pytest.approx(cam_z - 2 * tiny.object_param[i], abs=2e-3)
    for i in np.flatnonzero(tiny.object_type == scene.OBJECT_TYPES.index("cylinder")):
        img = tiny.images[tiny.image_index[i]]
        assert img[centre, centre] == pytest.approx(cam_z - 0.15, abs=1e-4)
    cups = np.unique(tiny.image_index[tiny.object_type == 0])
    assert len(cups) == 2 and not np.allclose(tiny.images[cups[0]], tiny.images[cups[1]])


def test_save_load_roundtrip(tiny, tmp_path):
    path = tmp_path / "d.npz"
    dataset.save(tiny, str(path))
    back = dataset.load(str(path))
    for name in dataset.ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(tiny, name))
    assert back.metadata["configs"] == json.loads(json.dumps(tiny.metadata["configs"]))
    assert not list(tmp_path.glob("*.tmp*"))  # the temporary file was renamed away


def _rewrite(src, dst, change):
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    change(arrays)
    with open(dst, "wb") as f:
        np.savez(f, **arrays)


def test_tampered_truncated_and_foreign_files_fail(tiny, tmp_path):
    path = str(tmp_path / "d.npz")
    dataset.save(tiny, path)

    def flip_outcome(a):
        a["outcome"] = a["outcome"].copy()
        a["outcome"][0, 0] += 1.0

    _rewrite(path, tmp_path / "tampered.npz", flip_outcome)
    with pytest.raises(dataset.DatasetError, match="checksum"):
        dataset.load(str(tmp_path / "tampered.npz"))

    def old_version(a):
        meta = json.loads(str(a["metadata"]))
        meta["format_version"] = 0
        a["metadata"] = np.array(json.dumps(meta))

    _rewrite(path, tmp_path / "old.npz", old_version)
    with pytest.raises(dataset.DatasetError, match="format version"):
        dataset.load(str(tmp_path / "old.npz"))

    raw = open(path, "rb").read()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(dataset.DatasetError):
        dataset.load(str(tmp_path / "trunc.npz"))
    with pytest.raises(dataset.DatasetError, match="no dataset"):
        dataset.load(str(tmp_path / "missing.npz"))
    assert zipfile.is_zipfile(path)  # the original is untouched


def test_a_crashed_generation_resumes_from_its_saved_rows(tiny, configs, tmp_path,
                                                         monkeypatch, dies_on_call):
    """C-engine rows are saved in pieces (2 rows here) as they are simulated; a generation that
    dies in its fifth piece, rerun, reads the four saved pieces back (one of them corrupted:
    simulated again) and ends with the uninterrupted grid's arrays, bit for bit."""
    from mjx_sim import rollout

    monkeypatch.setattr(dataset, "CHECKPOINT_ROWS", 2)
    make = rollout.make_c_engine
    simulate = dies_on_call(lambda run, plan: run(plan), 5)  # one count over every type's engine
    stage = dataclasses.replace(configs, dataset=TINY)
    folder = tmp_path / "partial"
    monkeypatch.setattr(rollout, "make_c_engine", lambda *a, **k: functools.partial(
        simulate, make(*a, **k)))
    with pytest.raises(RuntimeError, match="killed"):
        dataset.generate(stage, progress=False, log=None, checkpoint=str(folder))
    assert [len(plan.variant) for _, plan in simulate.calls[:4]] == [2, 2, 2, 2]
    pieces = sorted((folder / dataset.checkpoint_key(stage, "c")).iterdir())
    assert len(pieces) == 4
    pieces[1].write_bytes(b"not an npz")
    monkeypatch.setattr(rollout, "make_c_engine", make)
    lines = []
    data = dataset.generate(stage, progress=False, log=lines.append, checkpoint=str(folder))
    assert data.metadata["resumed_rows"] == 6 and "resumed_rows" not in tiny.metadata
    assert any("6 of 54 interactions read back" in line for line in lines)
    for field in dataset.ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(data, field), getattr(tiny, field),
                                      err_msg=field)
    # another grid keeps its pieces apart
    other = dataclasses.replace(stage, dataset=dataclasses.replace(TINY, seed=4))
    assert dataset.checkpoint_key(other, "c") != dataset.checkpoint_key(stage, "c")


def test_summary_reports_lift_and_invalid(tiny):
    text = dataset.summary(tiny)
    assert "lifted fraction" in text and "invalid:" in text and "time per stage" in text
    for name in scene.OBJECT_TYPES:
        assert name in text


def test_cli_writes_a_loadable_file_at_full_precision(tmp_path, capsys):
    import jax

    out = tmp_path / "smoke.npz"
    before = jax.config.jax_default_matmul_precision
    # a GPU's default precision allows TF32 (the IK planner then misses by millimetres): the
    # CLI runs at "highest" unless told otherwise, whatever the process had set
    jax.config.update("jax_default_matmul_precision", "default")
    try:
        assert dataset_cli.main(["--preset", "smoke", "--out", str(out), "--no-progress",
                                 "--engine", "c"]) == 0
    finally:
        jax.config.update("jax_default_matmul_precision", before)
    data = dataset.load(str(out))
    assert len(data) == dataset.PRESETS["smoke"].n_interactions
    assert data.metadata["matmul_precision"] == "highest"
    assert "wrote" in capsys.readouterr().out


def test_cli_rejects_bad_arguments(tmp_path):
    with pytest.raises(SystemExit):
        dataset_cli.main(["--preset", "huge", "--out", str(tmp_path / "x.npz")])
    with pytest.raises(SystemExit):
        dataset_cli.main(["--preset", "smoke", "--out", str(tmp_path / "x.npz"),
                          "--batch-size", "0"])
    with pytest.raises(SystemExit):
        dataset_cli.main(["--preset", "smoke", "--out", str(tmp_path / "x.npz"),
                          "--matmul-precision", "tf32"])


def test_parity_of_a_dataset_with_itself_and_with_a_changed_copy(tiny):
    from mjx_sim import parity

    same = parity.agreement(tiny, tiny)
    assert same["same_lifted_flag"] == 1.0 and same["max_lifted_fraction_gap"] == 0.0
    assert all(v == 0.0 for v in same["outcome_abs_diff_median"].values())
    # flip the lifted flag of every valid open-gripper interaction of one type: exactly
    # that type's open share moves, by the whole of its complement
    # (a type whose open share is not one half, where flipping would leave it unchanged)
    open_g = list(tiny.metadata["gripper_states"]).index("open")
    t = next(t for t in range(3) if (sel := (tiny.object_type == t) & (tiny.gripper == open_g)
                                     & tiny.valid).any() and tiny.lifted[sel].mean() != 0.5)
    changed = dataclasses.replace(tiny, lifted=np.where(sel, ~tiny.lifted, tiny.lifted),
                                  outcome=tiny.outcome + 0.01)
    r = parity.agreement(tiny, changed)
    key = f"{tiny.metadata['object_types'][t]}/open"
    frac = tiny.lifted[sel].mean()
    assert r["largest_gap"] == key
    assert r["max_lifted_fraction_gap"] == pytest.approx(abs(1 - 2 * frac))
    assert r["same_lifted_flag"] == pytest.approx(1 - sel.sum() / (tiny.valid).sum())
    assert r["outcome_abs_diff_median"]["dx"] == pytest.approx(0.01, abs=1e-6)
    assert "largest gap" in parity.format_agreement(r)


def test_parity_refuses_other_grids(tiny):
    from mjx_sim import parity

    with pytest.raises(ValueError, match="length"):
        parity.agreement(tiny, dataclasses.replace(
            tiny, **{f.name: getattr(tiny, f.name)[:-1] for f in dataclasses.fields(tiny)
                     if f.name not in ("images", "metadata")}))
    with pytest.raises(ValueError, match="actions differ"):
        parity.agreement(tiny, dataclasses.replace(tiny, action=tiny.action + 0.1))


@pytest.mark.slow  # about a minute: compiles the MJX engine of the sphere scene on the CPU
def test_mjx_dataset_records_its_contacts_and_agrees_with_c(configs):
    """An MJX dataset names its contact handling (each point once, mjx_sim.mjx_contacts);
    sphere interactions, whose contacts MJX never repeats, lift alike in both engines."""
    from mjx_sim import parity

    grid = dataclasses.replace(TINY, object_types=("sphere",), n_directions=4)
    made = {e: dataset.generate(dataclasses.replace(
        configs, dataset=dataclasses.replace(grid, engine=e)), progress=False, log=None)
        for e in ("mjx", "c")}
    assert made["mjx"].metadata["mjx_contacts"] == "unique"
    r = parity.agreement(made["mjx"], made["c"])
    assert r["mjx_contacts"] == ["unique", None]
    assert parity.format_agreement(r).startswith(f"{len(made['c'])} interactions: engines "
                                                 "mjx (unique contacts) / c on")
    assert r["same_lifted_flag"] == 1.0


def test_object_types_are_simulated_in_the_order_their_engines_finish_compiling():
    """`simulate_rows` simulates an object type once every engine of it has compiled, the
    first done first, while the others still compile; a type with nothing to compile first."""
    from concurrent.futures import Future

    futures = {(0, 8): Future(), (1, 8): Future(), (1, 4): Future(), (2, 8): Future()}
    order = dataset._in_compile_order([0, 1, 2, 3], futures)
    assert next(order) == 3
    futures[2, 8].set_result("sphere engine")
    assert next(order) == 2
    futures[1, 8].set_result("cylinder engine, 8 rows")  # one of type 1's two: not yet
    futures[0, 8].set_result("cup engine")
    assert next(order) == 0
    futures[1, 4].set_result("cylinder engine, 4 rows")
    assert next(order) == 1
    assert next(order, None) is None


@pytest.mark.slow  # about 50 s: a cylinder and a sphere engine compiled on the CPU
def test_simulating_each_type_as_its_engines_compile_gives_the_same_grid(configs, monkeypatch):
    """On an accelerator (faked here; the CPU computes) the object types are simulated in the
    order their MJX engines finish compiling: the same arrays as all compiled first."""
    import jax

    from mjx_sim import exported

    grid = dataclasses.replace(TINY, object_types=("cylinder", "sphere"), n_directions=2,
                               engine="mjx")
    compiled, compile_once = {}, exported.compile

    def memo(fn, args, *parts, **kw):  # the second grid reuses the first's executables
        key = (repr(parts), repr(jax.tree.map(lambda a: (a.shape, a.dtype), args)))
        if key not in compiled:
            compiled[key] = compile_once(fn, args, *parts, **kw)
        return compiled[key]

    monkeypatch.setattr(exported, "compile", memo)
    made = {}
    for backend in ("cpu", "gpu"):
        monkeypatch.setattr(jax, "default_backend", lambda backend=backend: backend)
        made[backend] = dataset.generate(dataclasses.replace(configs, dataset=grid),
                                         progress=False, log=None)
    assert len(compiled) == 2  # one engine per type, compiled once
    a, b = made["cpu"], made["gpu"]
    # the compile phase is timed from its start to its last engine, on either path
    assert a.metadata["timings_s"]["compile"] > 0 and b.metadata["timings_s"]["compile"] > 0
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=field.name)
