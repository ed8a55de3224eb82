"""Replaying an exported buffer without its source data (``--continual.buffer.source_mode``).

An exported buffer (:mod:`lerobot_anchors.data.export`) is a LeRobot dataset holding every selected frame
plus the context frames of its delta-timestamp windows, with video cameras decoded to ``image`` features.
So a run can replay it by **its own frames**: the export is opened with the run's ``delta_timestamps``
and appended as one more data source after the run's datasets, and its selected rows become global
indices ``offset + row`` of that source (``offset`` = the run's total frame count). The other way,
**provenance**, maps the frames back to the run's own source datasets (it needs them).

This module decides the mode (:func:`resolve_mode`), checks up front that the export can stand in for the
run's frames (:func:`check_features`, then :func:`check_batches_match` on real batches once the data is
built), serves the export's items like the run's on the streamed path (:class:`BufferItems`) and records
the decision for resume (:func:`write_record`, ``<output_dir>/continual/buffer_source.json``).

Foreign frames in a manifest: ``indices`` are ``offset + row``, ``episode_ids`` are ``episode_offset +``
the export's own episode index (the run's total episode count first, the same convention as a further
source dataset), ``task_ids`` are ``-1`` (not a task of this run's training order).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lerobot_anchors.errors import ContinualConfigError

if TYPE_CHECKING:
    from lerobot_anchors.data.tasks import GlobalFrames

logger = logging.getLogger(__name__)

FLAG = "--continual.buffer.source"
MODE_FLAG = "--continual.buffer.source_mode"
SOURCE_FILE = "buffer_source.json"  # under <output_dir>/continual/
FOREIGN_TASK_ID = -1  # task_ids of replayed foreign frames: not a task of this run's training order
_DEFAULT_KEYS = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})


@dataclasses.dataclass
class BufferReplay:
    """How a run replays ``--continual.buffer.source``: the loaded export and the mode it runs in."""

    source: str  # the flag's value
    requested: str  # --continual.buffer.source_mode
    mode: str  # "frames" or "provenance"
    reason: str  # why (auto's decision), for the log and the run file
    loaded: Any  # data.export.LoadedBuffer
    like_video: list[str] = dataclasses.field(default_factory=list)  # run video keys the export has as images
    drop_keys: list[str] = dataclasses.field(default_factory=list)  # export columns the run's items lack
    offset: int = 0  # frames: global index of the export's row 0
    episode_offset: int = 0  # frames: global episode id of the export's episode 0

    @property
    def frames(self) -> bool:
        return self.mode == "frames"

    @property
    def sampler(self) -> str:
        """The manifest's ``sampler`` field: ``source-frames:<src>`` or ``source:<src>``."""
        return f"{'source-frames' if self.frames else 'source'}:{self.source}"

    def global_indices(self) -> np.ndarray:
        """frames mode: the selected frames' global indices in the run's data (manifest order)."""
        return self.offset + np.asarray(self.loaded.rows, dtype=np.int64)

    def global_episodes(self) -> np.ndarray:
        eps = self.loaded.rows_episode
        if eps is None:
            eps = np.zeros(len(self.loaded), dtype=np.int64)
        return self.episode_offset + np.asarray(eps, dtype=np.int64)

    def fingerprint(self) -> str:
        """What identifies the export's selection: its repo id, rows, source indices and reasons."""
        h = hashlib.sha256(str(self.loaded.repo_id).encode())
        for arr in (self.loaded.rows, self.loaded.source_index, self.loaded.source_dataset):
            h.update(np.asarray(arr, dtype=np.int64).tobytes())
        h.update("\0".join(np.asarray(self.loaded.reasons, dtype=str).tolist()).encode())
        return "sha256:" + h.hexdigest()


# ── which mode ─────────────────────────────────────────────────────────────────────────────────────


