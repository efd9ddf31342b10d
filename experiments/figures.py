"""The paper's figures from sweep results. Each function draws one figure and saves it as
stem.png and stem.pdf (atomically); inputs are plain numpy arrays and dicts."""

from __future__ import annotations

import math
import os
import textwrap
import warnings

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from experiments.statistics import smooth
from experiments.store import save_figure
from latent.regions import METHOD_NAMES as NAMES

COLOURS = {"latent": "tab:blue", "object": "tab:green", "action": "tab:purple",
           "outcome": "tab:orange", "random": "tab:grey"}


def _figure(w=7.0, h=4.0, **subplots):
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig, fig.subplots(**subplots)


def _stem(path) -> str:
    path = os.fspath(path)
    return os.path.splitext(path)[0] if path.endswith((".png", ".pdf")) else path


def mse_curves(curves: dict, path, title: str = "Weighted MSE during exploration",
               significance: dict | None = None, ylabel: str = "weighted MSE (test split)"):
    """Mean +- std over runs of each method's curve [R, T] (the paper's Fig. 4a). significance:
    {"LatentIM vs OutcomeIM": bool [T], ...} drawn as marks under the curves where p < 0.001
    (its Fig. 4b)."""
    rows = 2 if significance else 1
    fig, axes = _figure(7.5, 4.2 + (1.2 if significance else 0), nrows=rows, squeeze=False,
                        gridspec_kw={"height_ratios": [4, 1.2] if significance else [1]})
    ax = axes[0, 0]
    for m, mse in curves.items():
        mse = np.asarray(mse, float)
        t = np.arange(1, mse.shape[1] + 1)
        mean, std = np.nanmean(mse, 0), np.nanstd(mse, 0)
        ax.plot(t, mean, label=f"{NAMES.get(m, m)} (n={mse.shape[0]})", color=COLOURS.get(m))
        ax.fill_between(t, mean - std, mean + std, alpha=0.2, color=COLOURS.get(m))
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.set_xlabel("exploration step")
    if significance:
        sa = axes[1, 0]
        for i, mask in enumerate(significance.values()):
            t = np.flatnonzero(np.asarray(mask)) + 1
            sa.scatter(t, np.full(len(t), i), marker="|", s=40, color="black")
        sa.set_yticks(range(len(significance)), list(significance), fontsize=7)
        sa.set_ylim(-0.5, len(significance) - 0.5)
        sa.set_xlim(ax.get_xlim())
        sa.set_xlabel("exploration step (marks: p < 0.001, post-hoc)")
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def lp_single_runs(lps: dict, path, window: int = 16, region_names: dict | None = None):
    """One run's LP per region [T, K] for each method, smoothed (the paper's Fig. 5)."""
    fig, axes = _figure(4.2 * len(lps), 3.6, ncols=len(lps), squeeze=False)
    for ax, (m, lp) in zip(axes[0], lps.items(), strict=True):
        lp = smooth(np.asarray(lp, float), window, axis=0)
        names = (region_names or {}).get(m) or [f"R{k + 1}" for k in range(lp.shape[1])]
        for k in range(lp.shape[1]):
            ax.plot(np.arange(1, len(lp) + 1), lp[:, k], label=names[k], lw=1.2)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(f"{NAMES.get(m, m)}, one run")
        ax.set_xlabel("exploration step")
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel(f"learning progress (smoothed, window {window})")
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def lp_mean(lp: np.ndarray, names, path, window: int = 16, points=None,
            title: str = "LatentIM: mean learning progress per region"):
    """Mean +- std over runs of LP [R, T, C] (regions aligned to categories; NaN where a run
    has no region of that category), smoothed; points: steps to mark (the paper's A-D)."""
    lp = smooth(np.asarray(lp, float), window, axis=1)
    fig, ax = _figure(7.5, 4.2)
    t = np.arange(1, lp.shape[1] + 1)
    for c, name in enumerate(names):
        with warnings.catch_warnings():  # a category no run has a region for: all NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            mean, std = np.nanmean(lp[:, :, c], 0), np.nanstd(lp[:, :, c], 0)
        n = int(np.isfinite(lp[:, 0, c]).sum())
        ax.plot(t, mean, label=f"{name} (n={n})")
        ax.fill_between(t, mean - std, mean + std, alpha=0.15)
    for i, p in enumerate(points or []):
        ax.axvline(p + 1, color="k", lw=0.5, ls=":")
        ax.text(p + 1, ax.get_ylim()[1], "ABCDEFGH"[i % 8], fontsize=8, va="top")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("exploration step")
    ax.set_ylabel(f"learning progress (smoothed, window {window})")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def sweep_lines(values, stats: dict, path, xlabel: str, title: str, paper: dict | None = None):
    """Final MSE mean +- std against a swept value, one line per method; paper: {method:
    [means]} drawn dashed beside ours (on a second axis: its scale differs)."""
    fig, ax = _figure(6.5, 4.6)
    for m, (mean, std) in stats.items():
        ax.errorbar(values, mean, yerr=std, marker="o", capsize=3, label=NAMES.get(m, m),
                    color=COLOURS.get(m))
    handles, labels = ax.get_legend_handles_labels()
    if paper:
        ax2 = ax.twinx()
        for m, means in paper.items():
            ax2.plot(values, means, ls="--", marker="x", color=COLOURS.get(m), alpha=0.6,
                     label=f"paper {NAMES.get(m, m)}")
        ax2.set_ylabel("paper's MSE (dashed)")
        more = ax2.get_legend_handles_labels()
        if len(more[0]) == len(handles):  # one column per method: ours above the paper's
            ours, theirs = zip(handles, labels, strict=True), zip(*more, strict=True)
            pairs = [x for pair in zip(ours, theirs, strict=True) for x in pair]
            handles, labels = [h for h, _ in pairs], [lb for _, lb in pairs]
        else:
            handles, labels = handles + more[0], labels + more[1]
    ax.set_xlabel(xlabel)
    ax.set_ylabel("final weighted MSE (ours)")
    ax.set_title(title)
    # one legend below the axes: inside, the two scales' lines leave it no free corner
    ax.legend(handles, labels, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14),
              ncol=len(stats) if paper else min(len(stats), 5), frameon=False)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def window_curves(thetas: dict, path, title: str, bounds: tuple[int, int] | None = None):
    """thetas: {method: [runs, steps] window}: the mean over runs with the 10-90% band of the
    runs, one line per method; bounds drawn dotted."""
    fig, ax = _figure(6.5, 4.0)
    for m, theta in thetas.items():
        theta = np.asarray(theta, np.float64)
        steps = np.arange(1, theta.shape[1] + 1)
        ax.plot(steps, theta.mean(axis=0), label=NAMES.get(m, m), color=COLOURS.get(m))
        lo, hi = np.percentile(theta, [10, 90], axis=0)
        ax.fill_between(steps, lo, hi, color=COLOURS.get(m), alpha=0.15, lw=0)
    for b in bounds or ():
        ax.axhline(b, color="grey", ls=":", lw=1)
    ax.set_xlabel("exploration step")
    ax.set_ylabel("window theta (update cycles)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def adaptation_curves(records: dict, path, title: str, refit_period: int):
    """records: {method: {"sizes" [runs, steps, K], "relabelled" [runs, steps], "split"
    [runs, steps]}} of adaptive regions. Left: regions holding data over the steps (mean over
    runs, 10-90% band); middle: the share of seen interactions each refit relabelled (mean
    over runs); right: the first method's first run, its regions' sizes over the steps
    (stacked), with its splits marked."""
    fig, axes = _figure(13.0, 4.0, ncols=3)
    for m, r in records.items():
        sizes = np.asarray(r["sizes"])
        steps = np.arange(1, sizes.shape[1] + 1)
        n = (sizes > 0).sum(axis=-1).astype(np.float64)
        axes[0].plot(steps, n.mean(axis=0), label=NAMES.get(m, m), color=COLOURS.get(m))
        lo, hi = np.percentile(n, [10, 90], axis=0)
        axes[0].fill_between(steps, lo, hi, color=COLOURS.get(m), alpha=0.15, lw=0)
        # the refit before step t is recorded at step t (t = period + 1, 2 period + 1, ...)
        at = np.arange(refit_period, sizes.shape[1], refit_period)
        axes[1].plot(at, 100 * np.asarray(r["relabelled"])[:, at].mean(axis=0), "o-",
                     label=NAMES.get(m, m), color=COLOURS.get(m), ms=4)
    axes[0].set_xlabel("exploration step")
    axes[0].set_ylabel("regions holding interactions")
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("refit after step")
    axes[1].set_ylabel("seen interactions relabelled (%)")
    first = next(iter(records))
    sizes = np.asarray(records[first]["sizes"])[0]  # [steps, K]
    steps = np.arange(1, sizes.shape[0] + 1)
    axes[2].stackplot(steps, sizes.T, labels=[f"region {k}" for k in range(sizes.shape[1])])
    for t in np.flatnonzero(np.asarray(records[first]["split"])[0] >= 0):
        axes[2].axvline(t + 1, color="k", ls=":", lw=1)
    axes[2].set_xlabel("exploration step")
    axes[2].set_ylabel("interactions per region")
    axes[2].set_title(f"{NAMES.get(first, first)}, run 0 (dotted: splits)", fontsize=9)
    axes[2].legend(fontsize=7, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def live_curves(curves: dict, routing: dict, path, title: str):
    """Left: curves {variant label: {method: (n_used [runs, steps], mse [runs, steps])}}, the
    mean MSE over runs against the mean number of interactions learnt from, one colour per
    method, one line style per variant. Right: routing {method: (filed_as_routed [runs, steps],
    kept [runs, steps])}, the share of each step's kept candidates filed under the region they
    were routed to (over all runs)."""
    fig, (ax, ax2) = _figure(12.0, 5.5, ncols=2)
    styles = ("--", "-", ":", "-.")
    for (label, by_method), style in zip(curves.items(), styles, strict=False):
        for m, (used, mse) in by_method.items():
            ax.plot(np.asarray(used, np.float64).mean(axis=0),
                    np.asarray(mse, np.float64).mean(axis=0), style, color=COLOURS.get(m),
                    label=f"{NAMES.get(m, m)}, {label}")
    ax.set_xlabel("interactions learnt from (mean over runs)")
    ax.set_ylabel("weighted MSE (test split)")
    ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.13),
              frameon=False)
    for m, (agree, kept) in routing.items():
        kept = np.asarray(kept, np.float64).sum(axis=0)
        share = np.asarray(agree, np.float64).sum(axis=0) / np.maximum(kept, 1)
        ax2.plot(np.arange(1, len(share) + 1), 100 * np.where(kept > 0, share, np.nan),
                 color=COLOURS.get(m), label=NAMES.get(m, m))
    ax2.set_xlabel("exploration step")
    ax2.set_ylabel("kept candidates filed as routed (%)")
    ax2.set_ylim(0, 105)
    ax2.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def grouped_bars(rows: list, path, title: str, ylabel: str = "final weighted MSE"):
    """rows: [(label, {method: (mean, std)}), ...] as groups of bars."""
    methods = list(dict.fromkeys(m for _, s in rows for m in s))
    fig, ax = _figure(1.6 * len(rows) + 2.5, 4.0)
    width = 0.8 / max(len(methods), 1)
    for j, m in enumerate(methods):
        x = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(rows))]
        mean = [s.get(m, (np.nan, np.nan))[0] for _, s in rows]
        std = [s.get(m, (np.nan, np.nan))[1] for _, s in rows]
        ax.bar(x, mean, width, yerr=std, capsize=2, label=NAMES.get(m, m), color=COLOURS.get(m))
    ax.set_xticks(range(len(rows)), [label for label, _ in rows], fontsize=8)
    ax.set_ylabel(ylabel)
    # wrapped to the figure's width (about 11 characters per inch at this size)
    ax.set_title(textwrap.fill(title, max(int(11 * (1.6 * len(rows) + 2.5)), 30)), fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def region_composition(report: dict, path, title: str = ""):
    """Stacked bars per region: shares of object types, gripper states and lifted."""
    regions = report["regions"]
    fig, axes = _figure(11, 4.2, ncols=3)
    for ax, key, what in ((axes[0], "objects", "object type"), (axes[1], "grippers", "gripper"),
                          (axes[2], "categories", "gripper x lifted")):
        names = list(regions[0][key]) if regions else []
        bottom = np.zeros(len(regions))
        for name in names:
            share = np.array([r[key][name] for r in regions])
            ax.bar(range(len(regions)), share, bottom=bottom, label=name)
            bottom += share
        ax.set_xticks(range(len(regions)),
                      [f"R{r['region'] + 1}\n{r['reads_as'] or '-'}\nn={r['n']}"
                       for r in regions], fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_title(what, fontsize=9)
        # below the region labels: a full bar leaves no free corner inside
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.27), ncol=3,
                  frameon=False)
    axes[0].set_ylabel("share within region")
    fig.suptitle(title or f"{report.get('method', '')} regions", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, _stem(path))


