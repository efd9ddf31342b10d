"""What the regions contain: per-region shares of object types, gripper states and lifts, purity,
stability across runs, and 3-D pictures of the latent space.

The paper (Section V-A) read its five LatentIM regions as the gripper state x lifted categories
closed (n_close), half-open / no lift (n_pinch), half-open / lift (l_pinch), open / no lift
(n_power) and open / lift (l_power). `region_report` scores regions against those five categories
(closed interactions form one category whether lifted or not: a closed gripper lifts ~0.1%).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from mjx_sim import files

CATEGORIES = ("closed", "half_open/no_lift", "half_open/lift", "open/no_lift", "open/lift")
CATEGORY_NAMES = {"closed": "n_close", "half_open/no_lift": "n_pinch",
                  "half_open/lift": "l_pinch", "open/no_lift": "n_power", "open/lift": "l_power"}
OBJECT_NAMES = ("cup", "cylinder", "sphere")
GRIPPER_NAMES = ("closed", "half_open", "open")


@dataclasses.dataclass(frozen=True)
class Annotations:
    """Ground truth per interaction of the pool, for reading regions (never used to form them).

    object_type [N] int, gripper [N] int (0 closed, 1 half-open, 2 open), lifted [N] bool.
    """

    object_type: np.ndarray
    gripper: np.ndarray
    lifted: np.ndarray
    object_names: tuple[str, ...] = OBJECT_NAMES
    gripper_names: tuple[str, ...] = GRIPPER_NAMES

    def __post_init__(self):
        n = len(self.gripper)
        for name in ("object_type", "gripper", "lifted"):
            a = np.asarray(getattr(self, name))
            if a.shape != (n,):
                raise ValueError(f"Annotations.{name} must have shape ({n},), got {a.shape}")

    @classmethod
    def from_dataset(cls, data, rows=None) -> Annotations:
        """From a mjx_sim.dataset.Dataset; rows: the pool's rows (default: the valid ones)."""
        rows = np.flatnonzero(data.valid) if rows is None else np.asarray(rows)
        meta = data.metadata
        return cls(object_type=np.asarray(data.object_type)[rows].astype(np.int64),
                   gripper=np.asarray(data.gripper)[rows].astype(np.int64),
                   lifted=np.asarray(data.lifted)[rows].astype(bool),
                   object_names=tuple(meta.get("object_types", OBJECT_NAMES)),
                   gripper_names=tuple(meta.get("gripper_states", GRIPPER_NAMES)))

    def __len__(self) -> int:
        return len(self.gripper)

    @property
    def category(self) -> np.ndarray:
        """Index into CATEGORIES: 0 closed, 1 half-open/no lift, 2 half-open/lift, 3 open/no
        lift, 4 open/lift."""
        g, lifted = np.asarray(self.gripper), np.asarray(self.lifted, bool)
        return np.where(g == 0, 0, 2 * g - 1 + lifted).astype(np.int64)


