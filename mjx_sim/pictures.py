"""Pictures of a dataset: the distinct objects' depth images and rendered final frames.

`final_frames` renders with `mujoco.Renderer` through EGL (on a machine without a GPU, Mesa's
software EGL works where OSMesa and GLFW do not). MuJoCo picks its GL backend when it is first
imported, from MUJOCO_GL; this module sets MUJOCO_GL=egl unless it is already set, and, if mujoco
was imported earlier without MUJOCO_GL (so it chose GLFW), switches the renderer to EGL anyway.
"""

from __future__ import annotations

import dataclasses
import json
import os

_GL_WAS_SET = "MUJOCO_GL" in os.environ
os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjx_sim import files, physics, scene  # noqa: E402

# The paper's names for the gripper states.
GRASP_NAMES = {"closed": "push", "half_open": "pinch", "open": "power"}

# A fixed free camera on the object area, from in front of the object and to the robot's right
# (-y), a little above: the robot base at the back left, the object's nominal place in the middle,
# the hand at either end of its arc (up to ~0.35 m from the object) in view.
CAMERA = {"lookat": (0.50, 0.0, 0.15), "distance": 1.6, "azimuth": 135.0, "elevation": -28.0}

_DPI = 100
_FRAME_PAD = 6  # px between final-frame panels
_FRAME_TITLE = 40  # px above each final-frame panel for its three title lines


class SceneMismatchError(ValueError):
    """The dataset was generated with a scene config other than the default `SceneConfig()`."""


def _use_egl_if_asked() -> None:
    """Make `mujoco.Renderer` use EGL when MUJOCO_GL says egl but mujoco was imported before it."""
    if os.environ.get("MUJOCO_GL", "").lower().strip() != "egl":
        return
    try:  # both need PyOpenGL: without it leave MuJoCo's choice (only rendering needs GL)
        from mujoco.egl import GLContext
        from mujoco.rendering.classic import gl_context
    except ImportError:  # no PyOpenGL, or PYOPENGL_PLATFORM set to something else
        return
    if getattr(gl_context, "GLContext", None) is not GLContext:
        gl_context.GLContext = GLContext


if not _GL_WAS_SET:
    _use_egl_if_asked()


# ------------------------------------------------------------------------------------------------
# Labels
# ------------------------------------------------------------------------------------------------


def param_label(object_type: str, value: float) -> str:
    """Cup yaw in degrees, else radius in centimetres."""
    if object_type == "cup":
        return f"yaw {np.degrees(value):.0f}°"
    return f"r {100 * value:.1f} cm"


def _type_names(data) -> list[str]:
    return list(data.metadata["object_types"])


def _gripper_names(data) -> list[str]:
    return list(data.metadata["gripper_states"])


# ------------------------------------------------------------------------------------------------
# Depth images
# ------------------------------------------------------------------------------------------------


