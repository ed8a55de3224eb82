"""Task splits, task orders and multi-dataset index offsets.

Continual learning trains on one task at a time, so the trainer needs, for every task string of a
LeRobot dataset, its episodes and the global frame indices (the ``index`` column) of those episodes,
split into the frames it trains on and a few held-out episodes (the paper's step 2 of Algorithm 1
measures action disagreement on held-out data). Everything here works on metadata only
(``LeRobotDatasetMetadata`` or ``dataset.meta``): no frame is read, so it is cheap even for large
datasets, and it only needs numpy (the samplers import it).

Several source datasets are concatenated into one global index space by offsetting each one's indices
by the sizes (``total_frames``) of those before it (:class:`MultiDatasetIndex`); samplers never see the
difference. Episode ids are concatenated the same way. Every offset of the package follows the one
convention documented on :class:`GlobalFrames` and computed by :func:`dataset_offsets`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

HELDOUT_FLAG = "--continual.heldout_episodes"


# ── Multi-dataset offsets ──────────────────────────────────────────────────────────────────────────
# The convention (see GlobalFrames): ``offsets[p]`` is where dataset ``p`` starts, one value per dataset.


def dataset_offsets(counts: Sequence[int] | np.ndarray) -> np.ndarray:
    """Where each of several concatenated datasets starts: ``[0, c0, c0 + c1, ...]`` (one per dataset).

    ``counts`` are the datasets' sizes in whatever is concatenated (``total_frames`` for frames,
    ``total_episodes`` for episode ids); the result has one offset per dataset, as every ``offsets``
    of this package does (the total is ``offsets[-1] + counts[-1]``, never a last entry).
    """
    c = np.asarray(counts, dtype=np.int64).reshape(-1)
    return np.concatenate([[0], np.cumsum(c)])[: len(c)].astype(np.int64)


def offsets_to_global(
    offsets: np.ndarray, dataset_pos: int | np.ndarray, local: int | np.ndarray
) -> np.ndarray:
    """``offsets[dataset_pos] + local``: a dataset's own id (frame ``index``, episode) as a global one."""
    table = np.asarray(offsets, dtype=np.int64)
    return table[np.asarray(dataset_pos, dtype=np.int64)] + np.asarray(local, dtype=np.int64)


