"""Shareable anchor buffers: a replay manifest written as a LeRobot v3 dataset, pushed, and loaded back.

A :class:`~lerobot_anchors.samplers.manifest.BufferManifest` is a list of global frame indices into the
source dataset(s). That is cheap but only useful next to the exact same source data. Exporting turns it
into a self-contained LeRobot dataset, written with LeRobot's own writer (``LeRobotDataset.create`` /
``add_frame`` / ``save_episode`` / ``finalize``), so it can be pushed with LeRobot's own ``push_to_hub``,
browsed with LeRobot's tools and trained on like any other dataset.

Layout of an exported buffer (see ``docs/buffers.md``):

* Runs of selected frames that are consecutive in the *same source dataset and episode* become one
  exported episode. A run never spans two source episodes.
* **Context frames.** A policy trains on delta-timestamp windows (diffusion: observations ``[-0.1, 0]``,
  actions ``[-0.1 .. 1.4]`` at 10 fps, i.e. 1 frame before and 14 after). Each selected frame is exported
  together with the ``before`` / ``after`` neighbours of its source episode that such a window reads,
  clipped to the source episode. Those neighbours are flagged ``anchors.selected = False``. Because a
  window is clipped to the source episode exactly where the exported run is, loading the export with the
  same ``delta_timestamps`` gives every selected frame *the same* window and the same ``*_is_pad`` mask as
  the source. With less context than the window needs, LeRobot pads at the run's edge (repeats the edge
  frame) and flags those steps in ``<key>_is_pad``; values are still equal wherever ``_is_pad`` is False.
* Per-frame provenance features, all shape ``(1,)``: ``anchors.source_index`` (int64, the ``index``
  column of the source frame), ``anchors.source_dataset`` (int64, position in the provenance's source
  list), ``anchors.source_episode`` / ``anchors.source_frame`` (int64), ``anchors.order`` (int64, position
  in the manifest, -1 for context frames), ``anchors.reason`` (int64, table :data:`REASON_CODES`,
  ``-1`` = context), ``anchors.score`` (float32) with ``anchors.has_score`` (bool) and
  ``anchors.selected`` (bool). Scores are not stored as NaN: LeRobot's per-episode stats would turn into
  NaN (and ``stats.json`` into non-standard JSON), so a missing score is stored as ``0.0`` with
  ``anchors.has_score = False``, and :func:`load_buffer` gives NaN back.
* ``meta/anchors_provenance.json``: sources, policy checkpoint, miner settings, sampler, seed, task index,
  budget, plugin version, creation time, reason table, context, the full manifest. LeRobot ignores unknown
  files in ``meta/`` and ``push_to_hub`` uploads the whole folder, so it travels with the data. The same
  facts are rendered into ``README.md`` (LeRobot's dataset card, tags ``lerobot-anchors``,
  ``memory-anchors``).
* ``meta/stats.json`` holds the *buffer's* statistics; train with the source dataset's statistics (the
  continual trainer does), not these.
* Video features of the source are decoded and stored as ``image`` features (lossless PNG of the decoded
  frame), so the export needs no video encoder and reads back the same pixels. Depth maps and LeRobot's
  language columns are not exported (listed under ``dropped_features``).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

logger = logging.getLogger(__name__)

PROVENANCE_FILE = "meta/anchors_provenance.json"
PROVENANCE_FORMAT = "lerobot-anchors/buffer"
PROVENANCE_VERSION = 1
CARD_TAGS: tuple[str, ...] = ("lerobot-anchors", "memory-anchors")

# Reason codes of ``anchors.reason``. ``context`` marks frames exported only for the delta windows.
REASON_CODES: dict[str, int] = {"anchor": 0, "random": 1, "episode": 2, "gss": 3, "context": -1}
REASON_NAMES: dict[int, str] = {v: k for k, v in REASON_CODES.items()}
SELECTABLE_REASONS: frozenset[str] = frozenset({"anchor", "random", "episode", "gss"})

ANCHOR_FEATURES: dict[str, dict[str, Any]] = {
    "anchors.source_index": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.source_dataset": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.source_episode": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.source_frame": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.order": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.reason": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.score": {"dtype": "float32", "shape": (1,), "names": None},
    "anchors.has_score": {"dtype": "bool", "shape": (1,), "names": None},
    "anchors.selected": {"dtype": "bool", "shape": (1,), "names": None},
}

# Columns LeRobot fills in itself; never copied from the source row.
_LEROBOT_DEFAULT_KEYS = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})


class BufferExportError(ValueError):
    """The buffer cannot be exported as asked; the message names the argument and the fix."""


class BufferPushError(RuntimeError):
    """``push_to_hub`` failed; the message names the repo, the endpoint and the HTTP error."""


# ---------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------


def _jsonable(obj: Any) -> Any:
    """JSON-safe copy (numpy scalars/arrays, paths, dataclasses with ``to_dict``); NaN/inf -> None."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "to_dict") and callable(obj.to_dict):
        return _jsonable(obj.to_dict())
    return obj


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


