"""Planning a buffer export: which source frames go into which exported episode (no file is written).

A plan is a pure function of the source datasets (their loaded rows), the selection (global indices,
reasons, scores) and the context window, so it can be checked and tested before anything is written.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_anchors.data.export.common import (
    LEROBOT_DEFAULT_KEYS,
    SELECTABLE_REASONS,
    BufferExportError,
    column,
)
from lerobot_anchors.data.tasks import dataset_offsets, offsets_to_local

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.samplers.manifest import BufferManifest


@dataclass(frozen=True)
class Selection:
    """The frames of a buffer in manifest order: global indices, reasons and scores (NaN = none)."""

    indices: np.ndarray  # (M,) int64
    reasons: np.ndarray  # (M,) str
    scores: np.ndarray  # (M,) float64

    def __len__(self) -> int:
        return int(len(self.indices))

    @classmethod
    def from_manifest(cls, manifest: BufferManifest) -> Selection:
        return cls.from_arrays(manifest.indices, manifest.reasons, manifest.scores)

    @classmethod
    def from_arrays(
        cls,
        indices: Sequence[int] | np.ndarray,
        reasons: Sequence[str] | np.ndarray,
        scores: Sequence[float | None] | np.ndarray | None = None,
    ) -> Selection:
        """Validate raw arrays (whole, unique indices; one known reason and one score per index)."""
        idx = np.asarray(indices).reshape(-1)
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            if not np.all(np.equal(np.mod(idx, 1), 0)):
                raise BufferExportError("indices must be whole numbers (global frame indices).")
        idx = idx.astype(np.int64)
        n = len(idx)
        if n == 0:
            raise BufferExportError(
                "indices is empty; there is nothing to export (a LeRobot dataset needs frames)."
            )
        reasons_arr = np.asarray(reasons, dtype=str).reshape(-1)
        scores_arr = (
            np.full(n, np.nan, dtype=np.float64)
            if scores is None
            else np.asarray([np.nan if s is None else s for s in scores], dtype=np.float64).reshape(-1)
        )
        if len(reasons_arr) != n or len(scores_arr) != n:
            raise BufferExportError(
                f"indices has {n} entries but reasons has {len(reasons_arr)} and scores {len(scores_arr)}; "
                "pass one reason and one score (NaN when none) per index."
            )
        bad = sorted(set(reasons_arr.tolist()) - SELECTABLE_REASONS)
        if bad:
            raise BufferExportError(
                f"reasons has unknown values {bad}; allowed: {sorted(SELECTABLE_REASONS)}."
            )
        uniq, counts = np.unique(idx, return_counts=True)
        if len(uniq) != n:
            dup = uniq[counts > 1]
            raise BufferExportError(
                f"indices has duplicates {dup[:5].tolist()}; a buffer holds each frame once."
            )
        return cls(idx, reasons_arr, scores_arr)

    def counts(self) -> dict[str, int]:
        return {r: int(np.sum(self.reasons == r)) for r in sorted(set(self.reasons.tolist()))}


@dataclass
class Run:
    """One exported episode: source frames ``[start, stop)`` (``index`` values) of one source episode."""

    source: int
    episode: int
    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass
class SourceView:
    """Numpy views of one source's loaded rows, for O(1) lookups while planning and writing."""

    index: np.ndarray  # the ``index`` column, ascending
    episode: np.ndarray
    frame: np.ndarray
    task_index: np.ndarray
    ep_from: dict[int, int] = field(default_factory=dict)
    ep_to: dict[int, int] = field(default_factory=dict)

    def rows_of(self, idx: np.ndarray, k: int, repo_id: str) -> np.ndarray:
        rows = np.searchsorted(self.index, idx)
        ok = (rows < len(self.index)) & (self.index[np.minimum(rows, len(self.index) - 1)] == idx)
        if not ok.all():
            missing = idx[~ok][:5].tolist()
            raise BufferExportError(
                f"indices map to source frames {missing} of sources[{k}] ('{repo_id}'), which are not in its "
                "loaded rows (an episodes= filter?). Pass the source datasets as the trainer loaded them, "
                "and offsets= if the trainer's global index space differs from cumulative total_frames."
            )
        return rows