def offsets_to_local(
    offsets: np.ndarray, sizes: np.ndarray, global_index: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(dataset position, own id)`` of global ids: the first dataset whose range ends after each.

    Dataset ``p`` owns ``[offsets[p], offsets[p] + sizes[p])``, so empty datasets own nothing. The ids
    must be below the last end; callers check that and name what they cover in the error. With
    explicit, non-contiguous offsets an id in a gap gets the next dataset and a negative own id, which
    the caller's lookup of that dataset refuses.
    """
    starts = np.asarray(offsets, dtype=np.int64)
    ends = starts + np.asarray(sizes, dtype=np.int64)
    g = np.asarray(global_index, dtype=np.int64)
    pos = np.searchsorted(ends, g, side="right")
    return pos, g - starts[pos]


@dataclass(frozen=True)
class MultiDatasetIndex:
    """Concatenate several datasets' global frame indices into one index space.

    Dataset ``p`` owns the global range ``[offsets[p], offsets[p] + sizes[p])`` (``offsets`` from
    :func:`dataset_offsets`, one per dataset). ``sizes`` are the datasets' ``meta.total_frames`` (the
    range of their ``index`` column), *not* the number of selected frames of an ``episodes=`` subset:
    offsets must not depend on which episodes are loaded, or a buffer manifest saved in one run would
    point at other frames in the next.
    """

    sizes: tuple[int, ...]
    offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        sizes = tuple(int(s) for s in self.sizes)
        if not sizes:
            raise ValueError("MultiDatasetIndex needs at least one dataset size (argument `sizes`).")
        if any(s < 0 for s in sizes):
            raise ValueError(f"MultiDatasetIndex sizes must be >= 0, got {sizes}.")
        object.__setattr__(self, "sizes", sizes)
        object.__setattr__(self, "offsets", dataset_offsets(sizes))

    @classmethod
    def from_metas(cls, metas: Sequence[Any]) -> MultiDatasetIndex:
        """Build from ``LeRobotDatasetMetadata`` objects (or datasets with ``.meta``), in order."""
        return cls(tuple(int(_as_meta(m).total_frames) for m in metas))

    @property
    def total(self) -> int:
        """Size of the concatenated index space."""
        return int(self.offsets[-1]) + self.sizes[-1]

    def __len__(self) -> int:
        return len(self.sizes)

    def to_global(self, dataset_pos: int | np.ndarray, index: int | np.ndarray) -> int | np.ndarray:
        """Map ``(dataset position, that dataset's global index)`` to the concatenated index."""
        pos = np.asarray(dataset_pos, dtype=np.int64)
        idx = np.asarray(index, dtype=np.int64)
        if np.any((pos < 0) | (pos >= len(self.sizes))):
            raise IndexError(f"dataset_pos {dataset_pos} out of range: there are {len(self.sizes)} datasets.")
        sizes = np.asarray(self.sizes, dtype=np.int64)
        if np.any((idx < 0) | (idx >= sizes[pos])):
            raise IndexError(
                f"index {index} out of range for dataset position(s) {dataset_pos} (sizes {self.sizes})."
            )
        out = offsets_to_global(self.offsets, pos, idx)
        return int(out) if out.ndim == 0 else out

    def to_local(self, global_index: int | np.ndarray) -> tuple[int, int] | tuple[np.ndarray, np.ndarray]:
        """Map a concatenated index back to ``(dataset position, that dataset's global index)``."""
        g = np.asarray(global_index, dtype=np.int64)
        if np.any((g < 0) | (g >= self.total)):
            raise IndexError(f"global index {global_index} out of range [0, {self.total}).")
        pos, local = offsets_to_local(self.offsets, np.asarray(self.sizes, dtype=np.int64), g)
        if g.ndim == 0:
            return int(pos), int(local)
        return pos, local


@dataclass(frozen=True)
class GlobalFrames:
    """The one mapping between global frame indices and (dataset, episode, frame in episode).

    Global frame ``g`` of dataset ``p`` is ``frame_offsets[p] + local`` (``local`` is that dataset's own
    ``index`` column); global episode ``e`` of dataset ``p`` is ``episode_offsets[p] + episode_index``.
    Every module that needs "which episode / which frame of its episode is global frame g" asks this.

    Offsets, the one convention for frames and episodes alike (:func:`dataset_offsets`): one value per
    dataset, ``offsets[p]`` = the sum of the counts (``total_frames``, ``total_episodes``) of the
    datasets before ``p``, so ``offsets[0] == 0`` and the total is not an entry. The counts are of the
    whole datasets, never of a loaded ``episodes=`` subset, so a manifest's ids mean the same frames in
    every run on the same datasets. A buffer export records each source's frame offset
    (``provenance["sources"][k]["offset"]``), and a trainer whose index space differs passes its own
    (``export_buffer(offsets=)``, ``LoadedBuffer.global_indices``); both map ids with
    :func:`offsets_to_global` / :func:`offsets_to_local`.
    """

    index: MultiDatasetIndex
    episode_offsets: np.ndarray
    episode_starts: tuple[np.ndarray, ...]  # per dataset: dataset_from_index of each episode

    @classmethod
    def from_metas(cls, metas: Sequence[Any]) -> GlobalFrames:
        metas = [_as_meta(m) for m in metas]
        counts = [int(m.total_episodes) for m in metas]
        starts = tuple(np.asarray(m.episodes["dataset_from_index"], dtype=np.int64) for m in metas)
        return cls(MultiDatasetIndex.from_metas(metas), dataset_offsets(counts), starts)

    @property
    def frame_offsets(self) -> np.ndarray:
        """Where each dataset starts in the global frame index space (one per dataset)."""
        return self.index.offsets

    @property
    def total_frames(self) -> int:
        """Where the index space of the datasets ends: the first global frame id after them (e.g. where a
        replayed buffer's own frames start)."""
        return int(self.index.total)

    @property
    def total_episodes(self) -> int:
        """The first global episode id after the datasets' episodes."""
        return int(sum(len(s) for s in self.episode_starts))

    def locate(self, global_index: int | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dataset position, episode index within that dataset, frame index within the episode)."""
        g = np.atleast_1d(np.asarray(global_index, dtype=np.int64))
        pos, local = self.index.to_local(g)
        episode = np.empty(len(g), dtype=np.int64)
        frame = np.empty(len(g), dtype=np.int64)
        for p in np.unique(pos):
            sel = pos == p
            starts = self.episode_starts[int(p)]
            e = np.searchsorted(starts, local[sel], side="right") - 1
            episode[sel] = e
            frame[sel] = local[sel] - starts[e]
        return pos, episode, frame

    def frame_in_episode(self, global_index: int) -> int:
        return int(self.locate(global_index)[2][0])

    def global_episode(self, dataset_pos: int, episode_index: int | np.ndarray) -> int | np.ndarray:
        out = offsets_to_global(self.episode_offsets, dataset_pos, episode_index)
        return int(out) if out.ndim == 0 else out


# ── Feature compatibility across datasets ──────────────────────────────────────────────────────────


def _normalise(value: Any) -> Any:
    """Make JSON-loaded and in-code feature specs comparable (tuples vs lists)."""
    if isinstance(value, (list, tuple)):
        return [_normalise(v) for v in value]
    if isinstance(value, dict):
        return {k: _normalise(v) for k, v in value.items()}
    return value


def check_same_features(metas: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` unless all datasets have the same features (dtype, shape, names) and fps.

    Concatenated datasets are served by one policy with one set of input/output features, and delta
    windows are defined in frames, so a silent mismatch would either crash deep inside the policy or
    (fps) give windows of different durations. The first dataset is the reference; the error names
    the first mismatching feature and both datasets.
    """
    if not metas:
        raise ValueError("check_same_features needs at least one dataset metadata (argument `metas`).")
    items = [(name, _as_meta(m)) for name, m in metas.items()]
    ref_name, ref = items[0]
    for name, meta in items[1:]:
        if int(meta.fps) != int(ref.fps):
            raise ValueError(
                f"Datasets {ref_name!r} and {name!r} have different fps ({ref.fps} vs {meta.fps}); "
                "delta windows would cover different durations. Resample one of them."
            )
        ref_f, f = ref.features, meta.features
        for key in ref_f:
            if key not in f:
                raise ValueError(
                    f"Feature {key!r} is in dataset {ref_name!r} but missing from dataset {name!r}."
                )
        for key in f:
            if key not in ref_f:
                raise ValueError(
                    f"Feature {key!r} is in dataset {name!r} but missing from dataset {ref_name!r}."
                )
        for key in ref_f:
            for attr in ("dtype", "shape", "names"):
                a, b = _normalise(ref_f[key].get(attr)), _normalise(f[key].get(attr))
                if a != b:
                    raise ValueError(
                        f"Feature {key!r} differs in {attr}: {a!r} in dataset {ref_name!r} vs {b!r} in "
                        f"dataset {name!r}. All datasets of one run must share features."
                    )


# ── Task order ─────────────────────────────────────────────────────────────────────────────────────


def task_order(tasks: Sequence[str], order_seed: int | None) -> list[str]:
    """Return the training order of ``tasks``.

    ``order_seed=None`` keeps the given order. Any integer, **including 0**, draws a permutation with
    ``np.random.default_rng(order_seed).permutation(len(tasks))``: seeds 0, 1, 2 are the paper's three
    orders. The draw can coincide with the identity or with another seed's order by chance (for three
    tasks, seed 1 gives the given order and seeds 0 and 2 give the same one), so pick seeds for a
    short task list by looking at the orders they produce.
    """
    tasks = list(tasks)
    if len(set(tasks)) != len(tasks):
        dup = sorted({t for t in tasks if tasks.count(t) > 1})
        raise ValueError(f"task_order: duplicate task(s) {dup} in `tasks`; each task must appear once.")
    if order_seed is None:
        return tasks
    perm = np.random.default_rng(int(order_seed)).permutation(len(tasks))
    return [tasks[i] for i in perm]


# ── Task split ─────────────────────────────────────────────────────────────────────────────────────


def _as_meta(obj: Any) -> Any:
    """Accept a ``LeRobotDatasetMetadata`` or anything with a ``.meta`` (a ``LeRobotDataset``)."""
    if hasattr(obj, "episodes") and hasattr(obj, "total_frames") and hasattr(obj, "features"):
        return obj
    meta = getattr(obj, "meta", None)
    if meta is None:
        raise TypeError(
            f"Expected a LeRobotDatasetMetadata or a LeRobotDataset (with `.meta`), got {type(obj).__name__}."
        )
    return meta


def _episode_table(meta: Any) -> dict[str, Any]:
    """Episode index, frame range and task list of every episode, read from ``meta.episodes``."""
    eps = meta.episodes
    if eps is None:
        raise ValueError("The dataset metadata has no episodes loaded (meta.episodes is None).")
    cols = eps.select_columns(["episode_index", "tasks", "dataset_from_index", "dataset_to_index"]).to_dict()
    return {
        "episode_index": np.asarray(cols["episode_index"], dtype=np.int64),
        "tasks": [list(t) for t in cols["tasks"]],
        "from": np.asarray(cols["dataset_from_index"], dtype=np.int64),
        "to": np.asarray(cols["dataset_to_index"], dtype=np.int64),
    }


@dataclass
class TaskSplit:
    """Episodes and global frames of each task, with the last episodes of each task held out.

    Episode ids are the datasets' ``episode_index`` values; with several datasets they are offset by the
    episode counts of the datasets before (``episode_offsets``, one per dataset, as
    :attr:`GlobalFrames.episode_offsets`), like frame indices are offset by ``index.offsets``. Build it
    with :func:`split_by_task`.
    """

    tasks: list[str]
    available_tasks: list[str]
    n_heldout: int
    episodes_by_task: dict[str, np.ndarray]
    episode_from: np.ndarray
    episode_to: np.ndarray
    episode_of_frame: np.ndarray
    index: MultiDatasetIndex
    episode_offsets: np.ndarray

    def dataset_of_episode(self, episodes: int | np.ndarray) -> np.ndarray:
        """Position of the dataset each global episode id belongs to."""
        eps = np.atleast_1d(np.asarray(episodes, dtype=np.int64))
        counts = np.diff(np.append(self.episode_offsets, len(self.episode_from)))
        return offsets_to_local(self.episode_offsets, counts, eps)[0]

    def _check(self, task: str) -> None:
        if task not in self.episodes_by_task:
            raise KeyError(f"Task {task!r} is not in this split; its tasks are {self.tasks}.")

    def episodes(self, task: str) -> np.ndarray:
        """All episode ids of ``task`` (sorted)."""
        self._check(task)
        return self.episodes_by_task[task].copy()

    def train_episodes(self, task: str) -> np.ndarray:
        """Episode ids of ``task`` used for training: all but the last ``n_heldout``."""
        eps = self.episodes(task)
        return eps[: len(eps) - self.n_heldout]

    def heldout_episodes(self, task: str) -> np.ndarray:
        """The last ``n_heldout`` episode ids of ``task``."""
        eps = self.episodes(task)
        return eps[len(eps) - self.n_heldout :]

    def _frames(self, episodes: np.ndarray) -> np.ndarray:
        if len(episodes) == 0:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(
            [np.arange(self.episode_from[e], self.episode_to[e], dtype=np.int64) for e in episodes]
        )

    def frame_ranges(self, task: str) -> list[tuple[int, int]]:
        """``[dataset_from_index, dataset_to_index)`` (global) of each episode of ``task``."""
        return [(int(self.episode_from[e]), int(self.episode_to[e])) for e in self.episodes(task)]

    def frames(self, task: str) -> np.ndarray:
        """Global indices of all frames of ``task``."""
        return self._frames(self.episodes(task))

    def train_frames(self, task: str) -> np.ndarray:
        """Global indices of the training frames of ``task``."""
        return self._frames(self.train_episodes(task))

    def heldout_frames(self, task: str) -> np.ndarray:
        """Global indices of the held-out frames of ``task``."""
        return self._frames(self.heldout_episodes(task))


EPISODES_FLAG = "--dataset.episodes"


def split_by_task(
    meta: Any | Sequence[Any],
    tasks: Sequence[str] | None,
    heldout_episodes: int,
    episodes: Sequence[int] | None = None,
) -> TaskSplit:
    """Map each task to its episodes and frames and hold out its last ``heldout_episodes`` episodes.

    Args:
        meta: a ``LeRobotDatasetMetadata`` (or ``LeRobotDataset``), or a sequence of them to be
            concatenated with :class:`MultiDatasetIndex` offsets. The whole dataset is described, even
            if a ``LeRobotDataset`` was loaded with an ``episodes=`` subset.
        tasks: the task strings (as in the dataset's ``task`` column) the run trains on; ``None`` means
            every task of the dataset(s), in order of first appearance.
        heldout_episodes: how many of the last episodes (by episode id) of each task to hold out.
        episodes: only these episode ids (``--dataset.episodes``; with several datasets, ids offset like
            ``TaskSplit.episode_offsets``) are used: each task keeps its episodes among them, and its
            held-out episodes are the last of those. ``None``: every episode.

    Raises:
        ValueError: an episode has zero or several tasks (naming it), a requested task is not in the
            data, or a task would keep no training episode (naming it and ``--continual.heldout_episodes``).
    """
    if isinstance(heldout_episodes, bool) or not isinstance(heldout_episodes, (int, np.integer)):
        raise TypeError(f"{HELDOUT_FLAG} must be an integer, got {heldout_episodes!r}.")
    if heldout_episodes < 0:
        raise ValueError(f"{HELDOUT_FLAG} must be >= 0, got {heldout_episodes}.")
    metas = [_as_meta(m) for m in meta] if isinstance(meta, (list, tuple)) else [_as_meta(meta)]
    index = MultiDatasetIndex.from_metas(metas)

    ep_from, ep_to, ep_task = [], [], []
    for pos, m in enumerate(metas):
        table = _episode_table(m)
        n_eps = int(m.total_episodes)
        where = f" of dataset {pos} ({getattr(m, 'repo_id', '?')})" if len(metas) > 1 else ""
        if len(table["episode_index"]) != n_eps or not np.array_equal(
            np.sort(table["episode_index"]), np.arange(n_eps)
        ):
            raise ValueError(f"Episode indices{where} are not 0..{n_eps - 1}; the metadata is inconsistent.")
        f = np.zeros(n_eps, dtype=np.int64)
        t = np.zeros(n_eps, dtype=np.int64)
        names: list[str] = [""] * n_eps
        for ep, ep_tasks, a, b in zip(table["episode_index"], table["tasks"], table["from"], table["to"]):
            if len(ep_tasks) != 1:
                raise ValueError(
                    f"Episode {int(ep)}{where} has {len(ep_tasks)} tasks {ep_tasks}; continual task splits "
                    "need every episode to belong to exactly one task."
                )
            f[ep], t[ep], names[ep] = a, b, ep_tasks[0]
        ep_from.append(f + index.offsets[pos])
        ep_to.append(t + index.offsets[pos])
        ep_task.extend(names)

    episode_from = np.concatenate(ep_from)
    episode_to = np.concatenate(ep_to)
    available = list(dict.fromkeys(ep_task))
    task_arr = np.asarray(ep_task, dtype=object)

    selected = available if tasks is None else list(tasks)
    if len(set(selected)) != len(selected):
        raise ValueError(f"split_by_task: duplicate task(s) in `tasks`: {selected}.")
    missing = [t for t in selected if t not in available]
    if missing:
        raise ValueError(f"Task(s) {missing} are not in the dataset; available tasks: {available}.")

    keep = None
    if episodes is not None:
        keep = np.unique(np.asarray(list(episodes), dtype=np.int64))
        bad = keep[(keep < 0) | (keep >= len(task_arr))]
        if len(bad):
            raise ValueError(
                f"{EPISODES_FLAG} names episode(s) {bad.tolist()} that the dataset does not have "
                f"(episodes 0..{len(task_arr) - 1})."
            )
    episodes_by_task: dict[str, np.ndarray] = {}
    for task in selected:
        eps = np.flatnonzero(task_arr == task).astype(np.int64)
        if keep is not None:
            eps = eps[np.isin(eps, keep)]
            if len(eps) <= heldout_episodes:
                raise ValueError(
                    f"Task {task!r} has {len(eps)} episode(s) in {EPISODES_FLAG}; holding out "
                    f"{heldout_episodes} would leave no training episode. Add episodes of this task to "
                    f"{EPISODES_FLAG}, drop the task from --continual.tasks, or lower {HELDOUT_FLAG}."
                )
        if len(eps) <= heldout_episodes:
            raise ValueError(
                f"Task {task!r} has {len(eps)} episode(s); holding out {heldout_episodes} would leave no "
                f"training episode. Lower {HELDOUT_FLAG} (at most {len(eps) - 1} for this task)."
            )
        episodes_by_task[task] = eps

    episode_of_frame = np.full(index.total, -1, dtype=np.int64)
    for e, (a, b) in enumerate(zip(episode_from, episode_to)):
        episode_of_frame[a:b] = e
    if np.any(episode_of_frame < 0):
        logger.warning("%d frame(s) belong to no episode in the metadata.", int(np.sum(episode_of_frame < 0)))

    return TaskSplit(
        tasks=selected,
        available_tasks=available,
        n_heldout=int(heldout_episodes),
        episodes_by_task=episodes_by_task,
        episode_from=episode_from,
        episode_to=episode_to,
        episode_of_frame=episode_of_frame,
        index=index,
        episode_offsets=dataset_offsets([int(m.total_episodes) for m in metas]),
    )
