"""Dataset pictures: the depth contact sheet, rendered final frames, example choice."""

import dataclasses

import matplotlib.image as mpimg
import numpy as np
import pytest

from mjx_sim import dataset, pictures  # pictures makes mujoco.Renderer use EGL


@pytest.fixture(scope="module")
def data():
    cfg = dataset.DatasetConfig(n_object_values=1, n_path_radii=1, n_directions=2, engine="c")
    return dataset.generate(dataset.StageConfigs(dataset=cfg), progress=False, log=None)


def test_depth_contact_sheet_png(data, tmp_path):
    path = tmp_path / "depth.png"
    shape = pictures.depth_contact_sheet(data, str(path))
    assert path.stat().st_size > 0
    img = mpimg.imread(path)
    assert img.shape[:2] == shape
    # three rows of one panel each, 120 px panels: taller than wide
    assert img.shape[0] >= 3 * 120 and img.shape[1] >= 120
    assert img[..., :3].var() > 0


def test_final_frames_png_and_not_blank(data, tmp_path):
    rows = pictures.choose_examples(data)
    assert len(rows) > 0
    path = tmp_path / "frames.png"
    w, h, ncols = 160, 120, 4
    shape = pictures.final_frames(data, rows, str(path), width=w, height=h, ncols=ncols)
    assert path.stat().st_size > 0
    img = mpimg.imread(path)
    assert img.shape[:2] == shape == pictures.frame_grid_shape(len(rows), w, h, ncols)
    nrows = -(-len(rows) // ncols)
    assert img.shape[0] >= nrows * h and img.shape[1] >= ncols * w

    # One rendered frame on its own: not a blank image, and it changes with the state.
    cfg = pictures.check_scene_config(data)
    import mujoco

    r = int(rows[0])
    model = mujoco.MjModel.from_xml_string(
        pictures.scene.scene_xml(cfg, *pictures._model_key(data, r, cfg)))
    renderer = pictures._renderer(model, w, h)
    try:
        frame = pictures.render_final(model, renderer, data.final_qpos[r])
        moved = data.final_qpos[r].copy()
        moved[0] += 1.0  # turn the arm about its base
        other = pictures.render_final(model, renderer, moved)
    finally:
        renderer.close()
    assert frame.shape == (h, w, 3) and frame.dtype == np.uint8
    assert frame.astype(float).var() > 0
    assert np.abs(frame.astype(int) - other.astype(int)).sum() > 0


def test_choose_examples(data):
    rows = pictures.choose_examples(data)
    assert np.array_equal(rows, pictures.choose_examples(data))  # deterministic
    assert len(set(rows.tolist())) == len(rows)
    assert data.valid[rows].all()
    groups = {(int(data.gripper[r]), int(data.object_type[r]), bool(data.lifted[r])) for r in rows}
    assert len(groups) == len(rows)  # at most one per (gripper, type, lifted)
    for g in range(3):
        for t in range(3):
            for lifted in (True, False):
                exists = ((data.gripper == g) & (data.object_type == t) & data.valid
                          & (data.lifted == lifted)).any()
                assert exists == ((g, t, lifted) in groups)


def test_wrong_scene_config_raises(data, tmp_path):
    configs = dict(data.metadata["configs"])
    configs["scene"] = dict(configs["scene"], timestep=0.002)
    bad = dataclasses.replace(data, metadata=dict(data.metadata, configs=configs))
    with pytest.raises(pictures.SceneMismatchError, match="timestep"):
        pictures.final_frames(bad, [0], str(tmp_path / "x.png"))
    assert not (tmp_path / "x.png").exists()


def test_loaded_metadata_passes_scene_check(data, tmp_path):
    # After a save/load round trip the configs' tuples are JSON lists; they must still match.
    path = tmp_path / "d.npz"
    dataset.save(data, str(path))
    pictures.check_scene_config(dataset.load(str(path)))


def test_without_pyopengl_the_module_still_serves_what_needs_no_gl(monkeypatch, data, tmp_path):
    """Under MUJOCO_GL=egl on a machine without PyOpenGL (MuJoCo's EGL bindings import it),
    switching the renderer to EGL is skipped: the depth images, which need no GL, still draw."""
    import sys

    monkeypatch.setenv("MUJOCO_GL", "egl")
    import mujoco.rendering.classic  # noqa: F401  (so that sys.modules holds the parent)

    for name in ("mujoco.egl", "mujoco.rendering.classic.gl_context"):
        monkeypatch.setitem(sys.modules, name, None)  # any import of them raises ImportError
        parent, child = name.rsplit(".", 1)
        monkeypatch.delattr(sys.modules[parent], child, raising=False)
    pictures._use_egl_if_asked()
    assert pictures.depth_contact_sheet(data, str(tmp_path / "sheet.png"))