def _resolve_context(
    context_frames: int | tuple[int, int] | None,
    delta_timestamps: Mapping[str, Sequence[float]] | None,
    fps: int,
) -> tuple[int, int]:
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


def _column(ds: LeRobotDataset, key: str) -> np.ndarray:
    """One column of the loaded rows as numpy, without LeRobot's per-row torch transform."""
    # Arrow format applies any row selection of the HF dataset, unlike ``hf_dataset.data``.
    return np.asarray(ds.hf_dataset.with_format("arrow")[key].to_numpy(zero_copy_only=False))


def _source_info(k: int, ds: LeRobotDataset, offset: int) -> dict[str, Any]:
    info = ds.meta.info
    return {
        "position": k,
        "repo_id": ds.repo_id,
        "root": str(ds.root),
        "revision": getattr(ds, "revision", None),
        "codebase_version": getattr(info, "codebase_version", None),
        "fps": int(ds.fps),
        "total_frames": int(ds.meta.total_frames),
        "total_episodes": int(ds.meta.total_episodes),
        "loaded_episodes": None if ds.episodes is None else [int(e) for e in ds.episodes],
        "offset": int(offset),
    }


def _exportable_features(ds: LeRobotDataset) -> tuple[dict[str, dict], list[str], list[str]]:
    """Features of the export (videos -> images), the source video keys, and the dropped keys."""
    from lerobot.datasets.language import LANGUAGE_COLUMNS

    features: dict[str, dict] = {}
    video_keys: list[str] = []
    dropped: list[str] = []
    depth_keys = set(getattr(ds.meta, "depth_keys", []) or [])
    for key, ft in ds.meta.features.items():
        if key in _LEROBOT_DEFAULT_KEYS:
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


def _manifest_field(manifest: Any, name: str) -> Any:
    value = getattr(manifest, name, None)
    if value is None and isinstance(manifest, Mapping):
        value = manifest.get(name)
    return value


# ---------------------------------------------------------------------------------------------------
# planning: which source frames go where
# ---------------------------------------------------------------------------------------------------


@dataclass
class _Run:
    """One exported episode: source frames ``[start, stop)`` (``index`` values) of one source episode."""

    source: int
    episode: int
    start: int
    stop: int


@dataclass
class _SourceView:
    """Numpy views of one source's loaded rows, for O(1) lookups while planning."""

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


def _source_view(ds: LeRobotDataset) -> _SourceView:
    index = _column(ds, "index").astype(np.int64)
    if len(index) > 1 and np.any(np.diff(index) <= 0):
        raise BufferExportError(
            f"source '{ds.repo_id}' rows are not strictly sorted by 'index' (first break after row "
            f"{int(np.flatnonzero(np.diff(index) <= 0)[0])}); this is not a LeRobot v3 dataset layout."
        )
    view = _SourceView(
        index=index,
        episode=_column(ds, "episode_index").astype(np.int64),
        frame=_column(ds, "frame_index").astype(np.int64),
        task_index=_column(ds, "task_index").astype(np.int64),
    )
    eps = ds.meta.episodes
    for ep, lo, hi in zip(eps["episode_index"], eps["dataset_from_index"], eps["dataset_to_index"]):
        view.ep_from[int(ep)] = int(lo)
        view.ep_to[int(ep)] = int(hi)
    return view