def provenance_mismatch(loaded: Any, sources: Sequence[Any]) -> str | None:
    """Why the export's source datasets are *not* this run's (``None`` when every one of them is).

    A source matches when a run dataset has its repo id, the same frame count and (where both are known)
    the same content hash (:func:`~lerobot_anchors.data.export.source_content_hash`).
    """
    from lerobot_anchors.data.export import source_content_hash

    named = loaded.provenance.get("sources") or []
    if not named:
        return "the export names no source dataset"
    by_repo = {s.repo_id: s for s in sources}
    for src in named:
        repo = src.get("repo_id")
        run = by_repo.get(repo)
        if run is None:
            return f"it was exported from '{repo}', which this run does not train on"
        total = src.get("total_frames")
        if total is not None and int(total) != int(run.meta.total_frames):
            return f"'{repo}' has {run.meta.total_frames} frames here but {total} in the export"
        want = src.get("content_hash")
        root = getattr(run.meta, "root", None) or run.root
        have = source_content_hash(root) if want else None
        if want and have and want != have:
            return f"'{repo}' here has content hash {have[:19]}..., the export's source {want[:19]}..."
    return None


def resolve_mode(requested: str, loaded: Any, sources: Sequence[Any]) -> tuple[str, str]:
    """(mode, reason): ``frames`` / ``provenance`` as requested, or ``auto``'s choice and why."""
    if requested not in ("auto", "frames", "provenance"):
        raise ContinualConfigError(
            f"{MODE_FLAG}={requested!r} is not a known value; allowed: auto, frames, provenance."
        )
    if requested != "auto":
        return requested, f"{MODE_FLAG}={requested}"
    why = provenance_mismatch(loaded, sources)
    if why is None:
        return "provenance", "auto: every source dataset of the export is one of this run's"
    return "frames", f"auto: {why}"


# ── compatibility ──────────────────────────────────────────────────────────────────────────────────


def _shape(ft: Mapping[str, Any]) -> tuple[int, ...]:
    return tuple(int(d) for d in (ft.get("shape") or ()))


def check_features(
    run_features: Mapping[str, Mapping[str, Any]],
    buffer_features: Mapping[str, Mapping[str, Any]],
    *,
    run_fps: int,
    buffer_fps: int,
    source: str,
) -> tuple[list[str], list[str]]:
    """Refuse an export whose features cannot stand in for the run's; returns (like_video, drop_keys).

    Every run feature must be in the export with the same shape and dtype, except that a run ``video``
    camera is an ``image`` in the export (exports decode videos); fps must agree (windows are in frames).
    ``like_video``: those cameras (served with LeRobot's video layout); ``drop_keys``: export columns the
    run's items do not have (``anchors.*`` bookkeeping), not served.
    """
    if int(run_fps) != int(buffer_fps):
        raise ContinualConfigError(
            f"{FLAG}={source} is recorded at {buffer_fps} fps, this run's dataset at {run_fps} fps: the "
            "policy's delta-timestamp windows would cover other frames. Use a buffer exported from data "
            "at the run's fps."
        )
    like_video = []
    for key, ft in run_features.items():
        if key in _DEFAULT_KEYS:
            continue
        other = buffer_features.get(key)
        if other is None:
            raise ContinualConfigError(
                f"{FLAG}={source} has no feature '{key}', which this run's dataset has (the policy may read "
                f"it); the export's features: {sorted(k for k in buffer_features if not k.startswith('anchors.'))}. "
                "Use a buffer exported from a dataset with the same features."
            )
        a, b = str(ft.get("dtype")), str(other.get("dtype"))
        if a == "video" and b == "image":
            like_video.append(key)
        elif a != b:
            raise ContinualConfigError(
                f"{FLAG}={source}: feature '{key}' is {b} in the export but {a} in this run's dataset; "
                "use a buffer exported from a dataset with the same features."
            )
        if _shape(ft) != _shape(other):
            raise ContinualConfigError(
                f"{FLAG}={source}: feature '{key}' has shape {list(_shape(other))} in the export but "
                f"{list(_shape(ft))} in this run's dataset; use a buffer exported from a dataset with the "
                "same features."
            )
    drop = [k for k in buffer_features if k not in run_features]
    return like_video, drop


