"""Serve LeRobot delta-timestamp windows from in-memory tensors.

``LeRobotDataset.__getitem__`` with delta windows builds every frame's windows with its own queries of
the underlying dataset (measured at ~2.3 ms per frame on a 2-core CPU host: ~150 ms for a batch of 64,
more than a small diffusion training step), and a continual run may have no spare cores for DataLoader
workers to hide that behind. For datasets that fit in memory, :class:`InMemoryWindowDataset` loads every
column once into one contiguous torch tensor and builds whole batches with tensor indexing.

It returns exactly what LeRobot returns (verified frame by frame in ``tests/test_windows.py``), with
LeRobot 0.6.1's rule (``DatasetReader._get_query_indices``): for a frame with global index ``i`` in an
episode ``[from, to)`` and a delta ``d``, the value is the frame at ``clamp(i + d, from, to - 1)``
(the episode's first/last frame is repeated) and ``<key>_is_pad`` is ``i + d < from or i + d >= to``.

Differences from ``LeRobotDataset``:

* It is indexed by **global frame index** (the ``index`` column), also with an ``episodes=`` subset
  (``LeRobotDataset`` takes the row position there); only frames of loaded episodes are valid.
* ``len(ds)`` is the number of loaded frames; the valid indices are ``ds.indices``.
* Camera features, stored in the parquet (``dtype: image``) or as video (``dtype: video``, decoded with
  LeRobot's own decoder by :mod:`lerobot_anchors.data.video_cache`), are decoded once into uint8
  ``(N, C, H, W)``, i.e. ``N*H*W*C`` bytes (a 96x96 RGB camera costs 27 kB per frame, 0.55 GB for 20k
  frames) and returned as float32 in [0, 1] like LeRobot. The trainer sizes this against
  ``--continual.in_memory_limit_gb`` before decoding (:mod:`lerobot_anchors.data.loading`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .tasks import MultiDatasetIndex, check_same_features

logger = logging.getLogger(__name__)

IN_MEMORY_FIX = "--continual.in_memory=false"
_IMAGE_DECODE_CHUNK = 1024
_LANGUAGE_COLUMNS = ("language_persistent", "language_events")

Indices = Sequence[int] | np.ndarray | torch.Tensor
Batch = dict[str, torch.Tensor | list[str]]


# ── Memory estimates ───────────────────────────────────────────────────────────────────────────────


def _bytes_per_frame(features: Mapping[str, Mapping[str, Any]]) -> int:
    """Bytes one frame takes in memory, at the dtypes LeRobot returns (floats as float32, ints as int64)."""
    total = 0
    for ft in features.values():
        n = int(np.prod(ft.get("shape") or (1,)))
        dtype = str(ft["dtype"])
        if dtype in ("image", "video"):
            total += n  # uint8
        elif dtype.startswith("float"):
            total += 4 * n
        elif dtype.startswith(("int", "uint")):
            total += 8 * n
        elif dtype == "bool":
            total += n
        else:
            total += 8 * n
    return total


def frames_in_memory_bytes(meta: Any, episodes: Sequence[int] | None = None) -> int:
    """Estimate the memory :class:`InMemoryWindowDataset` holds for ``meta`` (a ``LeRobotDatasetMetadata``).

    Counts every feature column (images and videos as decoded uint8) for the selected ``episodes``
    (all if ``None``), plus the 8-byte global-index lookup table. Batches are built on top of this
    (image batches are float32, 4x their uint8 size) and loading briefly needs one extra copy of the
    largest column.
    """
    meta = getattr(meta, "meta", meta)
    if episodes is None:
        n_frames = int(meta.total_frames)
    else:
        lengths = np.asarray(meta.episodes["length"], dtype=np.int64)
        n_frames = int(lengths[np.asarray(list(episodes), dtype=np.int64)].sum())
    return n_frames * _bytes_per_frame(meta.features) + 8 * int(meta.total_frames)


def fits_in_memory(meta: Any, limit_bytes: int, episodes: Sequence[int] | None = None) -> bool:
    """Whether the in-memory path can serve ``meta``: the estimate (camera frames as uint8, video
    included) is under the limit."""
    meta = getattr(meta, "meta", meta)
    need = frames_in_memory_bytes(meta, episodes)
    if need > limit_bytes:
        logger.info("In-memory windows need ~%.2f GB, over the %.2f GB limit.", need / 1e9, limit_bytes / 1e9)
        return False
    return True


# ── Helpers ────────────────────────────────────────────────────────────────────────────────────────


def _dataset_delta_indices(dataset: Any) -> dict[str, list[int]] | None:
    """The dataset's own delta indices, as ``DatasetReader`` computes them from ``delta_timestamps``."""
    reader = getattr(dataset, "reader", None)
    if reader is not None and getattr(reader, "delta_indices", None) is not None:
        return {k: list(v) for k, v in reader.delta_indices.items()}
    delta_timestamps = getattr(dataset, "delta_timestamps", None)
    if delta_timestamps:
        from lerobot.datasets.feature_utils import get_delta_indices

        return get_delta_indices(delta_timestamps, dataset.fps)
    return None