def cae_reconstructions(state, images, path: str, columns: int = 6,
                        titles: list[str] | None = None, max_images: int = 64) -> str:
    """A CAE's (latent.cae.TrainState) depth images beside their reconstructions, as path (a
    PNG): pairs (original | reconstruction), `columns` pairs a row, both in the scaled [0, 1]
    depth (bright = near), on one grey scale."""
    from latent import cae

    cfg = state.cfg
    x = cae.check_images(images, cfg)[:max_images]
    recon = np.asarray(cae.reconstruct(state, x))
    orig01 = np.asarray(cae.scale_depth(x, cfg))
    rec01 = np.asarray(cae.scale_depth(recon, cfg))
    n = len(x)
    columns = max(1, min(columns, n))
    rows = math.ceil(n / columns)
    fig = Figure(figsize=(2 * columns * 1.3, rows * 1.45))
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 2 * columns, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i in range(n):
        r, c = divmod(i, columns)
        label = titles[i] if titles is not None else str(i)
        for j, (img, kind) in enumerate(((orig01[i], "orig"), (rec01[i], "recon"))):
            ax = axes[r, 2 * c + j]
            ax.imshow(img, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
            ax.set_title(f"{label} {kind}", fontsize=7)
    fig.suptitle("CAE: original | reconstruction (scaled depth, bright = near)", fontsize=9)
    fig.tight_layout()
    path = os.fspath(path)
    return save_figure(fig, path.removesuffix(".png"), formats=("png",), dpi=100)[0]


def physics_worlds(table: dict, path):
    """The physics study's table (`experiments.physics_table`): per physics variant the five
    methods' final MSE scored in their own regions (left) and routed (right), each variant's
    learnability floor as a dashed line across its group; error bars: the std over runs where
    the rows carry it (own_std, routed_std)."""
    rows = table["rows"]
    methods = [m for m in NAMES if any(m in r["own"] for r in rows)]
    fig, axes = _figure(11.0, 4.2, ncols=2, sharey=True)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(rows))
    for ax, scoring, title in ((axes[0], "own", "scored in its own region"),
                               (axes[1], "routed", "routed by its inputs")):
        for i, m in enumerate(methods):
            # None where a variant has no spread (one run)
            std = np.array([(r.get(f"{scoring}_std") or {}).get(m) for r in rows], dtype=float)
            ax.bar(x - 0.4 + (i + 0.5) * width,
                   [r[scoring].get(m, np.nan) for r in rows], width,
                   yerr=None if np.isnan(std).all() else std, capsize=1.5,
                   error_kw={"linewidth": 0.6}, color=COLOURS.get(m), label=NAMES.get(m, m))
        for j, r in enumerate(rows):
            if r.get("floor") is not None:
                ax.hlines(r["floor"], j - 0.42, j + 0.42, colors="black", linestyles="dashed",
                          linewidth=1, label="learnability floor" if j == 0 else None)
        ax.set_xticks(x, [r["physics"] for r in rows], fontsize=8, rotation=15)
        ax.set_title(f"Final weighted MSE, {title}", fontsize=10)
    axes[0].set_ylabel(f"final weighted MSE (mean of {table.get('runs_per_method', '?')} runs)")
    axes[1].legend(fontsize=7)
    return save_figure(fig, _stem(path))