def check_batches_match(run_batch: Mapping[str, Any], buffer_batch: Mapping[str, Any], source: str) -> None:
    """The export's batches must look exactly like the run's own (keys, dtypes, per-frame shapes and, for
    float camera frames, the [0, 1] value range): checked on one real batch of each, before training."""
    extra = sorted(set(buffer_batch) - set(run_batch))
    missing = sorted(set(run_batch) - set(buffer_batch))
    if extra or missing:
        key = (missing or extra)[0]
        raise ContinualConfigError(
            f"{FLAG}={source}: its replayed batches {'lack' if missing else 'add'} key '{key}' "
            f"(missing {missing}, extra {extra}) compared with this run's own batches; use a buffer exported "
            "from a dataset with the same features and policy windows."
        )
    for key, value in run_batch.items():
        other = buffer_batch[key]
        if not isinstance(value, torch.Tensor):
            continue
        if not isinstance(other, torch.Tensor) or other.dtype != value.dtype or other.shape[1:] != value.shape[1:]:
            got = (getattr(other, "dtype", type(other).__name__), tuple(getattr(other, "shape", ())[1:]))
            raise ContinualConfigError(
                f"{FLAG}={source}: key '{key}' of its replayed frames is {got[0]} {list(got[1])}, this run's "
                f"own frames give {value.dtype} {list(value.shape[1:])}; use a buffer exported from a dataset "
                "with the same features and policy windows."
            )
        if value.is_floating_point() and value.ndim >= 4 and other.numel():  # camera frames
            lo, hi = float(other.min()), float(other.max())
            run_hi = float(value.max()) if value.numel() else 1.0
            if lo < 0.0 or hi > max(1.0, run_hi):
                raise ContinualConfigError(
                    f"{FLAG}={source}: camera '{key}' of its replayed frames spans [{lo:.3g}, {hi:.3g}], this "
                    "run's frames [0, 1]; re-export the buffer with this plugin (its images must be the "
                    "decoded uint8 pixels)."
                )


# ── serving ────────────────────────────────────────────────────────────────────────────────────────


class BufferItems(torch.utils.data.Dataset):
    """The export's ``LeRobotDataset`` items shaped like the run's (the streamed path's extra source).

    Drops ``drop_keys`` (``anchors.*``), squeezes a one-frame window of the ``like_video`` cameras to
    ``(C, H, W)`` as LeRobot does for video, and follows the run's item key order. Picklable, so it works
    in DataLoader workers.
    """

    def __init__(
        self, dataset: Any, *, drop_keys: Sequence[str], like_video: Sequence[str], key_order: Sequence[str]
    ) -> None:
        self.dataset = dataset
        self.drop_keys = frozenset(drop_keys)
        self.like_video = list(like_video)
        self.key_order = list(key_order)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, idx: int) -> dict:
        item = {k: v for k, v in self.dataset[int(idx)].items() if k not in self.drop_keys}
        for key in self.like_video:
            value = item.get(key)
            if isinstance(value, torch.Tensor) and value.ndim == 4 and value.shape[0] == 1:
                item[key] = value.squeeze(0)
        return {k: item[k] for k in self.key_order if k in item} | item


# ── the run file ───────────────────────────────────────────────────────────────────────────────────


