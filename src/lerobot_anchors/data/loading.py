"""The training data of a continual run: LeRobot datasets, the served windows, stats, augmentations.

:func:`build_training_data` is the dataset block of ``train.context.build_context``. It reads what
stock ``lerobot-train``'s dataset factory reads (``--dataset.*``, ``--num_workers``) and builds:

* ``lerobot_datasets``: one full ``LeRobotDataset`` per source, without augmentation (buffer export,
  finite checks, and the streamed path's items);
* ``data``: what batches are gathered from. ``--continual.in_memory=true`` (default): a
  :class:`~lerobot_anchors.data.windows.ConcatWindowDataset` over the episodes the run uses, camera
  frames decoded once (video through :mod:`lerobot_anchors.data.video_cache`, in ``--num_workers``
  processes), sized against ``--continual.in_memory_limit_gb`` *before* anything is decoded;
  ``false``: a ``ConcatDataset`` of the LeRobot datasets, read item by item (with
  :class:`BatchPrefetcher`, in ``--num_workers`` DataLoader workers);
* with ``buffer`` in frames mode (``--continual.buffer.source_mode``,
  :mod:`lerobot_anchors.data.buffer_source`), the exported buffer is one more source of ``data``, after
  the run's datasets (its rows are global indices ``buffer.offset + row``), with the run's windows, its
  items shaped like the run's; it adds nothing to ``stats`` (batches normalise with the run's);
* ``stats``: the (aggregated) dataset stats, camera stats replaced by ImageNet's with
  ``--dataset.use_imagenet_stats`` as in LeRobot's ``make_dataset``;
* ``image_transforms``: LeRobot's ``ImageTransforms`` from ``--dataset.image_transforms.*``, applied to
  the camera frames of *training* batches only (:func:`apply_image_transforms`, in LeRobot's order: per
  sample, per camera), never to mining encodes or held-out losses, which must be deterministic.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_anchors.errors import ContinualConfigError

logger = logging.getLogger(__name__)

LIMIT_FLAG = "--continual.in_memory_limit_gb"
DEFAULT_MEMORY_SHARE = 0.8  # of the available memory, when --continual.in_memory_limit_gb=0
VIDEO_CACHE_DIR = "video_cache"


@dataclasses.dataclass
class TrainingData:
    lerobot_datasets: list
    data: Any
    stats: dict
    image_transforms: Callable | None
    camera_keys: list[str]
    setup_s: float  # time to build ``data`` (decoding + caching camera frames on the in-memory path)
    buffer_dataset: Any = None  # frames mode: the exported buffer's LeRobotDataset (the last source of data)


# ── pieces ─────────────────────────────────────────────────────────────────────────────────────────


def make_image_transforms(cfg) -> Callable | None:
    """LeRobot's ``ImageTransforms`` for ``--dataset.image_transforms.*`` (``None`` when not enabled)."""
    tcfg = getattr(cfg.dataset, "image_transforms", None)
    if tcfg is None or not getattr(tcfg, "enable", False):
        return None
    from lerobot.transforms import ImageTransforms

    return ImageTransforms(tcfg)


def with_imagenet_stats(stats: dict, meta: Any) -> dict:
    """A copy of ``stats`` whose RGB camera entries are ImageNet's mean/std, as LeRobot's ``make_dataset``
    does for ``--dataset.use_imagenet_stats`` (depth cameras keep theirs)."""
    from lerobot.utils.constants import IMAGENET_STATS

    out = copy.deepcopy(stats)
    depth = set(getattr(meta, "depth_keys", []) or [])
    for key in meta.camera_keys:
        if key in depth:
            continue
        out.setdefault(key, {})
        for stats_type, value in IMAGENET_STATS.items():
            out[key][stats_type] = torch.tensor(value, dtype=torch.float32)
    return out


def apply_image_transforms(batch: dict, transforms: Callable | None, camera_keys: Sequence[str]) -> dict:
    """Apply ``transforms`` to each sample's camera frames in place, in LeRobot's order (sample by
    sample, cameras in ``meta.camera_keys`` order): with the same torch seed a batch equals
    ``default_collate`` of a ``LeRobotDataset(image_transforms=transforms)``'s items."""
    if transforms is None:
        return batch
    keys = [k for k in camera_keys if k in batch]
    if not keys:
        return batch
    n = len(batch[keys[0]])
    for key in keys:
        batch[key] = batch[key].clone()
    for i in range(n):
        for key in keys:
            batch[key][i] = transforms(batch[key][i])
    return batch