def _as_index_tensor(indices: Indices) -> torch.Tensor:
    if isinstance(indices, torch.Tensor):
        t = indices.to(torch.int64).reshape(-1)
    else:
        arr = np.asarray(indices)
        if arr.dtype.kind not in "iu":
            if arr.size == 0:
                arr = arr.astype(np.int64)
            else:
                raise TypeError(f"Frame indices must be integers, got dtype {arr.dtype}.")
        t = torch.from_numpy(arr.astype(np.int64, copy=False).reshape(-1))
    return t


def _decode_images(hf_dataset: Any, key: str, progress: bool) -> torch.Tensor:
    """Decode an ``image`` column once into uint8 ``(N, C, H, W)``, as ``ToTensor`` would lay it out.

    The decoding goes through the HF ``datasets.Image`` feature, like LeRobot's reads, so the pixels are
    the same; only the ``/ 255`` is deferred to batch time to keep the stored copy 4x smaller.
    """
    hf_np = hf_dataset.with_format("numpy", columns=[key])
    n = len(hf_np)
    chunks = []
    starts = range(0, n, _IMAGE_DECODE_CHUNK)
    for start in tqdm(starts, desc=f"decode {key}", disable=not progress or n <= _IMAGE_DECODE_CHUNK):
        arr = np.asarray(hf_np[start : start + _IMAGE_DECODE_CHUNK][key])
        if arr.dtype != np.uint8:
            raise NotImplementedError(
                f"Image feature {key!r} decodes to {arr.dtype}, only uint8 images are supported in memory; "
                f"train with {IN_MEMORY_FIX}."
            )
        if arr.ndim == 3:  # grayscale (N, H, W)
            arr = arr[..., None]
        chunks.append(torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2))))
    return torch.cat(chunks) if chunks else torch.zeros(0, dtype=torch.uint8)


# ── Single dataset ─────────────────────────────────────────────────────────────────────────────────


