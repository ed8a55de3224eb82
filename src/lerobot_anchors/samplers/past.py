"""The past of a task boundary: every past training frame, as plain arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PastData:
    """All past *training* frames at a boundary: global indices, their episode and their task position."""

    indices: np.ndarray
    episode_ids: np.ndarray
    task_ids: np.ndarray

    def __post_init__(self) -> None:
        self.indices = np.asarray(self.indices, dtype=np.int64).reshape(-1)
        self.episode_ids = np.asarray(self.episode_ids, dtype=np.int64).reshape(-1)
        self.task_ids = np.asarray(self.task_ids, dtype=np.int64).reshape(-1)
        n = len(self.indices)
        if len(self.episode_ids) != n or len(self.task_ids) != n:
            raise ValueError(
                f"PastData arrays differ in length: indices {n}, episode_ids {len(self.episode_ids)}, "
                f"task_ids {len(self.task_ids)}; pass one entry per past frame."
            )
        if n and (self.indices.min() < 0 or self.task_ids.min() < 0):
            raise ValueError("PastData.indices and PastData.task_ids must be >= 0.")
        if len(np.unique(self.indices)) != n:
            raise ValueError("PastData.indices contains duplicates; list each past frame once.")

    @classmethod
    def empty(cls) -> PastData:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z, z)

    def __len__(self) -> int:
        return int(len(self.indices))

    @property
    def n_episodes(self) -> int:
        """Distinct (task, episode) pairs: episode ids need only be unique within a task."""
        if not len(self):
            return 0
        span = int(self.episode_ids.max()) - int(self.episode_ids.min()) + 1
        return int(len(np.unique(self.task_ids * span + (self.episode_ids - self.episode_ids.min()))))

    def subset(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.indices[positions], self.episode_ids[positions], self.task_ids[positions]

    def positions_of(self, indices: np.ndarray) -> np.ndarray:
        """Positions in this past of the given global indices (every one must be a past frame).

        Raises:
            KeyError: some indices are not past frames (the message shows a few).
        """
        indices = np.asarray(indices, dtype=np.int64)
        order = np.argsort(self.indices, kind="stable")
        sorted_idx = self.indices[order]
        at = np.minimum(np.searchsorted(sorted_idx, indices), max(len(sorted_idx) - 1, 0))
        found = sorted_idx[at] == indices if len(sorted_idx) else np.zeros(len(indices), dtype=bool)
        if not found.all():
            missing = indices[~found]
            raise KeyError(f"{len(missing)} frames (e.g. {missing[:3].tolist()}) are not past frames")
        return order[at].astype(np.int64)

    def contains(self, indices: np.ndarray) -> np.ndarray:
        """Boolean mask: which of ``indices`` are past frames."""
        return np.isin(np.asarray(indices, dtype=np.int64), self.indices)