def _plan_runs(
    locs: list[tuple[int, int, int]], views: list[_SourceView], before: int, after: int
) -> list[_Run]:
    """Merge each selected frame's context window into maximal runs per (source, episode)."""
    windows: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for k, ep, idx in locs:
        lo = max(views[k].ep_from[ep], idx - before)
        hi = min(views[k].ep_to[ep], idx + after + 1)
        windows.setdefault((k, ep), []).append((lo, hi))
    runs: list[_Run] = []
    for (k, ep), spans in sorted(windows.items()):
        spans.sort()
        cur_lo, cur_hi = spans[0]
        for lo, hi in spans[1:]:
            if lo <= cur_hi:  # overlapping or adjacent: one contiguous piece of the source episode
                cur_hi = max(cur_hi, hi)
            else:
                runs.append(_Run(k, ep, cur_lo, cur_hi))
                cur_lo, cur_hi = lo, hi
        runs.append(_Run(k, ep, cur_lo, cur_hi))
    return runs


# ---------------------------------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------------------------------


def _to_frame_value(value: Any, ft: dict) -> Any:
    """A raw (python-format) source cell as what ``add_frame`` validates against ``ft``."""
    if ft["dtype"] == "image":
        return value  # PIL image (or ndarray from a decoded video)
    arr = np.asarray(value, dtype=np.dtype(ft["dtype"]))
    return arr.reshape(tuple(ft["shape"]))


def _video_frames_uint8(item: Mapping[str, Any], video_keys: list[str]) -> dict[str, np.ndarray]:
    """Decoded video frames (float CHW in [0, 1]) as uint8 HWC, i.e. the decoded pixels exactly."""
    out = {}
    for key in video_keys:
        chw = item[key].detach().cpu().numpy()
        out[key] = np.clip(np.rint(chw * 255.0), 0, 255).astype(np.uint8).transpose(1, 2, 0)
    return out


