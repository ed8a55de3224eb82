"""Figures for continual-learning runs (training plots and mining diagnostics); every function writes one PNG and
returns its path.

Figures are drawn with matplotlib's object-oriented API on an Agg canvas (``matplotlib.figure.Figure``),
never through ``pyplot``: this works headless, does not change the caller's global backend, and does not
leak figures in long training processes. scikit-learn (for PCA) is imported only inside the function that
needs it.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from lerobot_anchors.eval.metrics import _as_success_matrix, _check_names, pairwise_delta

logger = logging.getLogger(__name__)

__all__ = [
    "plot_delta_histogram",
    "plot_latent_pca",
    "plot_loss_matrix",
    "plot_step2_diagnostics",
    "plot_success_matrix",
    "plot_task_curves",
]

_DPI = 120


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as PNG to ``path`` (parents created) and return the path."""
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"`path` must end in .png (these plots are written as PNG); got {str(out)!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")  # a crash mid-write leaves the previous plot
    try:
        fig.savefig(tmp, format="png", bbox_inches="tight")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    logger.info("wrote %s", out)
    return out


def _short(name: str, width: int = 28) -> str:
    """Task descriptions are long sentences; keep tick labels readable."""
    return name if len(name) <= width else name[: width - 1] + "\u2026"


def plot_success_matrix(
    c: Any, task_names: Sequence[str], path: str | Path, title: str | None = None
) -> Path:
    """Heatmap of the success matrix with the value in each cell.

    Rows are the task evaluated, columns "after training task j". Zero-shot cells (``j < i``) are drawn in
    grey italics so they are not read as retention; NaN cells are left blank.
    """
    arr = _as_success_matrix(c)
    names = _check_names(task_names, arr.shape[0])
    n = len(names)
    size = max(3.5, 0.65 * n + 2.0)
    fig = _new_figure(size + 1.0, size)
    ax = fig.add_subplot()
    img = ax.imshow(np.ma.masked_invalid(arr), cmap="viridis", vmin=0.0, vmax=1.0)
    fig.colorbar(img, ax=ax, fraction=0.046, pad=0.04, label="success rate")
    for i in range(n):
        for j in range(n):
            v = arr[i, j]
            if not math.isfinite(v):
                continue
            zero_shot = j < i
            ax.text(
                j,
                i,
                f"{v:.2f}",
                ha="center",
                va="center",
                fontsize=8 if n <= 10 else 6,
                color=("0.6" if zero_shot else ("black" if v > 0.6 else "white")),
                style="italic" if zero_shot else "normal",
            )
    labels = [_short(t) for t in names]
    ax.set_xticks(range(n), labels, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(n), labels, fontsize=8)
    ax.set_xlabel("after training task j")
    ax.set_ylabel("task evaluated i")
    ax.set_title(title or "Success matrix $c_{i,j}$")
    return _save(fig, path)


def plot_loss_matrix(
    loss: Any, task_names: Sequence[str], path: str | Path, title: str | None = None
) -> Path:
    """Heatmap of the held-out loss matrix ``L[i, j]`` (task ``i``'s held-out loss after training task ``j``).

    The forgetting picture of a run without a simulator: a row that gets brighter to the right of its
    diagonal is a task being forgotten. The colour range comes from the data (losses are unbounded);
    NaN cells (not yet evaluated) are blank.
    """
    arr = np.asarray(loss, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"loss must be a square (N, N) matrix, got shape {arr.shape}")
    names = _check_names(task_names, arr.shape[0])
    n = len(names)
    finite = arr[np.isfinite(arr)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if vmax <= vmin:
        vmax = vmin + 1e-6
    size = max(3.5, 0.65 * n + 2.0)
    fig = _new_figure(size + 1.0, size)
    ax = fig.add_subplot()
    img = ax.imshow(np.ma.masked_invalid(arr), cmap="magma", vmin=vmin, vmax=vmax)
    fig.colorbar(img, ax=ax, fraction=0.046, pad=0.04, label="held-out loss")
    mid = (vmin + vmax) / 2
    for i in range(n):
        for j in range(n):
            v = arr[i, j]
            if math.isfinite(v):
                ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=8 if n <= 10 else 6,
                        color="black" if v > mid else "white")  # fmt: skip
    labels = [_short(t) for t in names]
    ax.set_xticks(range(n), labels, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(n), labels, fontsize=8)
    ax.set_xlabel("after training task j")
    ax.set_ylabel("task evaluated i")
    ax.set_title(title or "Held-out loss $L_{i,j}$")
    return _save(fig, path)