def code_neighbours(codes, object_type, value_index, cyclic=("cup",)) -> dict:
    """Whether the object codes keep the objects apart and in order: for each object type,
    the share of its objects whose nearest code among that type's is an adjacent grid value
    (index +- 1; around the circle for a `cyclic` parameter, the cup's yaw), and the share
    whose nearest code of all is of its own type; the closest two objects' distance and the
    median over all pairs (Euclidean, in code units).

    codes [I, d] one per object image; object_type [I] int (an index into OBJECT_NAMES);
    value_index [I] int, the object's place in its type's grid of values."""
    codes = np.asarray(codes, np.float64)
    object_type, value_index = np.asarray(object_type), np.asarray(value_index)
    dist = np.linalg.norm(codes[:, None] - codes[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    out = {"min_distance": float(dist.min()) if len(codes) > 1 else None,
           "median_distance": float(np.median(dist[np.isfinite(dist)]))
           if len(codes) > 1 else None, "by_type": {}}
    for t in np.unique(object_type):
        own = np.flatnonzero(object_type == t)
        name = OBJECT_NAMES[int(t)]
        if len(own) < 2:
            continue
        nearest = own[dist[np.ix_(own, own)].argmin(axis=1)]
        step = np.abs(value_index[nearest] - value_index[own])
        n_values = int(value_index[own].max()) + 1
        if name in cyclic:
            step = np.minimum(step, n_values - step)
        out["by_type"][name] = {
            "objects": len(own),
            "nearest_adjacent": float(np.mean(step == 1)),
            "nearest_of_own_type": float(np.mean(object_type[dist[own].argmin(axis=1)] == t)),
            "min_distance": float(dist[np.ix_(own, own)].min())}
    return out


def image_objects(data) -> tuple[np.ndarray, np.ndarray]:
    """(object type [I], value index [I]) of each of a dataset's object images."""
    n = len(data.images)
    types, values = np.full(n, -1), np.full(n, -1)
    types[data.image_index], values[data.image_index] = data.object_type, data.object_index
    return types, values


def _shares(values, n_values, mask):
    counts = np.bincount(values[mask], minlength=n_values).astype(float)
    return counts / max(counts.sum(), 1.0)


def _purity(labels, values, n_regions, n_values):
    """Sum over regions of their majority count / N: the standard cluster purity."""
    table = np.bincount(np.asarray(labels, np.int64) * n_values + values,
                        minlength=n_regions * n_values).reshape(n_regions, n_values)
    return float(table.max(axis=1).sum() / max(table.sum(), 1)), table


def pairwise_ari(labels) -> list[float]:
    """The adjusted Rand index of every pair of rows of labels [R, N] (any integer labels), in
    `itertools.combinations` order: scikit-learn's `adjusted_rand_score` of each pair, from
    the same pair-confusion counts in Python integers (so the same floats), with all pairs'
    contingency tables from one matrix product of the rows' one-hot codes instead of one
    sparse table a pair."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be [R, N], got shape {labels.shape}")
    r, n = labels.shape
    codes = np.unique(labels, return_inverse=True)[1].reshape(r, n)
    k = int(codes.max()) + 1 if codes.size else 1
    # counts up to N, whose partial sums are exact in float32 below 2**24
    onehot = np.zeros((r * k, n), np.float32 if n < 2**24 else np.float64)
    onehot[(np.arange(r)[:, None] * k + codes).ravel(), np.tile(np.arange(n), r)] = 1.0
    table = np.rint(onehot @ onehot.T).astype(np.int64).reshape(r, k, r, k)
    sizes = table[np.arange(r), :, np.arange(r), :].diagonal(axis1=1, axis2=2)  # [R, K]
    out = []
    for a, b in itertools.combinations(range(r), 2):
        cont = table[a, :, b, :]
        squares = int((cont * cont).sum())
        na, nb = sizes[a], sizes[b]
        tp = squares - n
        fp = int((cont @ nb).sum()) - squares
        fn = int((cont.T @ na).sum()) - squares
        tn = n * n - fp - fn - squares
        if fn == 0 and fp == 0:
            out.append(1.0)
            continue
        out.append(2.0 * (tp * tn - fn * fp) / ((tp + fn) * (fn + tn) + (tp + fp) * (fp + tn)))
    return out


def _annotations(data) -> Annotations:
    """Annotations as given, or those of a mjx_sim Dataset's valid rows."""
    return data if isinstance(data, Annotations) else Annotations.from_dataset(data)


def region_report(labels, data: Annotations, n_regions: int | None = None,
                  method: str = "") -> dict:
    """Per-region composition and purity of one run's labels [N].

    data: Annotations of the pool, or a mjx_sim Dataset whose valid rows are the pool.

    Returns a dict: method, n, n_regions; regions: one dict per region with n, share (of the
    pool), objects / grippers / categories (shares within the region), lifted (fraction),
    majority (its most common category), reads_as (the paper's name of it), purity (majority
    share); purity: overall category / gripper / lifted / object purity; nmi: normalised mutual
    information between regions and categories; paper_match: the regions' majority categories
    are exactly the paper's five, one region each; missing: categories that are no region's
    majority; split: categories that are the majority of more than one region.
    """
    from sklearn.metrics import normalized_mutual_info_score

    data = _annotations(data)
    labels = np.asarray(labels)
    if labels.shape != (len(data),):
        raise ValueError(f"labels must have shape ({len(data)},), got {labels.shape}")
    if labels.size and (labels.min() < 0 or not np.issubdtype(labels.dtype, np.integer)):
        raise ValueError("labels must be non-negative integers")
    k = int(n_regions if n_regions is not None else labels.max() + 1)
    if labels.size and labels.max() >= k:
        raise ValueError(f"labels go up to {labels.max()}, beyond n_regions={k}")
    cat = data.category
    obj, grip, lifted = (np.asarray(data.object_type), np.asarray(data.gripper),
                         np.asarray(data.lifted, bool))
    n = len(labels)
    regions = []
    for r in range(k):
        sel = labels == r
        cats = _shares(cat, len(CATEGORIES), sel)
        major = CATEGORIES[int(np.argmax(cats))] if sel.any() else None
        regions.append({
            "region": r, "n": int(sel.sum()), "share": float(sel.mean()) if n else 0.0,
            "objects": dict(zip(data.object_names, _shares(obj, len(data.object_names), sel)
                                .tolist(), strict=True)),
            "grippers": dict(zip(data.gripper_names, _shares(grip, len(data.gripper_names), sel)
                                 .tolist(), strict=True)),
            "lifted": float(lifted[sel].mean()) if sel.any() else 0.0,
            "categories": dict(zip(CATEGORIES, cats.tolist(), strict=True)),
            "majority": major, "reads_as": CATEGORY_NAMES.get(major),
            "purity": float(cats.max()) if sel.any() else 0.0,
        })
    purity = {
        "category": _purity(labels, cat, k, len(CATEGORIES))[0],
        "gripper": _purity(labels, grip, k, len(data.gripper_names))[0],
        "lifted": _purity(labels, lifted.astype(np.int64), k, 2)[0],
        "object": _purity(labels, obj, k, len(data.object_names))[0],
    }
    majors = [r["majority"] for r in regions if r["n"] > 0]
    return {
        "method": method, "n": n, "n_regions": k, "regions": regions, "purity": purity,
        "nmi": float(normalized_mutual_info_score(cat, labels)) if n else 0.0,
        "paper_match": sorted(majors) == sorted(CATEGORIES) and len(majors) == k,
        "missing": [c for c in CATEGORIES if c not in majors],
        "split": [c for c in CATEGORIES if majors.count(c) > 1],
    }


def format_report(report: dict) -> str:
    """A markdown table of a region_report, one row per region."""
    r0 = report["regions"][0] if report["regions"] else {"objects": {}, "grippers": {}}
    objs, grips = list(r0["objects"]), list(r0["grippers"])
    head = (["region", "n", "share"] + objs + grips + ["lifted", "reads as", "purity"])
    match = ("yes" if report["paper_match"] else
             f"no (missing: {', '.join(report['missing']) or '-'}; "
             f"split over several regions: {', '.join(report['split']) or '-'})")
    pur = report["purity"]
    lines = [f"**{report['method'] or 'regions'}**: category purity {pur['category']:.3f}, "
             f"gripper purity {pur['gripper']:.3f}, object purity {pur['object']:.3f}, "
             f"NMI {report['nmi']:.3f}; paper's five regions: {match}",
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in report["regions"]:
        reads = f"{r['majority']} ({r['reads_as']})" if r["majority"] else "(empty)"
        cells = ([str(r["region"]), str(r["n"]), f"{r['share']:.2f}"]
                 + [f"{r['objects'][o]:.2f}" for o in objs]
                 + [f"{r['grippers'][g]:.2f}" for g in grips]
                 + [f"{r['lifted']:.2f}", reads, f"{r['purity']:.2f}"])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def stability(labels, data: Annotations, n_regions: int | None = None, method: str = "") -> dict:
    """How alike R runs' regions are. labels [R, N] (same pool in every run).

    Returns: runs; ari: pairwise adjusted Rand index between runs (mean, min; label-permutation
    invariant); paper_match: how many runs' regions read as the paper's five; purity: mean and
    std of the category purity; category_runs: per category, in how many runs it is some
    region's majority; reports: each run's region_report.
    """
    data = _annotations(data)
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be [R, N], got shape {labels.shape}")
    reports = [region_report(lab, data, n_regions, method) for lab in labels]
    aris = pairwise_ari(labels)
    pur = np.array([r["purity"]["category"] for r in reports])
    return {
        "method": method, "runs": len(labels),
        "ari": {"mean": float(np.mean(aris)) if aris else 1.0,
                "min": float(np.min(aris)) if aris else 1.0},
        "paper_match": int(sum(r["paper_match"] for r in reports)),
        "purity": {"mean": float(pur.mean()), "std": float(pur.std())},
        "category_runs": {c: int(sum(c not in r["missing"] for r in reports))
                          for c in CATEGORIES},
        "reports": reports,
    }


def format_stability(s: dict) -> str:
    cats = ", ".join(f"{c} {n}/{s['runs']}" for c, n in s["category_runs"].items())
    return (f"{s['method'] or 'regions'} over {s['runs']} runs: paper's five regions in "
            f"{s['paper_match']}/{s['runs']}; category purity {s['purity']['mean']:.3f} "
            f"+- {s['purity']['std']:.3f}; pairwise ARI mean {s['ari']['mean']:.3f} "
            f"(min {s['ari']['min']:.3f}); a region for each category: {cats}")


# ---------------------------------------------------------------------------------------------
# pictures


def plot_latent(latent, colours, path: str, names=None, title: str = "",
                max_points: int | None = 20000, seed: int = 0, axis_labels=("z1", "z2", "z3")):
    """A 3-D scatter of latent [N, 3], coloured by integer classes colours [N] (names[c] in the
    legend), saved as a PNG at path. At most max_points random points are drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    latent, colours = np.asarray(latent), np.asarray(colours)
    if latent.ndim != 2 or latent.shape[1] != 3:
        raise ValueError(f"latent must be [N, 3], got shape {latent.shape}")
    if colours.shape != (latent.shape[0],):
        raise ValueError(f"colours must be [{latent.shape[0]}], got shape {colours.shape}")
    rows = np.arange(len(latent))
    if max_points is not None and len(rows) > max_points:
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_points, replace=False))
    classes = np.unique(colours)
    cmap = plt.get_cmap("tab10" if len(classes) <= 10 else "tab20")
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    for i, c in enumerate(classes):
        sel = rows[colours[rows] == c]
        label = names[c] if names is not None else str(c)
        ax.scatter(*latent[sel].T, s=2, alpha=0.5, color=cmap(i % cmap.N),
                   label=f"{label} ({int((colours == c).sum())})", depthshade=False)
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    ax.set_zlabel(axis_labels[2])
    ax.set_title(title)
    ax.legend(loc="upper left", markerscale=5, fontsize=8)
    fig.tight_layout()
    files.write_figure(fig, path, 110)
    plt.close(fig)
    return path