def export_buffer(
    sources: Sequence[LeRobotDataset] | LeRobotDataset,
    indices: Sequence[int] | np.ndarray | None = None,
    *,
    reasons: Sequence[str] | np.ndarray | None = None,
    scores: Sequence[float] | np.ndarray | None = None,
    repo_id: str,
    root: str | os.PathLike[str],
    provenance: Mapping[str, Any] | None = None,
    manifest: Any = None,
    context_frames: int | tuple[int, int] | None = None,
    delta_timestamps: Mapping[str, Sequence[float]] | None = None,
    offsets: Sequence[int] | None = None,
    license: str | None = "apache-2.0",
    video_backend: str = "pyav",
    progress: bool = False,
) -> LeRobotDataset:
    """Write the selected frames (plus their window context) as a new LeRobot v3 dataset at ``root``.

    Args:
        sources: the source dataset(s), loaded as the trainer loaded them.
        indices: global frame indices (manifest order is kept in ``anchors.order``). With several sources,
            global index ``g`` is frame ``g - offsets[k]`` (its ``index`` column) of source ``k``.
            Defaults to ``manifest.indices``.
        reasons: ``"anchor" | "random" | "episode"`` per index (default ``manifest.reasons``).
        scores: miner score per index, NaN when none (default ``manifest.scores`` or all NaN).
        repo_id: the dataset's repo id (``<user>/<name>``), also the default push target.
        root: output folder; must not exist yet (LeRobot's writer refuses to overwrite).
        provenance: caller facts to record (policy checkpoint, miner settings, run dir, ...).
        manifest: optional :class:`~lerobot_anchors.samplers.BufferManifest` (duck-typed: ``indices``,
            ``reasons``, ``scores``, ``sampler``, ``seed``, ``task_index``, ``budget``...), recorded in the
            provenance so :meth:`LoadedBuffer.to_manifest` can rebuild it.
        context_frames: frames kept around each selected frame: an int for both sides or
            ``(before, after)``. ``None``: derived from ``delta_timestamps``, else no context.
        delta_timestamps: the policy's windows (``resolve_delta_timestamps``), used for ``context_frames``.
        offsets: start of each source in the global index space; default cumulative ``total_frames``.
        license: license of the dataset card.
        video_backend: backend used to decode source videos and to reopen the export.
        progress: show a tqdm bar over exported episodes.

    Returns:
        The exported dataset, reopened read-only from ``root``.

    Raises:
        BufferExportError: bad arguments (named in the message), incompatible sources, frames missing.
    """
    from lerobot.datasets import LeRobotDataset
    from tqdm.auto import tqdm

    import lerobot_anchors

    # ---- arguments -------------------------------------------------------------------------------
    if not isinstance(sources, list | tuple):
        sources = [sources]
    sources = list(sources)
    if not sources:
        raise BufferExportError("sources is empty; pass the source LeRobotDataset(s) the indices refer to.")
    if indices is None:
        if manifest is None:
            raise BufferExportError("indices is missing; pass indices= (global frame indices) or manifest=.")
        indices = _manifest_field(manifest, "indices")
    if reasons is None:
        reasons = _manifest_field(manifest, "reasons") if manifest is not None else None
        if reasons is None:
            raise BufferExportError("reasons is missing; pass one of 'anchor'/'random'/'episode' per index.")
    if scores is None and manifest is not None:
        scores = _manifest_field(manifest, "scores")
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
        raise BufferExportError(f"reasons has unknown values {bad}; allowed: {sorted(SELECTABLE_REASONS)}.")
    uniq, counts_per = np.unique(idx, return_counts=True)
    if len(uniq) != n:
        dup = uniq[counts_per > 1]
        raise BufferExportError(f"indices has duplicates {dup[:5].tolist()}; a buffer holds each frame once.")
    if not isinstance(repo_id, str) or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise BufferExportError(f"repo_id={repo_id!r} must look like '<user_or_org>/<name>'.")
    root = Path(root)
    if root.exists():
        raise BufferExportError(
            f"root={str(root)!r} already exists; LeRobot writes a dataset into a new folder. "
            "Pick a new root or delete the old export."
        )

    feats_per_source, video_keys_per_source, dropped_per_source = zip(
        *(_exportable_features(ds) for ds in sources), strict=True
    )
    _check_compatible(sources, list(feats_per_source))
    features = dict(feats_per_source[0])
    video_keys = list(video_keys_per_source[0])
    dropped = sorted(set().union(*dropped_per_source))
    if dropped:
        logger.warning("Buffer export drops features it cannot copy: %s", dropped)
    fps = int(sources[0].fps)
    before, after = _resolve_context(context_frames, delta_timestamps, fps)

    sizes = [int(ds.meta.total_frames) for ds in sources]
    if offsets is None:
        offsets_arr = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    else:
        offsets_arr = np.asarray(offsets, dtype=np.int64).reshape(-1)
        if len(offsets_arr) != len(sources) or np.any(np.diff(offsets_arr) < 0) or offsets_arr[0] < 0:
            raise BufferExportError(
                f"offsets={list(offsets)} must give one non-decreasing start >= 0 per source ({len(sources)})."
            )
    ends = offsets_arr + np.asarray(sizes, dtype=np.int64)
    if idx.min() < 0 or idx.max() >= ends[-1]:
        raise BufferExportError(
            f"indices span [{int(idx.min())}, {int(idx.max())}] but the sources cover global frames "
            f"[0, {int(ends[-1])}); the indices do not belong to these source datasets."
        )
    src_of = np.searchsorted(ends, idx, side="right")
    local = idx - offsets_arr[src_of]

    # ---- plan ------------------------------------------------------------------------------------
    views = [_source_view(ds) for ds in sources]
    rows = np.empty(n, dtype=np.int64)
    for k, ds in enumerate(sources):
        sel = np.flatnonzero(src_of == k)
        if len(sel):
            rows[sel] = views[k].rows_of(local[sel], k, ds.repo_id)
    episodes = np.array([views[k].episode[r] for k, r in zip(src_of, rows)], dtype=np.int64)
    runs = _plan_runs(list(zip(src_of.tolist(), episodes.tolist(), local.tolist())), views, before, after)
    selected_at = {(int(k), int(i)): m for m, (k, i) in enumerate(zip(src_of, local))}

    # ---- write -----------------------------------------------------------------------------------
    all_features = {**features, **ANCHOR_FEATURES}
    root.parent.mkdir(parents=True, exist_ok=True)
    raw_sources = [ds.hf_dataset.with_format(None) for ds in sources]
    decoders: dict[int, LeRobotDataset] = {}
    task_names = [list(ds.meta.tasks.index) for ds in sources]
    out = LeRobotDataset.create(
        repo_id, fps=fps, features=all_features, root=root, use_videos=False, video_backend=video_backend
    )
    n_frames = 0
    try:
        for run in tqdm(runs, desc="export buffer", unit="episode", disable=not progress):
            k, view = run.source, views[run.source]
            lo_row, hi_row = view.rows_of(np.array([run.start, run.stop - 1]), k, sources[k].repo_id)
            batch = raw_sources[k][int(lo_row) : int(hi_row) + 1]
            for j in range(run.stop - run.start):
                row = int(lo_row) + j
                src_index = run.start + j
                frame = {
                    key: _to_frame_value(batch[key][j], ft) for key, ft in features.items() if key in batch
                }
                if video_keys:
                    if k not in decoders:
                        decoders[k] = LeRobotDataset(
                            sources[k].repo_id,
                            root=sources[k].root,
                            episodes=sources[k].episodes,
                            video_backend=video_backend,
                        )
                    frame.update(_video_frames_uint8(decoders[k][row], video_keys))
                m = selected_at.get((k, src_index))
                has_score = m is not None and math.isfinite(scores_arr[m])
                frame.update(
                    {
                        "anchors.source_index": np.array([src_index], dtype=np.int64),
                        "anchors.source_dataset": np.array([k], dtype=np.int64),
                        "anchors.source_episode": np.array([run.episode], dtype=np.int64),
                        "anchors.source_frame": np.array([view.frame[row]], dtype=np.int64),
                        "anchors.order": np.array([-1 if m is None else m], dtype=np.int64),
                        "anchors.reason": np.array(
                            [REASON_CODES["context" if m is None else str(reasons_arr[m])]], dtype=np.int64
                        ),
                        "anchors.score": np.array([scores_arr[m] if has_score else 0.0], dtype=np.float32),
                        "anchors.has_score": np.array([has_score], dtype=bool),
                        "anchors.selected": np.array([m is not None], dtype=bool),
                        "task": task_names[k][int(view.task_index[row])],
                    }
                )
                out.add_frame(frame)
                n_frames += 1
            out.save_episode()
        out.finalize()

        # ---- provenance + card -----------------------------------------------------------------------
        counts = {r: int(np.sum(reasons_arr == r)) for r in sorted(set(reasons_arr.tolist()))}
        prov: dict[str, Any] = {
            "format": PROVENANCE_FORMAT,
            "version": PROVENANCE_VERSION,
            "plugin_version": lerobot_anchors.__version__,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "repo_id": repo_id,
            "sources": [_source_info(k, ds, int(offsets_arr[k])) for k, ds in enumerate(sources)],
            "reason_codes": {str(v): k for k, v in REASON_CODES.items()},
            "counts": {
                "selected": n,
                "context": n_frames - n,
                "frames": n_frames,
                "episodes": len(runs),
                "by_reason": counts,
            },
            "context": {"before": before, "after": after, "delta_timestamps": delta_timestamps},
            "score_encoding": "anchors.score is float32; missing scores are 0.0 with anchors.has_score=False",
            "dropped_features": dropped,
        }
        if manifest is not None:
            for name in ("sampler", "seed", "task_index", "budget"):
                prov[name] = _manifest_field(manifest, name)
            to_dict = getattr(manifest, "to_dict", None)
            prov["manifest"] = to_dict() if callable(to_dict) else dict(manifest)
        for key, value in (provenance or {}).items():
            prov.setdefault(key, value)
        prov = _jsonable(prov)
        (root / PROVENANCE_FILE).write_text(json.dumps(prov, indent=2, allow_nan=False))
        card = _make_card(out, prov, repo_id=repo_id, license=license)
        (root / "README.md").write_text(str(card))
    except BaseException:
        # A half-written folder would later pass for a dataset (or block the retry): remove what we made.
        shutil.rmtree(root, ignore_errors=True)
        raise
    logger.info(
        "Exported %d selected frames (%d with context) in %d episodes to %s", n, n_frames, len(runs), root
    )
    return LeRobotDataset(repo_id, root=root, video_backend=video_backend)