def used_episodes(source_pos: int, source: Any, frames: dict, everything: bool) -> np.ndarray:
    """Local episode ids of ``source`` the run reads (training and held-out frames of its tasks)."""
    meta = source.meta
    if everything:
        return np.arange(int(meta.total_episodes))
    ep_to = np.asarray(meta.episodes["dataset_to_index"], dtype=np.int64)
    parts = [
        np.concatenate([f.train_all, f.heldout]) - source.frame_offset
        for f in frames.values()
        if f.source == source_pos
    ]
    if not parts:
        return np.zeros(0, dtype=np.int64)
    local = np.concatenate(parts)
    return np.unique(np.searchsorted(ep_to, local, side="right"))


def memory_limit_bytes(cc) -> tuple[int, str]:
    """The in-memory budget in bytes and how to print it."""
    from lerobot_anchors.data.video_cache import available_memory_bytes

    if cc.in_memory_limit_gb and cc.in_memory_limit_gb > 0:
        return int(cc.in_memory_limit_gb * 1e9), f"{cc.in_memory_limit_gb:g}"
    avail = available_memory_bytes()
    return int(DEFAULT_MEMORY_SHARE * avail), f"0 (80 % of the {avail / 1e9:.1f} GB available)"


def check_in_memory_budget(
    cfg, sources: Sequence[Any], episodes: Sequence[np.ndarray], cache_dir: Path
) -> None:
    """Fail before decoding when the in-memory frames exceed ``--continual.in_memory_limit_gb`` (or, with
    ``--continual.video_cache=memmap``, when the cache files would not fit on the output disk)."""
    from lerobot_anchors.data.video_cache import check_budget, frames_of_episodes, video_cache_bytes
    from lerobot_anchors.data.windows import frames_in_memory_bytes

    cc = cfg.continual
    memmap = cc.video_cache == "memmap"
    needs, disk = {}, 0
    for s, eps in zip(sources, episodes):
        need = frames_in_memory_bytes(s.meta, eps)
        if memmap:
            video = video_cache_bytes(s.meta, frames_of_episodes(s.meta, eps))
            need -= video
            disk += video
        needs[s.repo_id] = need
    limit, text = memory_limit_bytes(cc)
    check_budget(needs, limit, flag=LIMIT_FLAG, limit_text=text)
    if disk:
        cache_dir.mkdir(parents=True, exist_ok=True)
        free = shutil.disk_usage(cache_dir).free
        if disk > free:
            raise ContinualConfigError(
                f"--continual.video_cache=memmap needs {disk / 1e9:.2f} GB under {cache_dir}, but only "
                f"{free / 1e9:.2f} GB are free; free disk space, use --continual.video_cache=memory, or "
                "--continual.in_memory=false."
            )


@dataclasses.dataclass
class _BudgetEntry:
    """A data source for :func:`check_in_memory_budget` that is not a run dataset (an exported buffer)."""

    meta: Any
    repo_id: str


# ── the dataset block of build_context ─────────────────────────────────────────────────────────────


