"""The physical-fidelity report of a dataset: does the simulated world behave as the paper says?

  python -m mjx_sim.fidelity DATASET [--out JSON] [--sample N] [--figures DIR]

What it measures, per object type x gripper state and per paper category (n_close, n_pinch,
l_pinch, n_power, l_power: gripper state x lifted):
- lifted rows: tilt of the object's axis from vertical and |delta yaw| at the read-out (median,
  p90, share within 15 degrees); a grasp "holds" when both are within 15 degrees (the paper:
  "when grasped, the orientation change is about 0"). Spheres have no axis: no tilt for them.
- pushed rows (valid, not lifted): share tipped (tilt > 60 degrees), share moved (> 1 cm),
  median horizontal displacement.
- the object's speed when the outcome is read, and the share at rest (< 1 cm/s);
- the tool point's speed at first contact (median, p90);
- a chaos index: a sample of rows simulated again with the object displaced by 1 mm in a random
  horizontal direction, beside the same rows undisplaced; half the mean squared outcome
  difference, in the forward models' scaling. Two independent draws of an outcome with noise
  variance s^2 differ by 2 s^2 in mean square, so this estimates the outcome noise that a
  millimetre of placement error alone puts into the targets;
- the learnability floor: the 5-fold cross-validated MSE of scikit-learn's
  HistGradientBoostingRegressor from what the forward models see (the object's identity, of
  which the CAE code is a function, and the action) to the outcome, in the models' scaling
  (min-max over the valid rows, as experiments.pipeline scales the pool): total, per category and
  per output dimension; and the outcome's variance share per dimension.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mjx_sim import dataset as dataset_mod
from mjx_sim import files, precision, rollout, xla_flags

FIDELITY_VERSION = 1  # bump when a check changes, so that sweeps recompute their reports
OUTCOME_NAMES = ("dx", "dy", "dz", "sin_dyaw", "cos_dyaw")
CATEGORIES = ("n_close", "n_pinch", "l_pinch", "n_power", "l_power")
HOLD_DEG = 15.0  # a held grasp: tilt and |delta yaw| within this
TIP_DEG = 60.0  # a pushed cup or cylinder past this tilt has tipped over
MOVED_M = 0.01  # a pushed object that moved less than this stayed put
REST_SPEED = 0.01  # m/s: at rest when the outcome is read


def tilt_deg(quat) -> np.ndarray:
    """Angle (degrees) between a body's z axis and the world's vertical, for wxyz quaternions."""
    q = np.asarray(quat, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    zz = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)  # R[2, 2]
    return np.degrees(np.arccos(np.clip(zz, -1.0, 1.0)))


def abs_dyaw_deg(quat0, quat1) -> np.ndarray:
    """|yaw change| (degrees, in [0, 180]) between two wxyz quaternions."""
    d = rollout.quat_yaw(np.asarray(quat1, np.float64)) - rollout.quat_yaw(
        np.asarray(quat0, np.float64))
    return np.degrees(np.abs(np.angle(np.exp(1j * d))))


def categories(data: dataset_mod.Dataset) -> np.ndarray:
    """Each row's paper category index into CATEGORIES (closed rows are n_close)."""
    g = data.gripper
    return np.where(g == 0, 0, 1 + 2 * (g - 1) + data.lifted.astype(int))


def minmax_scale(outcome: np.ndarray, valid: np.ndarray, ref: np.ndarray | None = None):
    """Outcomes in the models' scaling: min-max over the valid rows of `ref` (default: itself)."""
    ref = outcome[valid] if ref is None else ref
    low, span = ref.min(0), np.ptp(ref, 0)
    return (outcome - low) / np.where(span > 1e-8, span, 1.0)


def _stats(x: np.ndarray, within: float | None = None) -> dict | None:
    x = x[np.isfinite(x)]
    if not len(x):
        return None
    out = {"n": int(len(x)), "median": float(np.median(x)), "p90": float(np.quantile(x, 0.9))}
    if within is not None:
        out["within"] = float(np.mean(x <= within))
    return out


def _object_quats(data):
    """(initial, read-out) object quaternions: upright at the cup's yaw plus the yaw noise, and
    the object's free joint (the scene's last joint) from final_qpos."""
    cup = data.object_type == data.metadata["object_types"].index("cup")
    yaw = data.noise[:, 2].astype(np.float64) + np.where(cup, data.object_param, 0.0)
    q0 = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    return q0, data.final_qpos[:, -4:].astype(np.float64)