# ---------------------------------------------------------------------------------------------------
# dataset card
# ---------------------------------------------------------------------------------------------------


def provenance_markdown(prov: Mapping[str, Any]) -> str:
    """The provenance as the card's description: a summary table, then the full JSON."""
    counts = prov.get("counts", {})
    lines = [
        "Replay buffer exported by [lerobot-anchors](https://pypi.org/project/lerobot-policy-anchors/) "
        f"{prov.get('plugin_version', '?')} (Memory Anchors / AnchorER experience replay).",
        "",
        "Selected frames have `anchors.selected = True`; the other frames are context for the policy's "
        "delta-timestamp windows. `anchors.source_dataset` / `anchors.source_index` point back to the "
        "source frame, `anchors.reason` uses the code table below.",
        "",
        "| field | value |",
        "|---|---|",
    ]
    summary = {
        "sampler": prov.get("sampler"),
        "seed": prov.get("seed"),
        "task_index": prov.get("task_index"),
        "budget": json.dumps(prov.get("budget")),
        "selected frames": counts.get("selected"),
        "context frames": counts.get("context"),
        "episodes": counts.get("episodes"),
        "by reason": json.dumps(counts.get("by_reason")),
        "reason codes": json.dumps(prov.get("reason_codes")),
        "sources": ", ".join(f"`{s.get('repo_id')}`" for s in prov.get("sources", [])),
        "policy checkpoint": json.dumps(prov.get("policy_checkpoint")),
        "created": prov.get("created"),
    }
    lines += [f"| {k} | {v} |" for k, v in summary.items()]
    light = {k: v for k, v in prov.items() if k != "manifest"}
    lines += ["", "Provenance (`meta/anchors_provenance.json`, without the manifest arrays):", ""]
    lines += ["```json", json.dumps(light, indent=2), "```"]
    return "\n".join(lines)