def build_training_data(
    cfg,
    sources: Sequence[Any],
    frames: dict,
    *,
    out_dir: Path,
    progress: bool = True,
    buffer: Any = None,
) -> TrainingData:
    """Datasets, served data, stats and augmentations of a run (see the module docstring).

    ``frames`` are the run's :class:`~lerobot_anchors.train.sources.TaskFrames`: the in-memory path loads
    only their episodes (all episodes when ``--continual.buffer.source`` is mapped back to the source
    datasets, which may name frames of other tasks). ``buffer``: the run's
    :class:`~lerobot_anchors.data.buffer_source.BufferReplay`; in frames mode the export is served as an
    extra source (``None``: a buffer source, if any, is replayed by provenance).
    """
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_anchors.data.finite import check_finite

    cc = cfg.continual
    meta0 = sources[0].meta
    delta_ts = resolve_delta_timestamps(cfg.policy, meta0)
    backend = cfg.dataset.video_backend or "pyav"

    def _open(s, episodes=None):
        return LeRobotDataset(
            s.repo_id,
            root=s.root,
            episodes=episodes,
            delta_timestamps=delta_ts,
            revision=cfg.dataset.revision,
            video_backend=backend,
            tolerance_s=cfg.tolerance_s,
        )

    lerobot_datasets = [_open(s) for s in sources]
    for s, ds in zip(sources, lerobot_datasets):
        check_finite(ds, s.repo_id)  # before any weight is built: NaN data is refused with its place
    frames_mode = buffer is not None and buffer.frames
    buffer_ds = None
    if frames_mode:
        buffer_ds = LeRobotDataset(
            buffer.loaded.repo_id,
            root=buffer.loaded.root,
            delta_timestamps=delta_ts,
            video_backend=backend,
            tolerance_s=cfg.tolerance_s,
        )
        check_finite(buffer_ds, f"--continual.buffer.source={buffer.source}")

    t0 = time.perf_counter()
    if cc.in_memory:
        from lerobot_anchors.data.video_cache import decode_video_cache
        from lerobot_anchors.data.windows import ConcatWindowDataset, InMemoryWindowDataset

        everything = bool(cc.buffer.source) and not frames_mode
        episodes = [used_episodes(p, s, frames, everything) for p, s in enumerate(sources)]
        cache_root = Path(out_dir) / "continual" / VIDEO_CACHE_DIR
        budget_sources, budget_episodes = list(sources), list(episodes)
        if frames_mode:  # the export's frames are held in memory too (images: no video cache)
            budget_sources.append(_BudgetEntry(buffer_ds.meta, f"--continual.buffer.source={buffer.source}"))
            budget_episodes.append(np.arange(int(buffer_ds.meta.total_episodes)))
        check_in_memory_budget(cfg, budget_sources, budget_episodes, cache_root)
        windows = []
        for p, (s, ds, eps) in enumerate(zip(sources, lerobot_datasets, episodes)):
            full = len(eps) == int(s.meta.total_episodes)
            sub = ds if full else _open(s, [int(e) for e in eps])
            video = None
            if s.meta.video_keys:
                memmap = cache_root / f"{p:02d}" if cc.video_cache == "memmap" else None
                video = decode_video_cache(
                    sub, num_workers=cfg.num_workers, progress=progress, memmap_dir=memmap, backend=backend
                )
            windows.append(InMemoryWindowDataset(sub, progress=progress, video_frames=video))
        foreign = []
        if frames_mode:
            first = windows[0]
            key_order = list(first.get_batch(first.indices[:1]))
            windows.append(
                InMemoryWindowDataset(
                    buffer_ds,
                    progress=progress,
                    drop_columns=buffer.drop_keys,
                    like_video=buffer.like_video,
                    key_order=key_order,
                )
            )
            foreign = [len(windows) - 1]
        data = ConcatWindowDataset(windows, foreign=foreign)
        logger.info(
            "In-memory frames ready in %.1f s (%.1f MB).", time.perf_counter() - t0, data.nbytes / 1e6
        )
    else:
        parts = list(lerobot_datasets)
        if frames_mode:
            from lerobot_anchors.data.buffer_source import BufferItems

            key_order = list(lerobot_datasets[0][0])
            parts.append(
                BufferItems(buffer_ds, drop_keys=buffer.drop_keys, like_video=buffer.like_video, key_order=key_order)
            )
        data = torch.utils.data.ConcatDataset(parts)
    setup_s = time.perf_counter() - t0

    stats = meta0.stats
    if len(sources) > 1:
        from lerobot.datasets.compute_stats import aggregate_stats

        stats = aggregate_stats([s.meta.stats for s in sources])
    if cfg.dataset.use_imagenet_stats:
        stats = with_imagenet_stats(stats, meta0)
    return TrainingData(
        lerobot_datasets=lerobot_datasets,
        data=data,
        stats=stats,
        image_transforms=make_image_transforms(cfg),
        camera_keys=list(meta0.camera_keys),
        setup_s=setup_s,
        buffer_dataset=buffer_ds,
    )


# ── training batches ───────────────────────────────────────────────────────────────────────────────