def plot_task_curves(c: Any, task_names: Sequence[str], path: str | Path, title: str | None = None) -> Path:
    """Per-task success across the sequence (x = tasks trained so far), as in the paper's Figure 3.

    Each task's curve is solid from the moment it is trained and dashed over its zero-shot part, so abrupt
    drops at task borders (conflicts) and rebounds stand out.
    """
    arr = _as_success_matrix(c)
    names = _check_names(task_names, arr.shape[0])
    n = len(names)
    fig = _new_figure(max(5.0, 0.7 * n + 3.0), 4.0)
    ax = fig.add_subplot()
    x = np.arange(1, n + 1)
    cmap = _task_cmap(n)
    for i in range(n):
        color = cmap(i)
        if i > 0 and np.isfinite(arr[i, : i + 1]).any():
            ax.plot(x[: i + 1], arr[i, : i + 1], ls=":", color=color, alpha=0.5)
        ax.plot(x[i:], arr[i, i:], marker="o", ms=3, color=color, label=_short(names[i], 40))
    ax.set_xticks(x, [str(k) for k in x])
    ax.set_xlabel("number of tasks trained")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.set_title(title or "Per-task success across the sequence")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    return _save(fig, path)


def _task_cmap(n: int):
    import matplotlib

    return matplotlib.colormaps["tab10" if n <= 10 else "tab20"]


def plot_latent_pca(
    old_latents: Any,
    new_latents: Any,
    path: str | Path,
    *,
    overlap_idx: Any = None,
    disagreement_idx: Any = None,
    anchor_idx: Any = None,
    old_task_ids: Any = None,
    max_points: int = 5000,
    seed: int = 0,
    title: str | None = None,
) -> Path:
    """2-D PCA of old- and new-task latents with the mining sets marked (paper Figures 4 and 5).

    PCA is fitted on a joint (sub)sample of old and new latents so both live in one projection. Old points
    are grey, or coloured by ``old_task_ids``; new points are red; ``overlap_idx`` (into new: the in-
    distribution set), ``disagreement_idx`` (into new: the action-disagreement set) and ``anchor_idx`` (into
    old: Memory Anchors) are overlaid. Each background cloud and each marked set is subsampled to at most
    ``max_points`` points (seeded) so large datasets plot quickly.
    """
    from sklearn.decomposition import PCA

    old = _as_latents(old_latents, "old_latents")
    new = _as_latents(new_latents, "new_latents")
    if old.shape[1] != new.shape[1]:
        raise ValueError(
            f"`old_latents` and `new_latents` must have the same latent size; got {old.shape[1]} and "
            f"{new.shape[1]}"
        )
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 10:
        raise ValueError(f"`max_points` must be an int >= 10; got {max_points!r}")
    overlap = _as_index(overlap_idx, new.shape[0], "overlap_idx", "new_latents")
    disagreement = _as_index(disagreement_idx, new.shape[0], "disagreement_idx", "new_latents")
    anchors = _as_index(anchor_idx, old.shape[0], "anchor_idx", "old_latents")
    task_ids = None
    if old_task_ids is not None:
        task_ids = np.asarray(old_task_ids)
        if task_ids.shape != (old.shape[0],):
            raise ValueError(
                f"`old_task_ids` must have one entry per old latent ({old.shape[0]}); got shape {task_ids.shape}"
            )

    rng = np.random.default_rng([seed, 0x9CA])

    def sub(idx: np.ndarray) -> np.ndarray:
        return idx if idx.size <= max_points else np.sort(rng.choice(idx, max_points, replace=False))

    old_sel = sub(np.arange(old.shape[0]))
    new_sel = sub(np.arange(new.shape[0]))
    fit_data = np.concatenate([old[old_sel], new[new_sel]])
    n_comp = min(2, fit_data.shape[1], fit_data.shape[0])
    pca = PCA(n_components=n_comp, random_state=seed).fit(fit_data)

    def project(x: np.ndarray) -> np.ndarray:
        z = pca.transform(x) if x.shape[0] else np.zeros((0, n_comp))
        return z if n_comp == 2 else np.concatenate([z, np.zeros((z.shape[0], 2 - n_comp))], axis=1)

    fig = _new_figure(6.5, 5.5)
    ax = fig.add_subplot()
    z_old = project(old[old_sel])
    if task_ids is None:
        ax.scatter(z_old[:, 0], z_old[:, 1], s=4, c="0.65", alpha=0.4, lw=0, label="old tasks")
    else:
        ids = task_ids[old_sel]
        uniq = np.unique(ids).tolist()
        cmap = _task_cmap(len(uniq))
        for k, t in enumerate(uniq):
            m = ids == t
            ax.scatter(
                z_old[m, 0], z_old[m, 1], s=4, color=cmap(k % cmap.N), alpha=0.4, lw=0, label=f"old task {t}"
            )
    z_new = project(new[new_sel])
    ax.scatter(z_new[:, 0], z_new[:, 1], s=4, c="#e8706e", alpha=0.4, lw=0, label="new task")
    if overlap.size:
        z = project(new[sub(overlap)])
        ax.scatter(
            z[:, 0], z[:, 1], s=14, facecolors="none", edgecolors="#f0a030", lw=0.7, label="overlap (new)"
        )
    if disagreement.size:
        z = project(new[sub(disagreement)])
        ax.scatter(z[:, 0], z[:, 1], s=18, marker="x", c="#b01010", lw=0.9, label="action disagreement (new)")
    if anchors.size:
        z = project(old[sub(anchors)])
        ax.scatter(
            z[:, 0],
            z[:, 1],
            s=36,
            marker="*",
            c="#1f3fbf",
            edgecolors="white",
            lw=0.3,
            label="memory anchors (old)",
        )
    ratio = pca.explained_variance_ratio_
    ax.set_xlabel(f"PC1 ({100 * ratio[0]:.1f}% var.)")
    ax.set_ylabel(f"PC2 ({100 * ratio[1]:.1f}% var.)" if n_comp == 2 else "PC2 (n/a: 1-D latents)")
    ax.set_title(title or "Observation latents: old vs new task")
    ax.legend(fontsize=7, markerscale=2, loc="best", framealpha=0.8)
    return _save(fig, path)