def _make_card(ds: LeRobotDataset, prov: Mapping[str, Any], *, repo_id: str, license: str | None):
    from lerobot.datasets.utils import create_lerobot_dataset_card

    return create_lerobot_dataset_card(
        tags=list(CARD_TAGS),
        dataset_info=ds.meta.info,
        license=license,
        repo_id=repo_id,
        dataset_description=provenance_markdown(prov),
    )


# ---------------------------------------------------------------------------------------------------
# load
# ---------------------------------------------------------------------------------------------------


@dataclass
class LoadedBuffer:
    """The selected frames of an exported buffer, in manifest order, plus its provenance."""

    root: Path
    repo_id: str
    source_index: np.ndarray  # (M,) int64: ``index`` of the frame in its source dataset
    source_dataset: np.ndarray  # (M,) int64: position in ``provenance["sources"]``
    source_episode: np.ndarray  # (M,) int64
    source_frame: np.ndarray  # (M,) int64
    reasons: np.ndarray  # (M,) str
    scores: np.ndarray  # (M,) float64, NaN when none
    rows: np.ndarray  # (M,) int64: row of each selected frame in the exported dataset
    provenance: dict[str, Any]

    def __len__(self) -> int:
        return int(len(self.source_index))

    @property
    def export_offsets(self) -> np.ndarray:
        """Start of each source in the global index space used when the buffer was exported."""
        return np.asarray([s["offset"] for s in self.provenance["sources"]], dtype=np.int64)

    @property
    def indices(self) -> np.ndarray:
        """The manifest's original global indices (export-time offsets)."""
        return self.global_indices(self.export_offsets)

    def global_indices(self, offsets: Sequence[int] | Mapping[int, int]) -> np.ndarray:
        """Global indices in a trainer's index space: ``offsets[source_dataset] + source_index``.

        ``offsets[k]`` is where source ``k`` of ``provenance["sources"]`` starts in the trainer's
        concatenation (cumulative sizes of the datasets before it).
        """
        n_src = int(self.source_dataset.max()) + 1 if len(self) else 0
        if isinstance(offsets, Mapping):
            missing = [k for k in range(n_src) if k not in offsets]
            table = np.zeros(n_src, dtype=np.int64)
            for k in range(n_src):
                table[k] = offsets.get(k, 0)
        else:
            table = np.asarray(offsets, dtype=np.int64).reshape(-1)
            missing = list(range(len(table), n_src))
        if missing:
            raise ValueError(
                f"offsets has no start for source dataset(s) {missing} of this buffer "
                f"({[s['repo_id'] for s in self.provenance['sources']]}); pass one offset per source."
            )
        return table[self.source_dataset] + self.source_index

    def to_manifest(self, offsets: Sequence[int] | None = None):
        """Rebuild the :class:`~lerobot_anchors.samplers.BufferManifest` recorded at export time.

        With ``offsets``, its indices are remapped into that global index space.
        """
        from lerobot_anchors.samplers import BufferManifest

        data = self.provenance.get("manifest")
        if data is None:
            raise ValueError(
                f"buffer {self.root} was exported without a manifest (manifest= of export_buffer), so it "
                "has no sampler/seed/budget to rebuild one from; use its arrays directly."
            )
        data = dict(data)
        if offsets is not None:
            data["indices"] = self.global_indices(offsets).tolist()
            data["reasons"] = self.reasons.tolist()
            data["scores"] = [None if not math.isfinite(s) else float(s) for s in self.scores]
        return BufferManifest.from_dict(data)


