"""Decode a video dataset's camera frames once, into a uint8 ``(N, C, H, W)`` cache.

``LeRobotDataset.__getitem__`` decodes every camera frame of every window on every access (seek to the
previous keyframe, decode forward): on a CPU a small diffusion step would spend most of its time waiting
for frames. The in-memory windows (:mod:`lerobot_anchors.data.windows`) instead decode each frame of the
loaded episodes once, here, and then gather windows from the cache with tensor indexing.

Exactness: the cache is filled with LeRobot's own decoder (``lerobot.datasets.video_utils
.decode_video_frames``, pyav backend) at the frames' own timestamps shifted by the episode's
``videos/<key>/from_timestamp``, exactly the timestamps ``LeRobotDataset`` queries for a window (a
window's frames are rows of the same episode, clamped to its bounds). The nearest decoded frame is the
same frame, so the cached uint8 pixels are bit-identical to LeRobot's (``tests/test_video.py`` checks
it frame by frame); LeRobot's float32 frames are ``uint8 / 255``, which the windows compute the same way.

Decoding runs per (episode chunk, camera) job, in a process pool of ``num_workers`` processes (none
when 0), with a tqdm bar. The cache lives in memory, or with ``memmap_dir`` in one ``.npy`` file per
camera there (the trainer puts it under the run's output dir), read back through the page cache.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

logger = logging.getLogger(__name__)

# Frames decoded per job: long episodes are split so a pool stays busy (each job seeks to the keyframe
# before its first frame, so splitting does not change what is decoded).
CHUNK_FRAMES = 256


@dataclass(frozen=True)
class _Job:
    key: str
    video_path: str
    timestamps: list[float]
    rows: np.ndarray  # hf_dataset rows the decoded frames fill, in order
    tolerance_s: float
    backend: str


def camera_frame_shape(meta: Any, key: str) -> tuple[int, int, int]:
    """``(C, H, W)`` of video feature ``key`` (LeRobot stores the shape as HWC with names)."""
    ft = meta.features[key]
    shape = tuple(int(s) for s in ft["shape"])
    names = list(ft.get("names") or [])
    if names[:3] == ["channels", "height", "width"]:
        return shape[0], shape[1], shape[2]
    return shape[2], shape[0], shape[1]  # ["height", "width", "channels"], LeRobot's default


def video_cache_bytes(meta: Any, n_frames: int) -> int:
    """Bytes the uint8 cache of every video feature of ``meta`` takes for ``n_frames`` frames."""
    return int(n_frames) * sum(int(np.prod(camera_frame_shape(meta, k))) for k in meta.video_keys)


def available_memory_bytes() -> int:
    """Memory the OS reports as available now (the miner's reading, :mod:`lerobot_anchors.anchors.memory`),
    or the physical memory if the OS reports none."""
    from lerobot_anchors.anchors.memory import available_memory_bytes as reported

    avail = reported()
    return avail if avail is not None else int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def _decode_job(job: _Job) -> tuple[str, np.ndarray, np.ndarray]:
    """Decode one job's frames with LeRobot's decoder: uint8 ``(n, C, H, W)``."""
    from lerobot.datasets.video_utils import decode_video_frames

    frames = decode_video_frames(
        job.video_path, job.timestamps, job.tolerance_s, job.backend, return_uint8=True
    )
    return job.key, job.rows, np.ascontiguousarray(frames.numpy())


def _jobs(dataset: Any, backend: str, chunk: int) -> list[_Job]:
    """One job per (episode chunk, camera) over the rows of ``dataset.hf_dataset``."""
    meta = dataset.meta
    cols = dataset.hf_dataset.with_format("numpy", columns=["episode_index", "timestamp"])[:]
    ep_of_row = np.asarray(cols["episode_index"], dtype=np.int64)
    ts_of_row = np.asarray(cols["timestamp"], dtype=np.float64)
    tolerance_s = float(getattr(dataset, "tolerance_s", None) or 1e-4)
    jobs: list[_Job] = []
    episodes, first = np.unique(ep_of_row, return_index=True)
    for e in episodes[np.argsort(first)]:
        rows = np.flatnonzero(ep_of_row == e)
        ep = meta.episodes[int(e)]
        for key in meta.video_keys:
            path = str(Path(dataset.root) / meta.get_video_file_path(int(e), key))
            from_ts = float(ep[f"videos/{key}/from_timestamp"])
            for lo in range(0, len(rows), chunk):
                part = rows[lo : lo + chunk]
                # float32 timestamps as LeRobot reads them (torch.stack(...).tolist()), then shifted.
                ts = torch.as_tensor(ts_of_row[part], dtype=torch.float32).tolist()
                jobs.append(_Job(key, path, [from_ts + t for t in ts], part, tolerance_s, backend))
    return jobs


def decode_video_cache(
    dataset: Any,
    *,
    num_workers: int = 0,
    progress: bool = True,
    memmap_dir: Path | str | None = None,
    backend: str = "pyav",
    chunk_frames: int = CHUNK_FRAMES,
) -> dict[str, torch.Tensor]:
    """Every camera frame of the rows of ``dataset.hf_dataset`` (a ``LeRobotDataset``, maybe with
    ``episodes=``), decoded once: ``{video key: uint8 tensor (len(hf_dataset), C, H, W)}`` in row order.

    ``num_workers`` > 0 decodes in that many processes (fork on Linux: no re-import); ``memmap_dir`` puts
    each camera's array in ``<memmap_dir>/<key>.npy`` instead of memory (overwritten if present).
    """
    meta = dataset.meta
    n_rows = len(dataset.hf_dataset)
    if not meta.video_keys:
        return {}
    out: dict[str, np.ndarray] = {}
    for key in meta.video_keys:
        shape = (n_rows, *camera_frame_shape(meta, key))
        if memmap_dir is not None:
            Path(memmap_dir).mkdir(parents=True, exist_ok=True)
            out[key] = np.lib.format.open_memmap(Path(memmap_dir) / f"{key}.npy", "w+", np.uint8, shape)
        else:
            out[key] = np.empty(shape, dtype=np.uint8)
    jobs = _jobs(dataset, backend, chunk_frames)
    bar = tqdm(
        total=n_rows * len(meta.video_keys),
        desc=f"decode {getattr(dataset, 'repo_id', '')}",
        unit="frame",
        disable=not progress,
        leave=False,
    )

    def _store(key: str, rows: np.ndarray, frames: np.ndarray) -> None:
        if frames.shape[1:] != out[key].shape[1:]:
            raise ValueError(
                f"Video {key!r} of {getattr(dataset, 'repo_id', '?')!r} decodes to frames of shape "
                f"{frames.shape[1:]}, but its feature says {out[key].shape[1:]} (C, H, W)."
            )
        out[key][rows] = frames
        bar.update(len(rows))

    try:
        if num_workers <= 0 or len(jobs) <= 1:
            for job in jobs:
                _store(*_decode_job(job))
        else:
            method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            with ProcessPoolExecutor(
                max_workers=min(num_workers, len(jobs)), mp_context=multiprocessing.get_context(method)
            ) as pool:
                for fut in as_completed([pool.submit(_decode_job, job) for job in jobs]):
                    _store(*fut.result())
    finally:
        bar.close()
    for arr in out.values():
        if isinstance(arr, np.memmap):
            arr.flush()
    return {k: torch.from_numpy(v) for k, v in out.items()}


def check_budget(needs: Mapping[str, int], limit_bytes: int, *, flag: str, limit_text: str) -> None:
    """Raise :class:`~lerobot_anchors.errors.ContinualConfigError` when the in-memory data of ``needs``
    (``{dataset: bytes}``) exceeds ``limit_bytes``, naming ``flag`` and the fallbacks."""
    from lerobot_anchors.errors import ContinualConfigError

    total = sum(needs.values())
    if total <= limit_bytes:
        return
    parts = ", ".join(f"{name}: {b / 1e9:.2f} GB" for name, b in needs.items())
    raise ContinualConfigError(
        f"The in-memory frames (camera frames decoded to uint8) need {total / 1e9:.2f} GB ({parts}), over "
        f"the memory budget {flag}={limit_text} ({limit_bytes / 1e9:.2f} GB). Raise {flag}, keep the video "
        "cache on disk with --continual.video_cache=memmap, or stream frames from LeRobot's loader with "
        "--continual.in_memory=false (slower; use --num_workers)."
    )


def frames_of_episodes(meta: Any, episodes: Sequence[int] | None) -> int:
    """Number of frames of ``episodes`` (all when ``None``) of ``meta``."""
    if episodes is None:
        return int(meta.total_frames)
    lengths = np.asarray(meta.episodes["length"], dtype=np.int64)
    return int(lengths[np.asarray(list(episodes), dtype=np.int64)].sum())
