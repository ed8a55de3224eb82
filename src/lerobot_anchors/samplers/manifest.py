"""Buffer manifests: the replay set of one task boundary, as data that can be saved, diffed and replayed.

A manifest records *which* global frames are in the buffer and *why* (``reasons``: ``"anchor"``,
``"random"`` or ``"episode"``), with the miner's score of each frame when there is one. It is what a
checkpoint stores, what the export CLI turns into a LeRobot dataset, and what FixedER extends at the next
boundary, so it has to survive a JSON round trip exactly (``load(save(m)).equals(m)``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_anchors.errors import RunStateError, UsageError
from lerobot_anchors.reasons import SELECTABLE_REASONS
from lerobot_anchors.reasons import Reason as Reason  # re-exported: the strategies label frames with it
from lerobot_anchors.samplers.budget import Budget
from lerobot_anchors.utils import atomic_write_json

# The reasons a manifest frame can carry.
REASONS: frozenset[str] = SELECTABLE_REASONS
MANIFEST_VERSION = 1


def _nan_list(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else v for v in np.asarray(a, dtype=np.float64).tolist()]


@dataclass
class BufferManifest:
    """The replay buffer built at boundary ``task_index`` (training task ``task_index`` is current)."""

    indices: np.ndarray  # (M,) int64 global frame indices
    reasons: np.ndarray  # (M,) str, each in REASONS
    scores: np.ndarray  # (M,) float64 miner score (NaN when the sampler has none)
    episode_ids: np.ndarray  # (M,) int64
    task_ids: np.ndarray  # (M,) int64, position in the training order
    sampler: str
    seed: int
    task_index: int
    budget: Budget
    # Global frames excluded from the candidate pool (``random_minus_anchors``: the removed top anchors).
    removed_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    # Small free-form facts for logs (counts per reason, resolved frame budget, ...).
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.indices = np.asarray(self.indices, dtype=np.int64).reshape(-1)
        self.reasons = np.asarray(self.reasons, dtype=str).reshape(-1)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        self.episode_ids = np.asarray(self.episode_ids, dtype=np.int64).reshape(-1)
        self.task_ids = np.asarray(self.task_ids, dtype=np.int64).reshape(-1)
        self.removed_indices = np.asarray(self.removed_indices, dtype=np.int64).reshape(-1)
        n = len(self.indices)
        for name in ("reasons", "scores", "episode_ids", "task_ids"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"BufferManifest.{name} has {len(getattr(self, name))} entries, indices has {n}."
                )
        bad = set(self.reasons.tolist()) - REASONS
        if bad:
            raise ValueError(
                f"BufferManifest.reasons has unknown values {sorted(bad)}; allowed: {sorted(REASONS)}."
            )
        if len(np.unique(self.indices)) != n:
            raise ValueError("BufferManifest.indices contains duplicates; a buffer holds each frame once.")

    def __len__(self) -> int:
        return int(len(self.indices))

    @classmethod
    def empty(cls, sampler: str, seed: int, task_index: int, budget: Budget, **meta: Any) -> BufferManifest:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, np.zeros(0, dtype=str), np.zeros(0), z, z, sampler, seed, task_index, budget, meta=meta)

    def counts(self) -> dict[str, int]:
        """Frames per reason, e.g. ``{"anchor": 20, "random": 80}``."""
        values, counts = np.unique(self.reasons, return_counts=True)
        return {str(v): int(c) for v, c in zip(values, counts)}

    # ---- persistence ----------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": MANIFEST_VERSION,
            "sampler": self.sampler,
            "seed": int(self.seed),
            "task_index": int(self.task_index),
            "budget": self.budget.to_dict(),
            "indices": self.indices.tolist(),
            "reasons": self.reasons.tolist(),
            "scores": _nan_list(self.scores),
            "episode_ids": self.episode_ids.tolist(),
            "task_ids": self.task_ids.tolist(),
            "removed_indices": self.removed_indices.tolist(),
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BufferManifest:
        if data.get("version", MANIFEST_VERSION) > MANIFEST_VERSION:
            raise ValueError(
                f"buffer manifest version {data['version']} is newer than this lerobot-anchors "
                f"({MANIFEST_VERSION}); upgrade the package."
            )
        return cls(
            indices=np.asarray(data["indices"], dtype=np.int64),
            reasons=np.asarray(data["reasons"], dtype=str),
            scores=np.asarray([np.nan if v is None else v for v in data["scores"]], dtype=np.float64),
            episode_ids=np.asarray(data["episode_ids"], dtype=np.int64),
            task_ids=np.asarray(data["task_ids"], dtype=np.int64),
            sampler=str(data["sampler"]),
            seed=int(data["seed"]),
            task_index=int(data["task_index"]),
            budget=Budget.from_dict(data["budget"]),
            removed_indices=np.asarray(data.get("removed_indices", []), dtype=np.int64),
            meta=dict(data.get("meta", {})),
        )

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write JSON atomically (temp file in the same folder, then ``os.replace``).

        A crash mid-write must never leave a truncated manifest next to a checkpoint that points at it.
        """
        return atomic_write_json(path, self.to_dict(), indent=None)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, flag: str | None = None) -> BufferManifest:
        """The manifest saved at ``path``; the one reader of a manifest file, so every caller's error names it.

        Without ``flag`` the file is a run's own (the trainer reading back a boundary): a corrupt or
        unreadable one is a :class:`~lerobot_anchors.errors.RunStateError` (exit 1) saying how the run
        rebuilds it. With ``flag`` (the CLI option the user passed the file with, e.g. ``--manifest``) it is
        a :class:`~lerobot_anchors.errors.UsageError` (exit 2) that starts with that flag.

        Raises:
            FileNotFoundError: ``path`` is not a file.
            RunStateError | UsageError: the file cannot be read or is not a valid manifest.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"buffer manifest {path} does not exist.")
        try:
            with open(path) as f:
                return cls.from_dict(json.load(f))
        except (KeyError, ValueError, TypeError) as exc:  # bad JSON, a missing key, inconsistent arrays
            if flag is None:
                raise RunStateError(
                    f"{path} is corrupt ({type(exc).__name__}: {exc}); delete it and resume with --resume=true "
                    "(the boundary is mined again, deterministically)."
                ) from None
            raise UsageError(
                f"{flag}: {path} is not a valid buffer manifest ({type(exc).__name__}: {exc}); restore it from "
                "the run or rebuild it by resuming the run."
            ) from exc
        except OSError as exc:
            if flag is None:
                raise RunStateError(f"cannot read {path}: {exc.strerror or exc}.") from exc
            raise UsageError(f"{flag}: cannot read {path}: {exc.strerror or exc}.") from exc

    def equals(self, other: BufferManifest) -> bool:
        """Same frames in the same order, same reasons, scores (NaN == NaN) and provenance."""
        if not isinstance(other, BufferManifest):
            return False
        return (
            self.sampler == other.sampler
            and int(self.seed) == int(other.seed)
            and int(self.task_index) == int(other.task_index)
            and self.budget == other.budget
            and np.array_equal(self.indices, other.indices)
            and np.array_equal(self.reasons, other.reasons)
            and np.array_equal(self.scores, other.scores, equal_nan=True)
            and np.array_equal(self.episode_ids, other.episode_ids)
            and np.array_equal(self.task_ids, other.task_ids)
            and np.array_equal(self.removed_indices, other.removed_indices)
        )