class InMemoryWindowDataset(torch.utils.data.Dataset):
    """A ``LeRobotDataset``'s frames and delta windows, served from in-memory tensors by global index.

    Args:
        dataset: a finalized ``LeRobotDataset`` (optionally with ``episodes=``). Its metadata gives the
            episode bounds and task strings; its ``image_transforms`` (if any) are applied per sample.
        delta_indices: LeRobot's ``delta_indices`` (``{key: [frame offsets]}``); ``None`` uses the
            dataset's own (from its ``delta_timestamps``), ``{}`` disables windows.
        progress: show a progress bar while decoding image columns.
        video_frames: the decoded video features (``{key: uint8 (len(hf_dataset), C, H, W)}`` in
            ``hf_dataset`` row order, from :func:`~lerobot_anchors.data.video_cache.decode_video_cache`);
            ``None`` decodes them here with ``num_workers`` processes.
        num_workers: decoding processes when ``video_frames`` is not given.
        drop_columns: columns not loaded nor served (an exported buffer's ``anchors.*`` bookkeeping, so
            its batches have the keys of the run's own datasets).
        like_video: ``image`` columns served with LeRobot's *video* layout: a one-frame window squeezed
            to ``(C, H, W)`` (an exported buffer stores a run's video cameras as images).
        key_order: the item key order to follow (default: the dataset's own items'), e.g. the run's.

    ``ds[i]`` equals ``dataset[row of i]``; ``ds.get_batch(indices)`` equals ``default_collate`` of
    ``[ds[i] for i in indices]`` and is the fast path (no per-frame Python loop).
    """

    def __init__(
        self,
        dataset: Any,
        delta_indices: Mapping[str, Sequence[int]] | None = None,
        *,
        progress: bool = True,
        video_frames: Mapping[str, torch.Tensor] | None = None,
        num_workers: int = 0,
        drop_columns: Sequence[str] = (),
        like_video: Sequence[str] = (),
        key_order: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        meta = dataset.meta
        self.meta = meta
        self.repo_id: str = getattr(dataset, "repo_id", "?")
        if getattr(meta, "depth_keys", None):
            raise NotImplementedError(
                f"Dataset {self.repo_id!r} has depth features {meta.depth_keys}, which in-memory windows do "
                f"not convert like LeRobot. Train with {IN_MEMORY_FIX}."
            )
        if delta_indices is None:
            delta_indices = _dataset_delta_indices(dataset) or {}
        self.delta_indices: dict[str, list[int]] = {k: [int(d) for d in v] for k, v in delta_indices.items()}
        self.image_transforms: Callable | None = getattr(dataset, "image_transforms", None)
        self.video_keys: list[str] = list(meta.video_keys)
        self.image_keys: list[str] = list(meta.image_keys) + self.video_keys
        self.like_video: list[str] = [k for k in like_video if k in self.image_keys]
        dropped = set(drop_columns)

        hf = dataset.hf_dataset
        if self.video_keys and video_frames is None:
            from .video_cache import decode_video_cache

            video_frames = decode_video_cache(dataset, num_workers=num_workers, progress=progress)
        # LeRobot 0.6 puts the video frames first in an item, 0.7 after the pad masks: follow the item.
        self._key_order: list[str] | None = list(dataset[0]) if self.video_keys else None
        if key_order is not None:
            self._key_order = list(key_order)
        for key in self.video_keys:
            if key not in (video_frames or {}) or len(video_frames[key]) != len(hf):
                raise ValueError(
                    f"video_frames must hold {len(hf)} decoded frames of {key!r} for dataset {self.repo_id!r}."
                )
        columns = self.video_keys + [c for c in hf.column_names if c not in dropped]  # video frames first
        lang = [c for c in columns if c in _LANGUAGE_COLUMNS]
        if lang:
            raise NotImplementedError(
                f"Dataset {self.repo_id!r} has language columns {lang}; train with {IN_MEMORY_FIX}."
            )
        for key in self.delta_indices:
            if key not in columns:
                raise KeyError(
                    f"delta_indices key {key!r} is not a column of dataset {self.repo_id!r}; "
                    f"columns: {columns}."
                )
        if len(hf) == 0:
            raise ValueError(f"Dataset {self.repo_id!r} has no frames loaded.")

        # One LeRobot row fixes the dtype and per-frame shape of every column (e.g. float64 features come
        # back as float32 and (1,) features as 0-d tensors): the stored tensors follow it exactly.
        reference = hf[0]
        self._columns: dict[str, torch.Tensor] = {}
        non_image = [c for c in hf.column_names if c not in self.image_keys and c not in dropped]
        numpy_view = hf.with_format("numpy", columns=non_image)[:] if non_image else {}
        for key in columns:
            if key in self.video_keys:
                self._columns[key] = torch.as_tensor(video_frames[key])
                continue
            ref = reference[key]
            if key in self.image_keys:
                col = _decode_images(hf, key, progress)
                expected = tuple(ref.shape)
            else:
                arr = np.asarray(numpy_view[key])
                if not isinstance(ref, torch.Tensor):
                    raise NotImplementedError(
                        f"Column {key!r} of dataset {self.repo_id!r} is not a tensor in LeRobot items "
                        f"({type(ref).__name__}); train with {IN_MEMORY_FIX}."
                    )
                col = torch.from_numpy(np.ascontiguousarray(arr)).to(ref.dtype).reshape(len(hf), *ref.shape)
                expected = tuple(ref.shape)
            if tuple(col.shape[1:]) != expected:
                raise ValueError(
                    f"Column {key!r} of dataset {self.repo_id!r} has per-frame shape {tuple(col.shape[1:])} in "
                    f"memory but {expected} in LeRobot items."
                )
            self._columns[key] = col.contiguous()
        del numpy_view

        for required in ("index", "episode_index", "task_index"):
            if required not in self._columns:
                raise ValueError(f"Dataset {self.repo_id!r} has no {required!r} column.")
        global_index = self._columns["index"]
        self.indices: np.ndarray = global_index.numpy().copy()
        n_global = int(meta.total_frames)
        if int(global_index.max()) >= n_global or int(global_index.min()) < 0:
            raise ValueError(
                f"Dataset {self.repo_id!r}: `index` column outside [0, meta.total_frames={n_global})."
            )
        self._row_of_global = torch.full((n_global,), -1, dtype=torch.int64)
        self._row_of_global[global_index] = torch.arange(len(global_index), dtype=torch.int64)

        # Episode bounds by episode position in meta.episodes, as DatasetReader looks them up.
        self._ep_from = torch.as_tensor(np.asarray(meta.episodes["dataset_from_index"], dtype=np.int64))
        self._ep_to = torch.as_tensor(np.asarray(meta.episodes["dataset_to_index"], dtype=np.int64))
        self.tasks: list[str] = [str(name) for name in meta.tasks.index]
        self._task_array = np.asarray(self.tasks, dtype=object)

        self._delta_tensors = {
            k: torch.as_tensor(v, dtype=torch.int64) for k, v in self.delta_indices.items()
        }
        # Keys sharing one delta list share their clamped rows and pad mask.
        self._delta_groups: dict[tuple[int, ...], list[str]] = {}
        for key, deltas in self.delta_indices.items():
            self._delta_groups.setdefault(tuple(deltas), []).append(key)
        logger.info(
            "In-memory windows for %s: %d frames, %.1f MB.",
            self.repo_id,
            len(self.indices),
            self.nbytes / 1e6,
        )

    # ── sizes ──

    @property
    def nbytes(self) -> int:
        """Bytes held by the column tensors and the index table."""
        return (
            sum(t.numel() * t.element_size() for t in self._columns.values())
            + self._row_of_global.numel() * 8
        )

    @property
    def num_frames(self) -> int:
        return len(self.indices)

    def __len__(self) -> int:
        """Number of loaded frames. The valid indices are ``self.indices`` (global), not ``range(len)``."""
        return len(self.indices)

    # ── access ──

    def _rows(self, g: torch.Tensor) -> torch.Tensor:
        n_global = self._row_of_global.numel()
        bad = (g < 0) | (g >= n_global)
        rows = self._row_of_global[g.clamp(0, max(n_global - 1, 0))]
        bad |= rows < 0
        if bool(bad.any()):
            first = int(g[bad][0])
            subset = (
                ""
                if len(self.indices) == n_global
                else f" (an episodes= subset of {len(self.indices)} frames)"
            )
            raise IndexError(
                f"Frame index {first} is not a loaded frame of dataset {self.repo_id!r}{subset}; valid "
                f"indices are the global `index` values in .indices, within [0, {n_global})."
            )
        return rows

    def get_batch(self, indices: Indices) -> Batch:
        """Build the collated batch for global frame ``indices`` with tensor indexing.

        Same keys (in LeRobot's order), dtypes, shapes and values as ``default_collate`` over
        ``LeRobotDataset`` items; ``task`` is a list of strings.
        """
        g = _as_index_tensor(indices)
        rows = self._rows(g)
        batch: dict[str, Any] = {}
        window_rows: dict[str, torch.Tensor] = {}
        pads: dict[str, torch.Tensor] = {}
        if self._delta_groups:
            ep = self._columns["episode_index"][rows]
            start = self._ep_from[ep].unsqueeze(1)
            end = self._ep_to[ep].unsqueeze(1)
            for keys in self._delta_groups.values():
                q = g.unsqueeze(1) + self._delta_tensors[keys[0]].unsqueeze(0)
                pad = (q < start) | (q >= end)
                q_rows = self._row_of_global[torch.minimum(torch.maximum(q, start), end - 1)]
                for i, key in enumerate(keys):
                    window_rows[key] = q_rows
                    pads[key] = pad if i == 0 else pad.clone()  # LeRobot gives each key its own mask
        for key, col in self._columns.items():
            value = col[window_rows.get(key, rows)]
            if (key in self.video_keys or key in self.like_video) and len(self.delta_indices.get(key, ())) == 1:
                value = value.squeeze(1)  # LeRobot squeezes a one-frame video window to (C, H, W)
            if key in self.image_keys:
                value = value.to(torch.float32).div_(255.0)
                if self.image_transforms is not None:
                    value = torch.stack([self.image_transforms(v) for v in value]) if len(value) else value
            batch[key] = value
        for key in self.delta_indices:
            batch[f"{key}_is_pad"] = pads[key]
        batch["task"] = self._task_array[self._columns["task_index"][rows].numpy()].tolist()
        if self._key_order is not None:
            batch = {k: batch[k] for k in self._key_order if k in batch} | batch
        return batch

    def __getitem__(self, idx: int) -> dict[str, Any]:
        """One frame by global index, exactly as ``LeRobotDataset.__getitem__`` returns it."""
        if isinstance(idx, torch.Tensor):
            idx = int(idx.item())
        if not isinstance(idx, (int, np.integer)) or isinstance(idx, bool):
            raise TypeError(
                f"Index a frame with an int global index, got {type(idx).__name__}; use get_batch."
            )
        batch = self.get_batch([int(idx)])
        return {k: (v[0] if k == "task" else v[0].clone()) for k, v in batch.items()}

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        """Per-sample dicts for a DataLoader batch (any ``batch_sampler``), built by one vectorised call.

        ``DataLoader`` calls this instead of ``__getitem__`` per index and then its ``collate_fn``
        (``default_collate`` re-stacks them). :func:`make_batch_loader` skips that re-stacking.
        """
        return unbatch(self.get_batch(indices))


def unbatch(batch: Batch) -> list[dict[str, Any]]:
    """Split a collated batch into per-sample dicts (views of the batch tensors)."""
    n = len(batch["task"])
    per_key = {k: (v if k == "task" else v.unbind(0)) for k, v in batch.items()}
    return [{k: per_key[k][i] for k in per_key} for i in range(n)]


# ── Several datasets ───────────────────────────────────────────────────────────────────────────────


class ConcatWindowDataset(torch.utils.data.Dataset):
    """Several datasets served as one, indexed by concatenated global index (:class:`MultiDatasetIndex`).

    Dataset ``p``'s frame ``i`` has global index ``offsets[p] + i`` with offsets from the datasets'
    ``total_frames``. Items are those of the underlying :class:`InMemoryWindowDataset` with three
    changes so that batches mixing datasets stay consistent: ``index`` is the concatenated global index,
    ``task_index`` indexes the merged task list ``self.tasks`` (first dataset's tasks first, then new
    strings in order), and ``dataset_index`` (int64, as in ``MultiLeRobotDataset``) is added.

    Args:
        datasets: ``LeRobotDataset`` or :class:`InMemoryWindowDataset` objects, in concatenation order.
            All must share features and fps (:func:`check_same_features`) and delta indices.
        delta_indices: passed to every :class:`InMemoryWindowDataset` built here.
        foreign: positions of datasets exempt from :func:`check_same_features` because their features
            were checked against the first dataset's batches another way (an exported buffer replayed by
            its own frames: ``image`` where the run has ``video``, no ``anchors.*`` columns served;
            :mod:`lerobot_anchors.data.buffer_source`). Their batches must have the same keys.
    """

    def __init__(
        self,
        datasets: Sequence[Any],
        delta_indices: Mapping[str, Sequence[int]] | None = None,
        *,
        progress: bool = True,
        foreign: Sequence[int] = (),
    ) -> None:
        super().__init__()
        if not datasets:
            raise ValueError("ConcatWindowDataset needs at least one dataset (argument `datasets`).")
        self.datasets: list[InMemoryWindowDataset] = [
            d
            if isinstance(d, InMemoryWindowDataset)
            else InMemoryWindowDataset(d, delta_indices, progress=progress)
            for d in datasets
        ]
        names = [f"{i}:{d.repo_id}" for i, d in enumerate(self.datasets)]
        self.foreign: frozenset[int] = frozenset(int(p) for p in foreign)
        if 0 in self.foreign:
            raise ValueError("ConcatWindowDataset: the first dataset is the reference and cannot be foreign.")
        check_same_features({n: d.meta for i, (n, d) in enumerate(zip(names, self.datasets)) if i not in self.foreign})
        for n, d in zip(names[1:], self.datasets[1:]):
            if d.delta_indices != self.datasets[0].delta_indices:
                raise ValueError(
                    f"Dataset {n} has delta_indices {d.delta_indices}, dataset {names[0]} has "
                    f"{self.datasets[0].delta_indices}; all datasets must use the same windows."
                )
        self.index = MultiDatasetIndex.from_metas([d.meta for d in self.datasets])
        self.tasks: list[str] = list(dict.fromkeys(t for d in self.datasets for t in d.tasks))
        pos_of_task = {t: i for i, t in enumerate(self.tasks)}
        self._task_maps = [
            torch.as_tensor([pos_of_task[t] for t in d.tasks], dtype=torch.int64) for d in self.datasets
        ]
        self.indices: np.ndarray = np.concatenate(
            [d.indices + self.index.offsets[p] for p, d in enumerate(self.datasets)]
        )
        self.delta_indices = self.datasets[0].delta_indices

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def nbytes(self) -> int:
        return sum(d.nbytes for d in self.datasets)

    def get_batch(self, indices: Indices) -> Batch:
        """Collated batch for concatenated global ``indices`` (any mix of datasets, order kept)."""
        g = _as_index_tensor(indices).numpy()
        pos, local = self.index.to_local(g)
        pos, local = np.atleast_1d(pos), np.atleast_1d(local)
        order = np.argsort(pos, kind="stable")
        parts: list[Batch] = []
        for p in np.unique(pos):
            sel = order[pos[order] == p]
            part = self.datasets[int(p)].get_batch(local[sel])
            part["index"] = part["index"] + int(self.index.offsets[int(p)])
            part["task_index"] = self._task_maps[int(p)][part["task_index"]]
            part["dataset_index"] = torch.full((len(sel),), int(p), dtype=torch.int64)
            parts.append(part)
        if len(parts) == 1:
            return parts[0]
        inverse = torch.as_tensor(np.argsort(order, kind="stable"))
        out: dict[str, Any] = {}
        for key in parts[0]:
            if key == "task":
                merged = [t for part in parts for t in part["task"]]
                out[key] = [merged[i] for i in inverse.tolist()]
            else:
                out[key] = torch.cat([part[key] for part in parts])[inverse]
        return out

    def __getitem__(self, idx: int) -> dict[str, Any]:
        batch = self.get_batch([int(idx)])
        return {k: (v[0] if k == "task" else v[0].clone()) for k, v in batch.items()}

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        return unbatch(self.get_batch(indices))


# ── DataLoader glue ────────────────────────────────────────────────────────────────────────────────


class _BatchView(torch.utils.data.Dataset):
    """Adapter whose ``__getitem__`` takes a whole list of indices (for ``batch_size=None`` loaders)."""

    def __init__(self, dataset: InMemoryWindowDataset | ConcatWindowDataset) -> None:
        self.dataset = dataset

    def __getitem__(self, indices: Indices) -> Batch:
        return self.dataset.get_batch(indices)


def _identity(batch: Batch) -> Batch:
    return batch


def make_batch_loader(
    dataset: InMemoryWindowDataset | ConcatWindowDataset,
    batch_sampler: Iterable[Sequence[int]],
    *,
    pin_memory: bool = False,
    collate_fn: Callable[[Batch], Batch] | None = None,
    generator: torch.Generator | None = None,
) -> torch.utils.data.DataLoader:
    """A ``DataLoader`` that yields ``dataset.get_batch(b)`` for each index list ``b`` of ``batch_sampler``.

    The sampler is passed as ``sampler`` with ``batch_size=None`` so the loader hands each whole list to
    :meth:`get_batch` and does no per-sample collation; batches equal ``default_collate`` of the items.
    No workers: batches cost well under a millisecond, far less than worker IPC would. ``collate_fn`` runs
    on each gathered batch (e.g. the training augmentations); ``generator`` is the loader's own RNG, so
    iterating it does not draw from the global torch RNG.
    """
    return torch.utils.data.DataLoader(
        _BatchView(dataset),
        sampler=batch_sampler,
        batch_size=None,
        collate_fn=collate_fn or _identity,
        num_workers=0,
        pin_memory=pin_memory,
        generator=generator,
    )