def kinematic_report(data: dataset_mod.Dataset) -> dict:
    """Every check that needs no simulation (see the module docstring)."""
    meta = data.metadata
    types, grippers = meta["object_types"], meta["gripper_states"]
    q0, q1 = _object_quats(data)
    tilt = tilt_deg(q1)
    dyaw = abs_dyaw_deg(q0, q1)
    disp = np.linalg.norm(data.outcome[:, :2], axis=1)
    speed = None if data.object_qvel is None else np.linalg.norm(data.object_qvel[:, :3], axis=1)
    sphere = data.object_type == types.index("sphere")
    cat = categories(data)

    def group(sel: np.ndarray) -> dict:
        lifted, pushed = sel & data.valid & data.lifted, sel & data.valid & ~data.lifted
        upright = lifted & ~sphere
        g = {"n": int(sel.sum()), "valid": int((sel & data.valid).sum()),
             "lifted": int(lifted.sum()),
             "lifted_tilt_deg": _stats(tilt[upright], HOLD_DEG),
             "lifted_abs_dyaw_deg": _stats(dyaw[lifted], HOLD_DEG),
             "held": float(np.mean((tilt[upright] <= HOLD_DEG) & (dyaw[upright] <= HOLD_DEG)))
             if upright.any() else None,
             "pushed": int(pushed.sum()),
             "pushed_tipped": float(np.mean(tilt[pushed & ~sphere] > TIP_DEG))
             if (pushed & ~sphere).any() else None,
             "pushed_moved": float(np.mean(disp[pushed] > MOVED_M)) if pushed.any() else None,
             "pushed_median_displacement_m": float(np.median(disp[pushed]))
             if pushed.any() else None}
        if speed is not None:
            v = sel & data.valid
            g["readout_speed_m_s"] = _stats(speed[v])
            g["at_rest"] = float(np.mean(speed[v] < REST_SPEED)) if v.any() else None
            g["contact_speed_m_s"] = _stats(data.contact_speed[sel & data.touched])
            g["settle_s"] = _stats(data.settle_s[v])
        return g

    everything = np.ones(len(data), bool)
    cups_cyl = ~sphere
    report = {
        "n": len(data), "physics": meta.get("physics", "v1"), "engine": meta.get("engine"),
        "device": meta.get("device"), "missing_fields": dataset_mod.missing_fields(data),
        "all": group(everything),
        "lifted_cups_and_cylinders_held": group(cups_cyl)["held"],
        "by_type_gripper": {f"{t}/{g}": group((data.object_type == ti) & (data.gripper == gi))
                            for ti, t in enumerate(types) for gi, g in enumerate(grippers)},
        "by_type": {t: group(data.object_type == ti) for ti, t in enumerate(types)},
        "by_category": {c: group(cat == ci) for ci, c in enumerate(CATEGORIES)},
    }
    return report


def object_features(data: dataset_mod.Dataset) -> np.ndarray:
    """What the forward models see, as exact numbers: object type (one-hot), radius, the cup's
    yaw (sin, cos), and the action (r_path, phi_path, its sin and cos, gripper one-hot). The CAE
    code is a function of the object's depth image, which is a function of type and parameter,
    so these carry at least the information of (I_enc, A)."""
    n_types = len(data.metadata["object_types"])
    onehot = np.eye(n_types)[data.object_type]
    cup = data.object_type == data.metadata["object_types"].index("cup")
    radius = np.where(cup, 0.0, data.object_param)
    yaw = np.where(cup, data.object_param, 0.0)
    a = data.action.astype(np.float64)
    return np.column_stack([onehot, radius, np.where(cup, np.sin(yaw), 0.0),
                            np.where(cup, np.cos(yaw), 0.0), a[:, 0], a[:, 1],
                            np.sin(a[:, 1]), np.cos(a[:, 1]), a[:, 2:]])


def _fit_fold(x, y, train, test, pred, seed) -> None:
    from sklearn.ensemble import HistGradientBoostingRegressor

    for j in range(y.shape[1]):
        # early stopping on a held-out tenth of the fold whatever the size (scikit-learn turns
        # it off below 10,000 rows)
        model = HistGradientBoostingRegressor(max_iter=300, early_stopping=True,
                                              random_state=seed)
        pred[test, j] = model.fit(x[train], y[train, j]).predict(x[test])