def _as_latents(x: Any, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"`{name}` must be a non-empty (N, D) array of latents; got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"`{name}` contains NaN/inf; check the encoder output")
    return arr


def _as_index(idx: Any, n: int, name: str, into: str) -> np.ndarray:
    if idx is None:
        return np.zeros(0, dtype=np.int64)
    arr = np.asarray(idx)
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"`{name}` must be a 1-D integer array of row positions into `{into}`")
    if arr.min() < 0 or arr.max() >= n:
        raise ValueError(
            f"`{name}` must index rows of `{into}` (0..{n - 1}); got range [{arr.min()}, {arr.max()}]. "
            "Pass positions into the latent arrays, not global dataset indices"
        )
    return np.unique(arr.astype(np.int64))


def plot_delta_histogram(
    c_or_deltas: Any, path: str | Path, bins: int = 21, title: str | None = None
) -> Path:
    """Histogram of task-task interactions ``Delta_{i,j}`` (paper Figure 9).

    ``c_or_deltas`` is a success matrix ``(N, N)``, a stack or list of success matrices (e.g. one per task
    order, pooled as in the paper), or a 1-D array of deltas already computed.
    """
    deltas = _collect_deltas(c_or_deltas)
    deltas = deltas[np.isfinite(deltas)]
    if deltas.size == 0:
        raise ValueError("`c_or_deltas` holds no finite task-task interaction (need >= 2 evaluated tasks)")
    fig = _new_figure(5.0, 3.6)
    ax = fig.add_subplot()
    lim = max(0.05, float(np.abs(deltas).max()))
    ax.hist(deltas, bins=np.linspace(-lim, lim, bins + 1), color="#4c72b0", edgecolor="white")
    ax.axvline(0.0, color="black", lw=0.8)
    ax.axvline(float(deltas.mean()), color="#c44e52", ls="--", lw=1.0, label=f"mean = {deltas.mean():.3f}")
    ax.set_xlabel(r"$\Delta_{i,j} = c_{i,j-1} - c_{i,j}$  (> 0: task j made task i worse)")
    ax.set_ylabel("count")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title or f"Task-task interactions (n = {deltas.size})")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _collect_deltas(x: Any) -> np.ndarray:
    if isinstance(x, (list, tuple)) and x and np.ndim(x[0]) == 2:
        return np.concatenate([pairwise_delta(m).ravel() for m in x])
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 1:
        return arr
    if arr.ndim == 2:
        return pairwise_delta(arr).ravel()
    if arr.ndim == 3:
        return np.concatenate([pairwise_delta(m).ravel() for m in arr])
    raise ValueError(
        "`c_or_deltas` must be a success matrix (N, N), a list/stack of them, or a 1-D array of deltas; "
        f"got shape {arr.shape}"
    )