@dataclass
class ExportPlan:
    """Everything the writer needs: features, context, the runs and where each selected frame is."""

    sources: list[LeRobotDataset]
    selection: Selection
    features: dict[str, dict]  # the exported source features (videos as images), without anchors.*
    video_keys: list[str]
    dropped: list[str]
    fps: int
    before: int
    after: int
    offsets: np.ndarray  # (K,) start of each source in the global index space (GlobalFrames' convention)
    views: list[SourceView]
    runs: list[Run]
    selected_at: dict[tuple[int, int], int]  # (source, source index) -> position in the manifest

    @property
    def n_frames(self) -> int:
        """Frames written: selected plus context."""
        return sum(len(r) for r in self.runs)


def context_from_delta_timestamps(
    delta_timestamps: Mapping[str, Sequence[float]], fps: int
) -> tuple[int, int]:
    """Frames before / after the current one that ``delta_timestamps`` windows read at ``fps``.

    Diffusion's ``{"observation.*": [-0.1, 0], "action": [-0.1, ..., 1.4]}`` at 10 fps gives ``(1, 14)``.
    """
    offsets = [round(float(d) * fps) for deltas in delta_timestamps.values() for d in deltas]
    if not offsets:
        return 0, 0
    return max(0, -min(offsets)), max(0, max(offsets))


def resolve_context(
    context_frames: int | tuple[int, int] | None,
    delta_timestamps: Mapping[str, Sequence[float]] | None,
    fps: int,
) -> tuple[int, int]:
    """``(before, after)`` from an explicit ``context_frames`` or else the policy's windows."""
    if context_frames is None:
        return context_from_delta_timestamps(delta_timestamps, fps) if delta_timestamps else (0, 0)
    if isinstance(context_frames, int | np.integer):
        before = after = int(context_frames)
    else:
        try:
            before, after = (int(v) for v in context_frames)
        except (TypeError, ValueError) as exc:
            raise BufferExportError(
                f"context_frames={context_frames!r} must be an int (frames on each side) or a "
                "(before, after) pair, e.g. (1, 14) for diffusion's default windows."
            ) from exc
    if before < 0 or after < 0:
        raise BufferExportError(f"context_frames={context_frames!r} must be >= 0 on both sides.")
    return before, after


def exportable_features(ds: LeRobotDataset) -> tuple[dict[str, dict], list[str], list[str]]:
    """Features of the export (videos -> images), the source video keys, and the dropped keys."""
    from lerobot.datasets.language import LANGUAGE_COLUMNS

    features: dict[str, dict] = {}
    video_keys: list[str] = []
    dropped: list[str] = []
    depth_keys = set(getattr(ds.meta, "depth_keys", []) or [])
    for key, ft in ds.meta.features.items():
        if key in LEROBOT_DEFAULT_KEYS:
            continue
        if key.startswith("anchors."):
            raise BufferExportError(
                f"source dataset '{ds.repo_id}' already has a feature '{key}': it is an exported buffer. "
                "Export from the original source dataset instead."
            )
        if key in LANGUAGE_COLUMNS or ft["dtype"] in {"string", "language"} or key in depth_keys:
            dropped.append(key)
            continue
        ft = {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft.get("names")}
        if ft["dtype"] == "video":
            video_keys.append(key)
            ft["dtype"] = "image"
        features[key] = ft
    return features, video_keys, dropped


def _check_compatible(sources: list[LeRobotDataset], features: list[dict[str, dict]]) -> None:
    first = sources[0]
    for k, (ds, ft) in enumerate(zip(sources, features)):
        if ds.fps != first.fps:
            raise BufferExportError(
                f"sources[{k}] ('{ds.repo_id}') has fps {ds.fps}, sources[0] has {first.fps}; "
                "a buffer is one dataset with one fps, so export sources with the same fps."
            )
        a = {key: (f["dtype"], tuple(f["shape"])) for key, f in features[0].items()}
        b = {key: (f["dtype"], tuple(f["shape"])) for key, f in ft.items()}
        if a != b:
            diff = sorted(set(a.items()) ^ set(b.items()))
            raise BufferExportError(
                f"sources[{k}] ('{ds.repo_id}') has different features from sources[0]: {diff}; "
                "all sources of one buffer need identical features (keys, dtypes, shapes)."
            )


def source_view(ds: LeRobotDataset) -> SourceView:
    index = column(ds, "index").astype(np.int64)
    if len(index) > 1 and np.any(np.diff(index) <= 0):
        raise BufferExportError(
            f"source '{ds.repo_id}' rows are not strictly sorted by 'index' (first break after row "
            f"{int(np.flatnonzero(np.diff(index) <= 0)[0])}); this is not a LeRobot v3 dataset layout."
        )
    view = SourceView(
        index=index,
        episode=column(ds, "episode_index").astype(np.int64),
        frame=column(ds, "frame_index").astype(np.int64),
        task_index=column(ds, "task_index").astype(np.int64),
    )
    eps = ds.meta.episodes
    for ep, lo, hi in zip(eps["episode_index"], eps["dataset_from_index"], eps["dataset_to_index"]):
        view.ep_from[int(ep)] = int(lo)
        view.ep_to[int(ep)] = int(hi)
    return view