def learnability_floor(data: dataset_mod.Dataset, folds: int = 5, seed: int = 0,
                       threads: int | None = None) -> dict:
    """Cross-validated gradient-boosting MSE from the models' inputs to the scaled outcome.
    threads: OpenMP threads of the fits (None: one below 10,000 rows, else every core)."""
    import threadpoolctl
    from sklearn.model_selection import KFold

    valid = data.valid
    x = object_features(data)[valid]
    y = minmax_scale(data.outcome, valid)[valid]
    pred = np.zeros_like(y)
    # below 10,000 rows one thread: OpenMP's threads gain nothing there, and where another
    # process holds a core they spin (240 rows: 7 s on one thread, 160 s on two)
    if threads is None:
        threads = 1 if len(x) < 10_000 else None
    elif threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    with threadpoolctl.threadpool_limits(threads):
        for train, test in KFold(folds, shuffle=True, random_state=seed).split(x):
            _fit_fold(x, y, train, test, pred, seed)
    err = (pred - y) ** 2

    cat = categories(data)[valid]
    var = y.var(0)
    return {
        "mse": float(err.mean()),
        "by_dimension": dict(zip(OUTCOME_NAMES, err.mean(0).tolist(), strict=True)),
        "share_by_dimension": dict(zip(OUTCOME_NAMES, (err.mean(0) / err.mean(0).sum()).tolist(),
                                       strict=True)),
        "by_category": {c: float(err[cat == ci].mean()) if (cat == ci).any() else None
                        for ci, c in enumerate(CATEGORIES)},
        "by_category_dimension": {
            c: dict(zip(OUTCOME_NAMES, err[cat == ci].mean(0).tolist(), strict=True))
            for ci, c in enumerate(CATEGORIES) if (cat == ci).any()},
        "category_share_of_error": {c: float(err[cat == ci].sum() / err.sum())
                                    for ci, c in enumerate(CATEGORIES) if (cat == ci).any()},
        "outcome_variance": float(var.mean()),
        "variance_share_by_dimension": dict(zip(OUTCOME_NAMES, (var / var.sum()).tolist(),
                                                strict=True)),
        "folds": folds,
    }


def chaos_index(data: dataset_mod.Dataset, sample: int = 512, displacement: float = 0.001,
                seed: int = 0, engine: str | None = None, progress: bool = False,
                timings: dict | None = None) -> dict:
    """Half the mean squared outcome difference (models' scaling) between a sample of valid
    rows simulated as stored and with the object moved `displacement` metres horizontally.
    timings: gets the re-simulation's phase seconds (`dataset.resimulate`)."""
    rng = np.random.default_rng(seed)
    valid_rows = np.flatnonzero(data.valid)
    rows = np.sort(rng.choice(valid_rows, min(sample, len(valid_rows)), replace=False))
    angle = rng.uniform(0.0, 2 * np.pi, len(rows))
    moved = data.noise[rows].astype(np.float64)
    moved[:, 0] += displacement * np.cos(angle)
    moved[:, 1] += displacement * np.sin(angle)
    both = np.concatenate([data.noise[rows], moved])
    outcome, _, valid = dataset_mod.resimulate(data, np.concatenate([rows, rows]), both,
                                               engine=engine, progress=progress,
                                               timings=timings)
    ref = data.outcome[data.valid]
    base, displaced = np.split(outcome, 2)
    a, b = minmax_scale(base, None, ref), minmax_scale(displaced, None, ref)
    ok = valid[:len(rows)] & valid[len(rows):]
    diff = (a[ok] - b[ok]) ** 2
    return {"chaos_index": float(0.5 * diff.mean()) if ok.any() else None,
            "by_dimension": dict(zip(OUTCOME_NAMES, (0.5 * diff.mean(0)).tolist(), strict=True))
            if ok.any() else None,
            "by_category": _by_category(data, rows[ok], diff) if ok.any() else None,
            "sample": int(len(rows)), "valid_pairs": int(ok.sum()),
            "displacement_m": displacement, "engine": engine or "dataset's",
            "same_as_stored": float(np.mean(np.all(np.abs(
                base - data.outcome[rows]) < 1e-6, axis=1)))}


def _by_category(data, rows, diff) -> dict:
    cat = categories(data)[rows]
    return {c: float(0.5 * diff[cat == ci].mean()) for ci, c in enumerate(CATEGORIES)
            if (cat == ci).any()}