def keep_resumed_mode(cdir: Path, replay: BufferReplay) -> None:
    """A resumed run keeps the mode it started with (``<cdir>/buffer_source.json``): its manifests on disk
    are in that mode's index space. A buffer whose selection changed since is refused.

    The file's presence is what marks a resume (LeRobot refuses a fresh run in an existing output dir; a
    resume of a run killed before its first checkpoint is validated as a fresh one, so ``cfg.resume`` is
    not the test).
    """
    path = Path(cdir) / SOURCE_FILE
    if not path.is_file():
        return
    stored = json.loads(path.read_text())
    if stored.get("fingerprint") != replay.fingerprint():
        raise ContinualConfigError(
            f"--resume: {FLAG}={replay.source} is not the buffer this run started with (its frames or "
            f"reasons differ from {path}); resume with the original export, or start a new run."
        )
    if stored.get("mode") == replay.mode:
        return
    if replay.requested != "auto":
        raise ContinualConfigError(
            f"--resume: this run replayed {FLAG} in {stored.get('mode')} mode ({path}), "
            f"{MODE_FLAG}={replay.requested} now; resume with the original mode."
        )
    logger.info("resume: keeping %s mode for %s (%s)", stored.get("mode"), FLAG, path)
    replay.mode, replay.reason = str(stored["mode"]), f"resume: the mode the run started with ({path})"


def write_record(cdir: Path, replay: BufferReplay) -> Path:
    """``<cdir>/buffer_source.json``: which mode the run replays its buffer source in, and why."""
    from lerobot_anchors.utils import atomic_write_json

    return atomic_write_json(
        Path(cdir) / SOURCE_FILE,
        {
            "source": replay.source,
            "requested_mode": replay.requested,
            "mode": replay.mode,
            "reason": replay.reason,
            "sampler": replay.sampler,
            "buffer_repo_id": replay.loaded.repo_id,
            "selected_frames": len(replay.loaded),
            "replayed_from_task": 0 if replay.frames else 1,
            "offset": int(replay.offset) if replay.frames else None,
            "episode_offset": int(replay.episode_offset) if replay.frames else None,
            "task_ids": FOREIGN_TASK_ID if replay.frames else "the run's own",
            "fingerprint": replay.fingerprint(),
        },
    )


def plan_replay(
    cfg, sources: Sequence[Any], loaded: Any, *, cdir: Path, frames: GlobalFrames
) -> BufferReplay:
    """Resolve the mode (a resumed run keeps its own) and, in frames mode, check the export's metadata
    against the run's and refuse flags a frames-mode run cannot honour. Cheap: metadata only, before any
    frame is read."""
    cc = cfg.continual
    requested = getattr(cc.buffer, "source_mode", "auto")
    mode, reason = resolve_mode(requested, loaded, sources)
    replay = BufferReplay(str(cc.buffer.source), requested, mode, reason, loaded)
    keep_resumed_mode(cdir, replay)
    if not replay.frames:
        return replay
    meta0 = sources[0].meta
    if loaded.features is None:
        raise ContinualConfigError(f"{FLAG}={cc.buffer.source}: its metadata could not be read; re-export it.")
    replay.like_video, replay.drop_keys = check_features(
        meta0.features, loaded.features, run_fps=int(meta0.fps), buffer_fps=int(loaded.fps), source=replay.source
    )
    if cc.buffer.push_to_hub:
        raise ContinualConfigError(
            f"--continual.buffer.push_to_hub=true with {FLAG}={cc.buffer.source} in frames mode: every task "
            "replays that same exported buffer, which is already a LeRobot dataset; push it once with "
            "`lerobot-anchors-buffer --action=push --root=<export> --repo_id=<user>/<name>` and drop "
            "--continual.buffer.push_to_hub."
        )
    if getattr(cc.miner, "independent_concentration", False):
        raise ContinualConfigError(
            f"--continual.miner.independent_concentration=true has no effect with {FLAG} in frames mode: the "
            "replayed frames are not this run's past, so there is no anchor concentration to measure; drop it."
        )
    # the buffer's own frames and episodes are numbered after the sources' (GlobalFrames' one convention)
    replay.offset = frames.total_frames
    replay.episode_offset = frames.total_episodes
    return replay
