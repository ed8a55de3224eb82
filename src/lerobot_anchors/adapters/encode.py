"""Batch a LeRobot-style dataset through an adapter: latents (Steps 1/3) and disagreement (Step 2).

Determinism: each frame's noise comes from its own generator seeded from ``(generator_seed, dataset
index)``. A frame's disagreement therefore does not depend on the batch size, on which frames share its
batch, or on how the work is split across ranks, so sharded results gather into exactly the unsharded
array (up to float round-off of batched matmuls).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset, default_collate
from tqdm.auto import tqdm

from .base import PolicyAdapter, check_level

logger = logging.getLogger(__name__)

IMAGE_PREFIX = "observation.images"


def frame_generators(indices: Sequence[int] | np.ndarray, seed: int) -> list[torch.Generator]:
    """One CPU ``torch.Generator`` per frame, seeded from ``np.random.SeedSequence([seed, index])``.

    Why per frame (not per batch): it makes the noise of frame ``i`` a function of ``(seed, i)`` only, so
    re-batching or sharding cannot change a frame's disagreement.
    """
    gens = []
    for idx in np.asarray(indices, dtype=np.int64):
        state = np.random.SeedSequence([int(seed), int(idx)]).generate_state(1, dtype=np.uint64)[0]
        gens.append(torch.Generator(device="cpu").manual_seed(int(state)))
    return gens


def uint8_images_to_float(batch: dict) -> dict:
    """Mirror ``lerobot_train``: uint8 camera tensors become float in [0, 1] before the preprocessor."""
    for key, value in batch.items():
        if key.startswith(IMAGE_PREFIX) and isinstance(value, torch.Tensor) and value.dtype == torch.uint8:
            batch[key] = value.to(dtype=torch.float32) / 255.0
    return batch


def _check_indices(indices: Any) -> np.ndarray:
    """1-D int64 copy of ``indices``. Range checks are left to the dataset: what is valid differs (row
    positions for ``LeRobotDataset``, global ``index`` values for the in-memory window dataset)."""
    arr = np.asarray(indices)
    if arr.ndim != 1:
        raise ValueError(f"`indices` must be a 1-D sequence of dataset indices, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"`indices` must hold integers (keys passed to dataset[i]), got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


def _iter_batches(dataset: Any, todo: np.ndarray, batch_size: int, num_workers: int) -> Iterator[dict]:
    """Collated raw batches of ``dataset[i]`` for ``i`` in ``todo``, in order.

    Datasets with a vectorised ``get_batch(indices)`` (the in-memory window dataset, whose contract is
    ``get_batch(ix) == default_collate([ds[i] for i in ix])``) use it; others go through a DataLoader.
    """
    get_batch = getattr(dataset, "get_batch", None)
    if num_workers == 0 and callable(get_batch):
        for start in range(0, todo.size, batch_size):
            yield get_batch(todo[start : start + batch_size])
        return
    loader = DataLoader(
        Subset(dataset, todo.tolist()),
        batch_size=batch_size,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=default_collate,
    )
    yield from loader


def encode_frames(
    adapter: PolicyAdapter,
    dataset: Any,
    indices: Sequence[int] | np.ndarray,
    *,
    preprocessor: Callable[[dict], dict] | None,
    batch_size: int = 256,
    progress: bool = False,
    level: float | None = None,
    generator_seed: int = 0,
    shard: tuple[int, int] | None = None,
    num_workers: int = 0,
    disagreement_steps: int | None = None,
) -> dict[str, np.ndarray]:
    """Encode ``dataset[i]`` for ``i`` in ``indices`` (and score action disagreement when ``level`` is set).

    Args:
        adapter: from :func:`lerobot_anchors.adapters.make_adapter`.
        dataset: any map-style dataset whose items are LeRobot frames with the policy's delta-timestamp
            windows (``LeRobotDataset``, the in-memory window dataset, ...). ``indices`` are passed to
            ``dataset[i]`` (or ``dataset.get_batch``) unchanged: row positions for a ``LeRobotDataset``,
            global frame indices for the in-memory window dataset.
        indices: frames to encode, in output order.
        preprocessor: the policy's pre-processing pipeline from ``make_pre_post_processors`` (normalises,
            moves to device); ``None`` only if items are already preprocessed.
        batch_size: frames per forward pass.
        progress: show a tqdm bar.
        level: noise level for :meth:`PolicyAdapter.action_disagreement` (paper: 0.2); None skips it.
        generator_seed: seed of the per-frame noise (see the module docstring).
        shard: ``(rank, world_size)``: process only ``indices[rank::world_size]``. The returned
            ``positions`` say where each row goes in the full output, e.g.
            ``full[out["positions"]] = out["latents"]`` after gathering.
        num_workers: DataLoader workers for item loading (0 = in-process).
        disagreement_steps: compare only this many chunk steps from the current frame's action
            (``--continual.miner.disagreement_steps``; :meth:`AdapterBase.disagreement_window`); None or 0:
            the whole chunk. Only passed on to the adapter when set, so adapters without the keyword work
            as before.

    Returns:
        ``{"latents": (n, D) float32, "positions": (n,) int64 into indices, "indices": (n,) int64}`` plus
        ``"disagreement": (n,) float32`` when ``level`` is given; ``n = len(indices)`` without ``shard``.
    """
    if batch_size < 1:
        raise ValueError(f"`batch_size` must be >= 1, got {batch_size}")
    if level is not None:
        level = check_level(level)
    if int(generator_seed) < 0:
        raise ValueError(f"`generator_seed` must be a non-negative int, got {generator_seed}")
    if disagreement_steps is not None and (
        isinstance(disagreement_steps, bool) or int(disagreement_steps) != disagreement_steps or disagreement_steps < 0
    ):
        raise ValueError(
            f"`disagreement_steps` must be a whole number >= 0 (0 = the whole chunk), got {disagreement_steps!r}"
        )
    step_kw = {"steps": int(disagreement_steps)} if disagreement_steps else {}
    all_indices = _check_indices(indices)
    positions = np.arange(all_indices.size, dtype=np.int64)
    if shard is not None:
        rank, world_size = (int(x) for x in shard)
        if world_size < 1 or not (0 <= rank < world_size):
            raise ValueError(f"`shard` must be (rank, world_size) with 0 <= rank < world_size, got {shard}")
        positions = positions[rank::world_size]
    todo = all_indices[positions]

    latents = np.empty((todo.size, adapter.latent_dim), dtype=np.float32)
    disagreement = np.empty(todo.size, dtype=np.float32) if level is not None else None

    start = 0
    with tqdm(total=todo.size, desc="encode frames", disable=not progress, unit="frame") as bar:
        for raw in _iter_batches(dataset, todo, batch_size, num_workers):
            batch = uint8_images_to_float(dict(raw))
            if preprocessor is not None:
                batch = preprocessor(batch)
            if disagreement is None:
                lat = adapter.encode(batch)
            else:
                if "action" not in batch:
                    raise KeyError(
                        "`level` is set but the items have no 'action' label chunk: build the dataset with "
                        "the policy's delta_timestamps, or pass level=None for latents only"
                    )
                n_batch = len(batch["action"])
                gens = frame_generators(todo[start : start + n_batch], generator_seed)
                both = getattr(adapter, "encode_and_disagreement", None)
                if both is not None:  # one observation encoding for both outputs
                    lat, d = both(batch, level, generator=gens, **step_kw)
                else:
                    lat = adapter.encode(batch)
                    d = adapter.action_disagreement(batch, level, generator=gens, **step_kw)
                disagreement[start : start + n_batch] = d.float().cpu().numpy()
            stop = start + lat.shape[0]
            latents[start:stop] = lat.float().cpu().numpy()
            bar.update(stop - start)
            start = stop
    if start != todo.size:
        raise RuntimeError(f"dataset yielded {start} frames for {todo.size} indices")

    out = {"latents": latents, "positions": positions, "indices": todo}
    if disagreement is not None:
        out["disagreement"] = disagreement
    return out