def plan_runs(
    locs: list[tuple[int, int, int]], views: list[SourceView], before: int, after: int
) -> list[Run]:
    """Merge each selected frame's context window into maximal runs per (source, episode)."""
    windows: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for k, ep, idx in locs:
        lo = max(views[k].ep_from[ep], idx - before)
        hi = min(views[k].ep_to[ep], idx + after + 1)
        windows.setdefault((k, ep), []).append((lo, hi))
    runs: list[Run] = []
    for (k, ep), spans in sorted(windows.items()):
        spans.sort()
        cur_lo, cur_hi = spans[0]
        for lo, hi in spans[1:]:
            if lo <= cur_hi:  # overlapping or adjacent: one contiguous piece of the source episode
                cur_hi = max(cur_hi, hi)
            else:
                runs.append(Run(k, ep, cur_lo, cur_hi))
                cur_lo, cur_hi = lo, hi
        runs.append(Run(k, ep, cur_lo, cur_hi))
    return runs


def plan_export(
    sources: Sequence[LeRobotDataset],
    selection: Selection,
    *,
    context_frames: int | tuple[int, int] | None = None,
    delta_timestamps: Mapping[str, Sequence[float]] | None = None,
    offsets: Sequence[int] | None = None,
) -> ExportPlan:
    """Check the sources against the selection and lay out the exported episodes.

    Raises:
        BufferExportError: incompatible sources, bad offsets, indices outside the sources or not loaded.
    """
    sources = list(sources)
    if not sources:
        raise BufferExportError("sources is empty; pass the source LeRobotDataset(s) the indices refer to.")
    feats, video_keys, dropped = zip(*(exportable_features(ds) for ds in sources), strict=True)
    _check_compatible(sources, list(feats))
    fps = int(sources[0].fps)
    before, after = resolve_context(context_frames, delta_timestamps, fps)

    sizes = np.asarray([int(ds.meta.total_frames) for ds in sources], dtype=np.int64)
    if offsets is None:
        offsets_arr = dataset_offsets(sizes)  # the trainer's own index space (GlobalFrames.frame_offsets)
    else:
        offsets_arr = np.asarray(offsets, dtype=np.int64).reshape(-1)
        if len(offsets_arr) != len(sources) or np.any(np.diff(offsets_arr) < 0) or offsets_arr[0] < 0:
            raise BufferExportError(
                f"offsets={list(offsets)} must give one non-decreasing start >= 0 per source ({len(sources)})."
            )
    idx = selection.indices
    end = int(offsets_arr[-1] + sizes[-1])
    if idx.min() < 0 or idx.max() >= end:
        raise BufferExportError(
            f"indices span [{int(idx.min())}, {int(idx.max())}] but the sources cover global frames "
            f"[0, {end}); the indices do not belong to these source datasets."
        )
    src_of, local = offsets_to_local(offsets_arr, sizes, idx)

    views = [source_view(ds) for ds in sources]
    rows = np.empty(len(idx), dtype=np.int64)
    for k, ds in enumerate(sources):
        sel = np.flatnonzero(src_of == k)
        if len(sel):
            rows[sel] = views[k].rows_of(local[sel], k, ds.repo_id)
    episodes = [int(views[k].episode[r]) for k, r in zip(src_of, rows)]
    runs = plan_runs(list(zip(src_of.tolist(), episodes, local.tolist())), views, before, after)
    return ExportPlan(
        sources=sources,
        selection=selection,
        features=dict(feats[0]),
        video_keys=list(video_keys[0]),
        dropped=sorted(set().union(*dropped)),
        fps=fps,
        before=before,
        after=after,
        offsets=offsets_arr,
        views=views,
        runs=runs,
        selected_at={(int(k), int(i)): m for m, (k, i) in enumerate(zip(src_of, local))},
    )


def describe_plan(plan: ExportPlan) -> dict[str, Any]:
    """The counts the provenance records for a plan."""
    n = len(plan.selection)
    return {
        "selected": n,
        "context": plan.n_frames - n,
        "frames": plan.n_frames,
        "episodes": len(plan.runs),
        "by_reason": plan.selection.counts(),
    }