def plot_step2_diagnostics(
    path: str | Path,
    *,
    new_disagreement: Any | None,
    overlap_idx: Any,
    disagreement_idx: Any,
    threshold: float | None,
    rule: str,
    heldout_disagreement: Any | None = None,
    disagreement_positions: Any = (),
    anchor_positions: Any = (),
    bins: int = 30,
    title: str | None = None,
    fallback: str | None = None,
) -> Path:
    """Step 2 of one boundary at a glance: does the disagreement threshold separate anything, and where
    in their episodes do the disagreement set and the anchors lie?

    Left: the old policy's disagreement on the new frames (all of them, and the step-1 overlap set that
    step 2 filters), the held-out old-task disagreement it is calibrated on, and the threshold (``mu + 2
    sigma`` for the ``heldout`` rule, the top-share cut-off for ``top_share``); the title gives the pass
    rate ``|D_OD| / |D_SID|``. A pass rate of 0 % or 100 % means step 2 did not discriminate.
    Right: the position of each frame within its episode (frame index / (episode length - 1), 0 = start),
    for the disagreement set (new task) and the top anchors (old tasks). Anchors piled at 0 are
    episode-start frames: what the miner finds when step 2 passes the whole overlap set.
    """
    n_overlap = int(np.size(overlap_idx))
    n_dis = int(np.size(disagreement_idx))
    fig = _new_figure(10.0, 3.8)
    ax, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    rate = f"{n_dis}/{n_overlap} = {n_dis / n_overlap:.0%}" if n_overlap else "no overlap"
    if fallback:
        rate = f"0/{n_overlap} (fell back to the overlap set)"
    if new_disagreement is not None and np.size(new_disagreement):
        d = np.asarray(new_disagreement, dtype=np.float64)
        parts = [d[np.isfinite(d)]]
        ho = None if heldout_disagreement is None else np.asarray(heldout_disagreement, dtype=np.float64)
        if ho is not None and ho.size:
            parts.append(ho[np.isfinite(ho)])
        lo, hi = min(float(p.min()) for p in parts if p.size), max(float(p.max()) for p in parts if p.size)
        edges = np.linspace(lo, hi if hi > lo else lo + 1e-6, bins + 1)
        ax.hist(d, bins=edges, color="#bbbbbb", label=f"new frames (n={d.size})")
        if n_overlap:
            ax.hist(d[np.asarray(overlap_idx, dtype=np.int64)], bins=edges, color="#4c72b0", alpha=0.8,
                    label=f"overlap set (n={n_overlap})")  # fmt: skip
        if ho is not None and ho.size:
            ax.hist(
                ho, bins=edges, histtype="step", color="#55a868", lw=1.5, label=f"held-out old (n={ho.size})"
            )
        if threshold is not None and np.isfinite(threshold):
            name = r"$\mu + 2\sigma$" if rule == "heldout" else "top-share cut-off"
            ax.axvline(float(threshold), color="#c44e52", ls="--", lw=1.2, label=f"{name} = {threshold:.3g}")
        ax.set_xlabel("action disagreement (noise -> denoise)")
        ax.set_ylabel("frames")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no disagreement probe\n(ablation: step 2 skipped)", ha="center", va="center")
        ax.set_axis_off()
    ax.set_title(f"step 2 ({rule}): pass rate {rate}", fontsize=9)
    edges = np.linspace(0.0, 1.0, 11)
    for values, colour, label in (
        (disagreement_positions, "#c44e52", "disagreement set (new)"),
        (anchor_positions, "#8172b2", "top anchors (old)"),
    ):
        v = np.asarray(values, dtype=np.float64)
        if v.size:
            ax2.hist(v, bins=edges, weights=np.full(v.size, 1.0 / v.size), histtype="step", lw=1.8, color=colour,
                     label=f"{label}, n={v.size}")  # fmt: skip
    ax2.set_xlim(0.0, 1.0)
    ax2.set_xlabel("position in episode (0 = first frame, 1 = last)")
    ax2.set_ylabel("share of frames")
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=7)
    ax2.set_title("where the conflict lies", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)
