"""Finite data, checked once before training: NaN / inf in a numeric feature is refused with its place.

A NaN in ``observation.state`` would otherwise train a NaN policy for a whole task and surface, if at
all, as an all-null loss matrix or a crash in the miner. The check reads the dataset's parquet columns
(no frame decoding), so it costs a fraction of a second per million values.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from lerobot_anchors.errors import DataError

logger = logging.getLogger(__name__)

NUMERIC_DTYPES = ("float16", "float32", "float64")


def numeric_features(features: dict[str, dict[str, Any]]) -> list[str]:
    """Float-typed features (images and videos are uint8 frames, checked by their decoders)."""
    return [k for k, f in features.items() if f.get("dtype") in NUMERIC_DTYPES]


def first_non_finite(values: np.ndarray) -> int | None:
    """Row of the first non-finite entry of a (rows, ...) array, or None."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    hits = np.flatnonzero(bad)
    return int(hits[0]) if len(hits) else None


def check_finite(dataset, name: str) -> None:
    """Raise :class:`DataError` at the first non-finite value of any numeric feature of ``dataset``.

    ``dataset`` is a ``LeRobotDataset``; ``name`` how the user calls it (repo id).
    """
    table = dataset.hf_dataset.with_format(None).data  # the Arrow table: no transforms, no decoding
    for key in numeric_features(dataset.meta.features):
        if key not in table.column_names:
            continue
        col = table.column(key).combine_chunks()
        flat = col
        while hasattr(flat, "flatten") and getattr(flat.type, "value_type", None) is not None:
            flat = flat.flatten()
        values = np.asarray(flat.to_numpy(zero_copy_only=False), dtype=np.float64)
        row = first_non_finite(values.reshape(len(col), -1)) if len(col) else None
        if row is None:
            continue
        episode = int(table.column("episode_index")[row].as_py())
        frame = int(table.column("frame_index")[row].as_py())
        bad = values.reshape(len(col), -1)[row]
        kind = "NaN" if np.isnan(bad).any() else "inf"
        raise DataError(
            f"dataset '{name}': feature '{key}' holds {kind} at episode {episode}, frame {frame} (row {row}); "
            "a policy cannot train on non-finite values. Fix or drop that episode (e.g. re-record it, or "
            "list the good episodes with --dataset.episodes) and run again."
        )