def _is_local_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def load_buffer(
    source: str | os.PathLike[str],
    *,
    root: str | os.PathLike[str] | None = None,
    revision: str | None = None,
    video_backend: str = "pyav",
) -> LoadedBuffer:
    """Open an exported buffer from a local dataset root or a hub repo id and read its selection.

    ``source`` is a folder holding ``meta/info.json`` (local export), or a hub repo id
    (``<user>/<name>``), downloaded with ``LeRobotDataset(source, root=root, revision=revision)`` (into
    ``root`` when given, else LeRobot's snapshot cache). ``root`` alone may also point at a local copy.
    """
    from huggingface_hub import constants
    from huggingface_hub.errors import HfHubHTTPError
    from lerobot.datasets import LeRobotDataset

    src_path = Path(source)
    if _is_local_dataset(src_path):
        ds_root, repo_id = src_path, None
    elif root is not None and _is_local_dataset(Path(root)):
        ds_root, repo_id = Path(root), str(source)
    elif (
        isinstance(source, str)
        and source.count("/") == 1
        and not src_path.is_absolute()
        and not src_path.exists()
    ):
        ds_root, repo_id = (Path(root) if root is not None else None), source
    else:
        raise FileNotFoundError(
            f"buffer source {str(source)!r} is neither a local dataset folder (no meta/info.json there) nor "
            "a hub repo id '<user>/<name>'; pass --continual.buffer.source=<export root or repo id>."
        )
    if repo_id is None:
        try:
            repo_id = json.loads((ds_root / PROVENANCE_FILE).read_text()).get("repo_id") or "local/buffer"
        except (OSError, ValueError):
            repo_id = f"local/{ds_root.name}"
    try:
        ds = LeRobotDataset(repo_id, root=ds_root, revision=revision, video_backend=video_backend)
    except HfHubHTTPError as exc:
        raise FileNotFoundError(
            f"could not download buffer '{repo_id}' (revision {revision or 'default'}) from {constants.ENDPOINT}: "
            f"{_http_error_text(exc)}. Check the repo id, HF_TOKEN for private repos, and HF_ENDPOINT."
        ) from exc
    prov_path = Path(ds.root) / PROVENANCE_FILE
    missing = [k for k in ANCHOR_FEATURES if k not in ds.meta.features]
    if not prov_path.is_file() or missing:
        raise ValueError(
            f"{source!s} is a LeRobot dataset but not a lerobot-anchors buffer (missing "
            f"{PROVENANCE_FILE if not prov_path.is_file() else missing}); export one with "
            "`lerobot-anchors-buffer --action=export`."
        )
    prov = json.loads(prov_path.read_text())
    if prov.get("version", PROVENANCE_VERSION) > PROVENANCE_VERSION:
        raise ValueError(
            f"buffer {source!s} has provenance version {prov['version']}, newer than this lerobot-anchors "
            f"({PROVENANCE_VERSION}); upgrade the package."
        )
    cols = {key: _column(ds, key) for key in ANCHOR_FEATURES}
    sel = np.flatnonzero(cols["anchors.selected"].astype(bool))
    sel = sel[np.argsort(cols["anchors.order"][sel], kind="stable")]
    codes = cols["anchors.reason"][sel].astype(np.int64)
    scores = cols["anchors.score"][sel].astype(np.float64)
    scores[~cols["anchors.has_score"][sel].astype(bool)] = np.nan
    return LoadedBuffer(
        root=Path(ds.root),
        repo_id=repo_id,
        source_index=cols["anchors.source_index"][sel].astype(np.int64),
        source_dataset=cols["anchors.source_dataset"][sel].astype(np.int64),
        source_episode=cols["anchors.source_episode"][sel].astype(np.int64),
        source_frame=cols["anchors.source_frame"][sel].astype(np.int64),
        reasons=np.array([REASON_NAMES.get(int(c), f"code{int(c)}") for c in codes], dtype=str),
        scores=scores,
        rows=sel.astype(np.int64),
        provenance=prov,
    )