def depth_contact_sheet(data, path: str, panel_px: int = 120, dpi: int = _DPI,
                        cmap: str = "viridis") -> tuple[int, int]:
    """One row per object type, one small panel per distinct object, one shared colour scale.

    Image up is world +x (away from the robot) and image right is world -y, as the depth camera
    stores it. The format follows `path`'s suffix (PNG for .png). Returns the figure's pixel size
    (height, width).
    """
    names = _type_names(data)
    rows = []  # per type present: [(image index, object parameter)] sorted by object index
    for t, name in enumerate(names):
        sel = np.flatnonzero(data.object_type == t)
        if not len(sel):
            continue
        _, first = np.unique(data.object_index[sel], return_index=True)
        objs = [(int(data.image_index[i]), float(data.object_param[i])) for i in sel[first]]
        rows.append((name, objs))
    if not rows:
        raise ValueError("the dataset has no interactions")
    used = np.concatenate([data.images[[k for k, _ in objs]] for _, objs in rows])
    vmin, vmax = float(used.min()), float(used.max())
    if vmax <= vmin:
        vmax = vmin + 1e-3

    n_rows, n_cols = len(rows), max(len(objs) for _, objs in rows)
    left, title, bottom, gap, cbar = 70, 18, 10, 4, 70  # px
    width = left + n_cols * (panel_px + gap) + cbar
    height = 30 + n_rows * (panel_px + title + gap) + bottom
    fig = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    fig.suptitle("depth (m), top-down; image up = +x", fontsize=8, y=1 - 6 / height, va="top")
    im = None
    for r, (name, objs) in enumerate(rows):
        y = height - 30 - r * (panel_px + title + gap) - title - panel_px
        for c, (k, value) in enumerate(objs):
            x = left + c * (panel_px + gap)
            ax = fig.add_axes((x / width, y / height, panel_px / width, panel_px / height))
            im = ax.imshow(data.images[k], cmap=cmap, vmin=vmin, vmax=vmax,
                           interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(param_label(name, value), fontsize=7, pad=2)
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    cax = fig.add_axes(((width - cbar + 10) / width, bottom / height, 12 / width,
                        (height - 30 - bottom - title) / height))
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("depth (m)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    shape = fig.canvas.get_width_height()[::-1]
    files.write_figure(fig, path, dpi)
    plt.close(fig)
    return shape


# ------------------------------------------------------------------------------------------------
# Final frames
# ------------------------------------------------------------------------------------------------


def _normalised(tree):
    """Tuples to lists, as a JSON round trip leaves them, so in-memory and loaded metadata match."""
    return json.loads(json.dumps(tree))


def check_scene_config(data) -> scene.SceneConfig:
    """The SceneConfig of the dataset's physics variant, after checking that the dataset was made
    with it (files of format 1 are v1)."""
    cfg = physics.get(data.metadata.get("physics", "v1").removesuffix("+custom")).scene
    recorded = data.metadata.get("configs", {}).get("scene")
    expected = _normalised(dataclasses.asdict(cfg))
    if recorded is None:
        raise SceneMismatchError("the dataset's metadata has no configs['scene']; cannot rebuild "
                                 "its scene")
    recorded = _normalised(recorded)
    if recorded != expected:
        diff = _diff(recorded, expected)
        raise SceneMismatchError(
            "the dataset was generated with a SceneConfig other than its physics variant's, and "
            "pictures rebuild the variant's scene; differing fields (recorded vs variant): "
            + "; ".join(diff))
    return cfg


def _diff(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: {a!r} vs {b!r}"]


def _model_key(data, row: int, cfg: scene.SceneConfig):
    """(object type, radius or None) of an interaction, the radius exactly as generated."""
    name = _type_names(data)[int(data.object_type[row])]
    if name == "cup":
        return name, None
    n_values = int(data.metadata["configs"]["dataset"]["n_object_values"])
    values = scene.object_size_values(cfg.objects, name, n_values)
    radius = float(values[int(data.object_index[row])])
    if not np.isclose(radius, float(data.object_param[row]), rtol=0, atol=1e-6):
        raise SceneMismatchError(f"row {row}: object_param {float(data.object_param[row])} is not "
                                 f"the grid value {radius} of the default object sizes")
    return name, radius


def frame_title(data, row: int) -> str:
    """Three lines: object and parameter; gripper state and path; lifted or not, dz."""
    name = _type_names(data)[int(data.object_type[row])]
    grip = _gripper_names(data)[int(data.gripper[row])]
    r_path, phi = float(data.action[row, 0]), float(data.action[row, 1])
    dz = float(data.outcome[row, 2])
    status = "LIFTED" if data.lifted[row] else "not lifted"
    if not data.valid[row]:
        status += " (INVALID)"
    return (f"#{row} {name} {param_label(name, float(data.object_param[row]))}\n"
            f"{grip} ({GRASP_NAMES.get(grip, grip)}), r {100 * r_path:.0f} cm, "
            f"φ {np.degrees(phi):.0f}°\n{status}, dz {100 * dz:+.1f} cm")


def render_final(model: mujoco.MjModel, renderer: mujoco.Renderer, qpos: np.ndarray,
                 camera: dict | None = None) -> np.ndarray:
    """RGB [H, W, 3] uint8 of the scene at `qpos`, seen from the fixed free camera."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    c = dict(CAMERA, **(camera or {}))
    cam.lookat[:] = c["lookat"]
    cam.distance, cam.azimuth, cam.elevation = c["distance"], c["azimuth"], c["elevation"]
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[:3] = 1  # 0 table + object, 1 arm visuals, 2 gripper collision geoms
    renderer.update_scene(d, camera=cam, scene_option=opt)
    return renderer.render().copy()


def _renderer(model, width, height) -> mujoco.Renderer:
    # The scene has one overhead light; a brighter headlight shows the dark gripper.
    model.vis.headlight.ambient[:] = 0.3
    model.vis.headlight.diffuse[:] = 0.5
    # The offscreen buffer must be at least the image size.
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # GL backends fail with a variety of exception types
        raise RuntimeError(
            f"mujoco.Renderer could not start ({type(e).__name__}: {e}). Rendering needs an OpenGL "
            f"backend; with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. On a headless machine set "
            "MUJOCO_GL=egl before mujoco is first imported.") from e


def frame_grid_shape(n: int, width: int, height: int, ncols: int) -> tuple[int, int]:
    """Pixel size (height, width) of the tiled final-frame figure."""
    nrows = -(-n // ncols)
    return (nrows * (height + _FRAME_TITLE + _FRAME_PAD) + _FRAME_PAD,
            ncols * (width + _FRAME_PAD) + _FRAME_PAD)


def final_frames(data, rows, path: str, width: int = 320, height: int = 240,
                 ncols: int | None = None, camera: dict | None = None) -> tuple[int, int]:
    """Render the final state of each listed interaction and tile them with titles.

    The scene is rebuilt from the default `SceneConfig()` (a dataset made with another raises
    `SceneMismatchError`); final_qpos holds the arm, finger and object joints, including the cup's
    yaw and the placement noise. Frames keep their pixel size (no resampling). Returns the figure's
    pixel size (height, width); the format follows `path`'s suffix.
    """
    rows = [int(r) for r in np.atleast_1d(np.asarray(rows))]
    if not rows:
        raise ValueError("no rows to render")
    for r in rows:
        if not 0 <= r < len(data):
            raise IndexError(f"row {r} out of range for a dataset of {len(data)} interactions")
    cfg = check_scene_config(data)
    ncols = ncols or min(len(rows), 6)

    frames = {}
    keys = {r: _model_key(data, r, cfg) for r in rows}
    for key in dict.fromkeys(keys.values()):
        model = mujoco.MjModel.from_xml_string(scene.scene_xml(cfg, *key))
        if model.nq != data.final_qpos.shape[1]:
            raise SceneMismatchError(f"final_qpos has {data.final_qpos.shape[1]} joints, the "
                                     f"rebuilt {key[0]} scene {model.nq}")
        renderer = _renderer(model, width, height)
        try:
            for r in rows:
                if keys[r] == key:
                    frames[r] = render_final(model, renderer, data.final_qpos[r], camera)
        finally:
            renderer.close()

    fig_h, fig_w = frame_grid_shape(len(rows), width, height, ncols)
    fig = plt.figure(figsize=(fig_w / _DPI, fig_h / _DPI), dpi=_DPI)
    for k, r in enumerate(rows):
        i, j = divmod(k, ncols)
        x = _FRAME_PAD + j * (width + _FRAME_PAD)
        y = fig_h - (i + 1) * (height + _FRAME_TITLE + _FRAME_PAD)
        ax = fig.add_axes((x / fig_w, y / fig_h, width / fig_w, height / fig_h))
        ax.imshow(frames[r], interpolation="nearest", aspect="auto")
        ax.set_axis_off()
        ax.set_title(frame_title(data, r), fontsize=7.5, pad=3, linespacing=1.15,
                     color="tab:green" if data.lifted[r] else "black")
    shape = fig.canvas.get_width_height()[::-1]
    files.write_figure(fig, path, _DPI)
    plt.close(fig)
    return shape


# ------------------------------------------------------------------------------------------------
# Examples
# ------------------------------------------------------------------------------------------------


def choose_examples(data) -> np.ndarray:
    """Representative rows: per gripper state and object type, a lifted and a non-lifted valid
    interaction where they exist (the one with the median dz of its group; ties to the lower row).

    Ordered by gripper state, then object type, lifted first: closed = push, half_open = pinch,
    open = power.
    """
    out = []
    dz = data.outcome[:, 2]
    grip = data.gripper
    for g in range(len(_gripper_names(data))):
        for t in range(len(_type_names(data))):
            base = (grip == g) & (data.object_type == t) & data.valid
            for lifted in (True, False):
                cand = np.flatnonzero(base & (data.lifted == lifted))
                if len(cand):
                    order = cand[np.lexsort((cand, dz[cand]))]  # by dz, then row
                    out.append(int(order[(len(order) - 1) // 2]))
    return np.asarray(out, dtype=np.int64)
