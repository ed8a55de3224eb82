"""Small shared helpers: JSON-safe conversion, atomic JSON files, path-safe names, seeded RNG purposes."""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np


def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays, paths and tuples turned into JSON types; NaN/inf become None.

    The one conversion every JSON file of the package goes through, so a manifest, a report and a
    results page never disagree on how a NaN or an int64 is written.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        value = float(obj)
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path: str | Path, data: Any, *, indent: int | None = 2) -> Path:
    """Write JSON so that a crash leaves either the old file or the new one, never half a file.

    NaN/inf become ``null`` so the files stay strict JSON.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(to_jsonable(data), f, indent=indent, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())


def slugify(text: str, max_len: int = 40) -> str:
    slug = re.sub(r"[^a-zA-Z0-9]+", "_", text).strip("_").lower()
    return slug[:max_len] or "task"


def task_seed(seed: int, task_pos: int, purpose: int, *extra: int) -> int:
    """A seed derived from (run seed, task position, purpose[, extra...]): the same on every rank and rerun."""
    return int(np.random.default_rng([seed, task_pos, int(purpose), *extra]).integers(0, 2**31 - 1))


def task_rng(seed: int, task_pos: int, purpose: int, *extra: int) -> np.random.Generator:
    """The numpy generator of (run seed, task position, purpose[, extra...])."""
    return np.random.default_rng([seed, task_pos, int(purpose), *extra])


class RngPurpose(IntEnum):
    """The third entry of every ``[seed, task, purpose]`` seed sequence: one name per random choice.

    One table so that two consumers can never share a stream by accident. The values are part of the
    results (changing one changes every run that uses it), so they are only ever added, never reused.
    """

    # Buffer draws (samplers)
    RANDOM_DRAW = 1
    ANCHOR_FILL = 2
    MINUS_ANCHORS_DRAW = 3
    FIXED_EPISODES = 4
    # Trainer-derived torch / miner seeds
    TRAIN_TORCH = 101
    MINER = 103
    ENCODE_CONTEXT = 105
    HELDOUT_LOSS = 109
    MINER_NEW_SUBSAMPLE = 111
    GSS_STREAM = 113
    GSS_GRADIENTS = 114
    GSS_GREEDY = 115
    MIR_BATCH = 120  # one seed per (task, batch): [seed, task, MIR_BATCH, b]