def report(data: dataset_mod.Dataset, sample: int = 512, chaos: bool = True,
           floor: bool = True, engine: str | None = None, progress: bool = False,
           timings: dict | None = None, floor_threads: int | None = None) -> dict:
    """The whole fidelity report as a JSON-ready dict. timings: a dict given here gets each
    part's seconds (kinematics, floor, chaos) and the chaos re-simulation's phases (chaos_*).
    floor_threads: `learnability_floor`'s threads."""
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    out = kinematic_report(data)
    timings["kinematics"] = time.perf_counter() - t0
    if floor:
        t0 = time.perf_counter()
        out["learnability_floor"] = learnability_floor(data, threads=floor_threads)
        timings["floor"] = time.perf_counter() - t0
    if chaos and sample > 0:
        t0, phases = time.perf_counter(), {}
        out["chaos"] = chaos_index(data, sample=sample, engine=engine, progress=progress,
                                   timings=phases)
        timings["chaos"] = time.perf_counter() - t0
        timings |= {f"chaos_{k}": v for k, v in phases.items()}
    return out


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.0f}%"


def _num(x, f=".2f") -> str:
    return "–" if x is None else format(x, f)


def markdown(r: dict) -> list[str]:
    """The report's "Simulated world" lines from a fidelity report dict."""
    lines = [f"Physics `{r['physics']}`, engine {r['engine']} on {r['device']}, {r['n']} "
             f"interactions ({r['all']['valid']} valid). Lifted cups and cylinders held "
             f"(tilt and |Δyaw| ≤ {HOLD_DEG:g}°): **{_pct(r['lifted_cups_and_cylinders_held'])}**."]
    if r["missing_fields"]:
        lines.append(f"The dataset predates {', '.join(r['missing_fields'])}: read-out and "
                     "contact speeds are not reported.")
    lines += ["", "| object / gripper | valid | lifted | held | lifted tilt median (p90) | "
              "lifted \\|Δyaw\\| median (p90) | pushed tipped | pushed moved | at rest | "
              "contact speed median (p90) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    def spread(x, unit, f=".1f"):
        return "–" if x is None else f"{x['median']:{f}}{unit} ({x['p90']:{f}}{unit})"

    for k, g in r["by_type_gripper"].items():
        lines.append(
            f"| {k} | {g['valid']} | {g['lifted']} | {_pct(g['held'])} | "
            f"{spread(g['lifted_tilt_deg'], '°')} | {spread(g['lifted_abs_dyaw_deg'], '°')} | "
            f"{_pct(g['pushed_tipped'])} | {_pct(g['pushed_moved'])} | "
            f"{_pct(g.get('at_rest'))} | {spread(g.get('contact_speed_m_s'), ' m/s', '.2f')} |")
    f = r.get("learnability_floor")
    if f:
        lines += ["", f"Learnability floor (5-fold cross-validated gradient boosting from the "
                  f"models' inputs, min-max scaled outcome): **{f['mse']:.4f}** (the paper's "
                  f"RandomIM reached 0.0118). By dimension: " + ", ".join(
                      f"{k} {v:.4f}" for k, v in f["by_dimension"].items())
                  + ". By category: " + ", ".join(
                      f"{k} {_num(v, '.4f')}" for k, v in f["by_category"].items())
                  + ". Share of the outcome's variance: " + ", ".join(
                      f"{k} {_pct(v)}" for k, v in f["variance_share_by_dimension"].items())
                  + "."]
    c = r.get("chaos")
    if c and c["chaos_index"] is not None:
        lines += ["", f"Chaos index (half the mean squared outcome change, same scaling, when "
                  f"the object starts {1000 * c['displacement_m']:g} mm away; {c['valid_pairs']} "
                  f"rows re-simulated with the {c.get('engine', '?')} engine): "
                  f"**{c['chaos_index']:.4f}**"
                  + (f", {c['chaos_index'] / f['mse']:.0%} of the floor" if f else "") + "."]
    return lines


def plot(data: dataset_mod.Dataset, stem: str) -> list[str]:
    """Two figures: stem_orientation (tilt against |Δyaw| of lifted and pushed cups and
    cylinders) and stem_contact (hand speed at first contact). Returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q0, q1 = _object_quats(data)
    tilt, dyaw = tilt_deg(q1), abs_dyaw_deg(q0, q1)
    upright = data.valid & (data.object_type != data.metadata["object_types"].index("sphere"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for ax, lifted, title in ((axes[0], True, "lifted"), (axes[1], False, "pushed (not lifted)")):
        for ti, name in enumerate(data.metadata["object_types"][:2]):
            sel = upright & (data.lifted == lifted) & (data.object_type == ti)
            ax.scatter(dyaw[sel], tilt[sel], s=4, alpha=0.4, label=f"{name} ({sel.sum()})")
        ax.axhline(HOLD_DEG, color="k", lw=0.6, ls="--")
        ax.axvline(HOLD_DEG, color="k", lw=0.6, ls="--")
        if not lifted:
            ax.axhline(TIP_DEG, color="r", lw=0.6, ls=":")
        ax.set(xlim=(0, 180), ylim=(0, 180), xlabel="|Δyaw| (deg)", title=title)
        ax.legend(loc="upper right", markerscale=3)
    axes[0].set_ylabel("tilt of the object's axis (deg)")
    fig.suptitle(f"Orientation at the read-out, physics {data.metadata.get('physics', 'v1')}")
    fig.tight_layout()
    paths = [f"{stem}_orientation.png"]
    files.write_figure(fig, paths[0], 110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    if data.contact_speed is not None:
        for gi, g in enumerate(data.metadata["gripper_states"]):
            v = data.contact_speed[data.touched & (data.gripper == gi)]
            ax.hist(v[np.isfinite(v)], bins=np.linspace(0, 1.4, 57), histtype="step", label=g)
        ax.axvline(0.25, color="k", lw=0.6, ls="--")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no contact speeds in this dataset", ha="center", transform=ax.transAxes)
    ax.set(xlabel="tool speed at first contact (m/s)", ylabel="interactions",
           title=f"Contact speed, physics {data.metadata.get('physics', 'v1')}")
    fig.tight_layout()
    paths.append(f"{stem}_contact.png")
    files.write_figure(fig, paths[1], 110)
    plt.close(fig)
    return paths


def main(argv=None) -> int:
    xla_flags.set_cpu_flags()  # MJX on a CPU: before jax's first computation
    parser = argparse.ArgumentParser(prog="python -m mjx_sim.fidelity",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="dataset .npz (experiments.dataset or a sweep's)")
    parser.add_argument("--out", default=None, help="write the report as JSON here")
    parser.add_argument("--sample", type=int, default=512,
                        help="rows re-simulated for the chaos index (0: skip it)")
    parser.add_argument("--engine", choices=("c", "mjx", "auto"), default="c",
                        help="engine of the re-simulation (default c: C MuJoCo on every core)")
    parser.add_argument("--no-floor", action="store_true",
                        help="skip the learnability floor (gradient boosting)")
    parser.add_argument("--floor-threads", type=int, default=None,
                        help="OpenMP threads of the floor's fits (default: one below 10,000 "
                             "rows, else every core)")
    parser.add_argument("--timings-out", default=None,
                        help="write the report's seconds by part (kinematics, floor, chaos and "
                             "the chaos re-simulation's phases) as JSON here")
    parser.add_argument("--figures", default=None,
                        help="also draw the two figures as FIGURES_orientation.png, "
                             "FIGURES_contact.png")
    precision.add_argument(parser, help_default="highest, as the dataset's own stage in a sweep")
    args = parser.parse_args(argv)
    if args.sample < 0:
        parser.error(f"--sample must be >= 0, got {args.sample}")
    if args.floor_threads is not None and args.floor_threads < 1:
        parser.error(f"--floor-threads must be >= 1, got {args.floor_threads}")
    try:
        data = dataset_mod.load(args.dataset)
    except dataset_mod.DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    missing = dataset_mod.missing_fields(data)
    if missing:
        print(f"note: {args.dataset} was written before {', '.join(missing)} were recorded: "
              "read-out and contact speeds are not reported; the other checks run",
              file=sys.stderr)
    precision.apply(args.matmul_precision)
    timings = {}
    r = report(data, sample=args.sample, floor=not args.no_floor, engine=args.engine,
               timings=timings, floor_threads=args.floor_threads)
    print("\n".join(markdown(r)))
    if args.out:
        files.write_json(args.out, r)
    if args.timings_out:
        files.write_json(args.timings_out, timings)
    if args.figures:
        plot(data, args.figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