# ---------------------------------------------------------------------------------------------------
# push
# ---------------------------------------------------------------------------------------------------


def _http_error_text(exc: BaseException) -> str:
    response = getattr(exc, "response", None)
    status = getattr(response, "status_code", None)
    server = getattr(exc, "server_message", None)
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    parts = [f"HTTP {status}" if status is not None else type(exc).__name__, first]
    if server and server not in first:
        parts.append(f"server said: {server}")
    return ": ".join(parts)


def push_buffer(
    root: str | os.PathLike[str],
    repo_id: str | None = None,
    *,
    private: bool | None = None,
    branch: str | None = None,
    tags: Sequence[str] = (),
    license: str | None = "apache-2.0",
    video_backend: str = "pyav",
) -> str:
    """Push an exported buffer with LeRobot's own ``LeRobotDataset.push_to_hub`` and return its URL.

    The card is regenerated with the provenance and the ``lerobot-anchors`` / ``memory-anchors`` tags. The
    hub endpoint is ``huggingface_hub``'s (``HF_ENDPOINT``). Nothing in ``root`` is modified, so a failed
    push can simply be retried.

    Raises:
        FileNotFoundError / ValueError: ``root`` is not an exported buffer, ``repo_id`` is malformed.
        BufferPushError: the hub refused or could not be reached (repo, endpoint and HTTP error named).
    """
    import httpx
    from huggingface_hub import constants
    from huggingface_hub.errors import HfHubHTTPError
    from lerobot.datasets import LeRobotDataset

    root = Path(root)
    if not _is_local_dataset(root) or not (root / PROVENANCE_FILE).is_file():
        raise FileNotFoundError(
            f"--root={str(root)!r} is not an exported anchors buffer (needs meta/info.json and "
            f"{PROVENANCE_FILE}); export one first with `lerobot-anchors-buffer --action=export`."
        )
    prov = json.loads((root / PROVENANCE_FILE).read_text())
    repo_id = repo_id or prov.get("repo_id")
    if not isinstance(repo_id, str) or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise ValueError(f"--repo_id={repo_id!r} must look like '<user_or_org>/<name>'.")
    ds = LeRobotDataset(repo_id, root=root, video_backend=video_backend)
    endpoint = constants.ENDPOINT
    try:
        ds.push_to_hub(
            branch=branch,
            tags=list(CARD_TAGS) + [t for t in tags if t not in CARD_TAGS],
            license=license,
            private=private,
            dataset_description=provenance_markdown(prov),
        )
    except HfHubHTTPError as exc:
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' at {endpoint} failed: {_http_error_text(exc)}. "
            f"The local export at {root} is unchanged; fix the cause (token/permissions: HF_TOKEN or "
            "`hf auth login`; repo name: --repo_id) and rerun the push."
        ) from exc
    except ValueError as exc:  # the hub's card validation (HTTP 400) and malformed answers
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' at {endpoint} failed: "
            f"{type(exc).__name__}: {exc}. The local export at {root} is unchanged."
        ) from exc
    except (httpx.HTTPError, OSError) as exc:
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' could not reach {endpoint}: "
            f"{type(exc).__name__}: {exc}. The local export at {root} is unchanged; check the network / "
            "HF_ENDPOINT and rerun the push."
        ) from exc
    url = f"{endpoint.rstrip('/')}/datasets/{repo_id}"
    url = f"{url}/tree/{branch}" if branch else url
    logger.info("Pushed buffer %s to %s", root, url)
    return url