class TrainIndices(list):
    """A training batch's global frame indices, as yielded by :class:`TrainBatches`.

    ``RunContext.batch_from_indices`` recognises it: training batches get the image augmentations and,
    when prefetched, come from the loader's queue. Any other index list (mining, held-out losses, a
    replay selection rebuilt per step) is fetched synchronously without augmentation.
    """

    prefetched: bool = False


class _Plan:
    """The index lists a loader reads, replaceable between tasks (one persistent DataLoader per run)."""

    def __init__(self) -> None:
        self.batches: list[list[int]] = []

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


class TrainCollate:
    """A training batch as the step loop has it: ``default_collate`` of LeRobot's items (or a batch the
    in-memory windows already gathered), then the training augmentations. Picklable: it runs in the
    loader's workers."""

    def __init__(self, transforms: Callable | None, camera_keys: Sequence[str]) -> None:
        self.transforms, self.camera_keys = transforms, list(camera_keys)

    def __call__(self, items: list[dict] | dict) -> dict:
        batch = items if isinstance(items, dict) else torch.utils.data.default_collate(items)
        return apply_image_transforms(batch, self.transforms, self.camera_keys)


class BatchPrefetcher:
    """Reads known future training batches of the streamed path in ``num_workers`` DataLoader workers.

    A task's batches are a pure function of (seed, task, step) (``ReplayBatchSampler``), so the loader is
    given the whole list up front (``batch_sampler=``, LeRobot's own dataset items, ``default_collate``)
    and keeps ``prefetch_factor`` batches per worker ready, like stock ``lerobot-train``'s loader. The
    workers persist across tasks; their RNG (augmentations) is seeded from the run seed and task, not
    drawn from the trainer's global RNG.
    """

    def __init__(self, dataset, cfg, transforms: Callable | None, camera_keys: Sequence[str]) -> None:
        self.plan = _Plan()
        self.dataset, self.cfg = dataset, cfg
        self.collate = TrainCollate(transforms, camera_keys)
        self.loader = None
        self._it = None
        self._pending: deque[list[int]] = deque()

    def _make_loader(self, seed: int):
        cfg = self.cfg
        kwargs = {}
        if cfg.num_workers > 0:
            kwargs = {
                "prefetch_factor": getattr(cfg, "prefetch_factor", None) or 2,
                "persistent_workers": bool(getattr(cfg, "persistent_workers", True)),
                "multiprocessing_context": getattr(cfg, "dataloader_multiprocessing_context", None),
            }
        return torch.utils.data.DataLoader(
            self.dataset,
            batch_sampler=self.plan,
            num_workers=cfg.num_workers,
            collate_fn=self.collate,
            generator=torch.Generator().manual_seed(seed),
            **kwargs,
        )

    def start(self, batches: Iterable[list[int]], seed: int) -> None:
        """Begin reading ``batches`` (the training index lists of this process, in order)."""
        self.close_iteration()
        self.plan.batches = [list(map(int, b)) for b in batches]
        self._pending = deque(self.plan.batches)
        if not self.plan.batches:
            return
        if self.loader is None:
            self.loader = self._make_loader(seed)
        else:
            self.loader.generator = torch.Generator().manual_seed(seed)
        self._it = iter(self.loader)

    def take(self, indices: Sequence[int]) -> dict | None:
        """The prefetched batch of ``indices`` if it is the next one, else ``None`` (fetch it yourself)."""
        if self._it is None or not self._pending or self._pending[0] != list(map(int, indices)):
            return None
        self._pending.popleft()
        batch = next(self._it)
        if not self._pending:
            self.close_iteration()
        return batch

    def close_iteration(self) -> None:
        self._it = None
        self._pending.clear()


class TrainBatches:
    """What ``RunContext.start_batches`` returns: iterates like the sampler, yielding :class:`TrainIndices`."""

    def __init__(self, sampler: Iterable[list[int]], batches: list[list[int]]) -> None:
        self._sampler, self._batches = sampler, batches

    def __len__(self) -> int:
        return len(self._batches)

    def __iter__(self):
        for b in self._batches:
            yield TrainIndices(b)

    def __getattr__(self, name: str):
        return getattr(self._sampler, name)
