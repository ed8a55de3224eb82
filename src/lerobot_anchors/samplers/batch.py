"""Mixed current/replay batches, as a DataLoader ``batch_sampler`` (no torch import needed).

Every batch holds ``round(replay_share * batch_size)`` replay frames (half up; none when the buffer is
empty) and current-task frames for the rest. Each stream is read without replacement through a sequence
of seeded epoch permutations: permutation ``e`` of the current stream comes from
``default_rng([seed, task_index, 0, e])`` and of the replay stream from ``[seed, task_index, 1, e]``.
Batch ``b`` therefore depends only on ``(seed, task_index, b)``, which is what makes mid-task resume
exact: a sampler started at ``start_batch`` yields exactly the batches an uninterrupted run would have
yielded from there, on every rank.

A batch that straddles an epoch boundary takes the end of one permutation and the start of the next, so
it can (rarely) contain the same frame twice; a stream shorter than its per-batch share necessarily
repeats frames within a batch.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np

CURRENT_STREAM = 0
REPLAY_STREAM = 1


class _Stream:
    """An endless without-replacement reader over ``indices``, caching the permutations in use."""

    def __init__(self, indices: np.ndarray, seed: int, task_index: int, stream: int) -> None:
        self.indices = indices
        self.key = (seed, task_index, stream)
        self._cache: dict[int, np.ndarray] = {}

    def _perm(self, epoch: int) -> np.ndarray:
        perm = self._cache.get(epoch)
        if perm is None:
            if len(self._cache) >= 2:  # keep only the epochs a sequential reader can still touch
                self._cache.pop(min(self._cache))
            perm = np.random.default_rng([*self.key, epoch]).permutation(len(self.indices))
            self._cache[epoch] = perm
        return perm

    def take(self, start: int, n: int) -> np.ndarray:
        """Entries ``start .. start + n`` of the concatenation of all epoch permutations."""
        out = np.empty(n, dtype=np.int64)
        length = len(self.indices)
        filled = 0
        while filled < n:
            epoch, offset = divmod(start + filled, length)
            chunk = self._perm(epoch)[offset : offset + n - filled]
            out[filled : filled + len(chunk)] = self.indices[chunk]
            filled += len(chunk)
        return out


class ReplayBatchSampler:
    """Yields ``num_batches - start_batch`` lists of global frame indices (current first, then replay).

    Pass it to ``torch.utils.data.DataLoader(dataset, batch_sampler=...)``; the dataset must accept the
    global indices (the trainer maps them to rows).
    """

    def __init__(
        self,
        current_indices: Sequence[int] | np.ndarray,
        replay_indices: Sequence[int] | np.ndarray,
        batch_size: int,
        replay_share: float,
        *,
        seed: int,
        task_index: int,
        num_batches: int,
        start_batch: int = 0,
    ) -> None:
        current = np.asarray(current_indices, dtype=np.int64).reshape(-1)
        replay = np.asarray(replay_indices, dtype=np.int64).reshape(-1)
        if isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r} must be an integer >= 1.")
        if not (math.isfinite(replay_share) and 0 <= replay_share <= 1):
            raise ValueError(
                f"replay_share={replay_share!r} must be in [0, 1]; fix --continual.replay_share."
            )
        for name, value in (("seed", seed), ("task_index", task_index), ("num_batches", num_batches)):
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ValueError(f"{name}={value!r} must be an integer >= 0.")
        if (
            isinstance(start_batch, bool)
            or int(start_batch) != start_batch
            or not 0 <= start_batch <= num_batches
        ):
            raise ValueError(
                f"start_batch={start_batch!r} must be an integer in [0, num_batches={num_batches}]."
            )
        self.batch_size = int(batch_size)
        self.n_replay = (
            0 if len(replay) == 0 else min(self.batch_size, math.floor(replay_share * batch_size + 0.5))
        )
        self.n_current = self.batch_size - self.n_replay
        if self.n_current > 0 and len(current) == 0:
            raise ValueError(
                "current_indices is empty but batches need current-task frames; the current task has no "
                "training frames."
            )
        self.seed, self.task_index = int(seed), int(task_index)
        self.num_batches, self.start_batch = int(num_batches), int(start_batch)
        self._current = _Stream(current, self.seed, self.task_index, CURRENT_STREAM)
        self._replay = _Stream(replay, self.seed, self.task_index, REPLAY_STREAM)

    def __len__(self) -> int:
        return self.num_batches - self.start_batch

    def split(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(current, replay) global indices of batch ``b``: a pure function of (seed, task_index, b)."""
        if not 0 <= b < self.num_batches:
            raise IndexError(f"batch {b} is outside [0, {self.num_batches}).")
        cur = self._current.take(b * self.n_current, self.n_current)
        rep = self._replay.take(b * self.n_replay, self.n_replay)
        return cur, rep

    def batch(self, b: int) -> list[int]:
        cur, rep = self.split(b)
        return np.concatenate([cur, rep]).tolist()

    def __iter__(self) -> Iterator[list[int]]:
        for b in range(self.start_batch, self.num_batches):
            yield self.batch(b)
