"""Build the replay buffer of a task boundary: FixedER, RandER, AnchorER and the paper's ablations.

At boundary ``task_index = n`` the current task is ``n`` and the past is every *training* frame of tasks
``0 .. n-1`` (held-out episodes excluded), given as a :class:`PastData`. Each sampler turns that past, a
:class:`~lerobot_anchors.samplers.budget.Budget` and (for the mining samplers) a miner result into a
:class:`~lerobot_anchors.samplers.manifest.BufferManifest`:

* ``none`` -- no replay.
* ``fixed`` -- FixedER (LIBERO's ER): whole episodes; task ``j``'s episodes are drawn once, when ``j``
  ends, and kept for the rest of the run.
* ``random`` -- RandER: transitions drawn uniformly without replacement from the whole past, redrawn at
  every boundary.
* ``anchor`` -- AnchorER: ``ceil(anchor_share * M)`` slots hold the top mined Memory Anchors, the rest
  is RandER over the other past frames.
* ``random_minus_anchors`` -- the removal experiment (paper §5.1): RandER after excluding the top
  ``ceil(removal_share * N_past)`` anchors from the pool.
* ``anchor_no_disagreement`` -- AnchorER whose miner skipped step 2 (the "Ours-ActionDis" ablation).

Randomness is derived from ``np.random.default_rng([seed, task_index, purpose])`` (FixedER: the task that
ended instead of ``task_index``), so every rank and every rerun builds the same buffer.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_anchors.config import MINING_SAMPLERS, SAMPLERS
from lerobot_anchors.samplers.budget import Budget, ceil_count
from lerobot_anchors.samplers.manifest import BufferManifest

if TYPE_CHECKING:
    from lerobot_anchors.anchors.miner import MiningResult

logger = logging.getLogger(__name__)


# Purpose constants of the generators (third entry of the seed sequence).
RNG_RANDOM = 1
RNG_ANCHOR_FILL = 2
RNG_MINUS_ANCHORS = 3
RNG_FIXED = 4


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


def _check_int(name: str, value: Any, lo: int = 0) -> int:
    if isinstance(value, bool) or int(value) != value or value < lo:
        raise ValueError(f"{name}={value!r} must be an integer >= {lo}.")
    return int(value)


def _check_share(name: str, value: float, *, allow_one: bool = True) -> float:
    hi_ok = value <= 1 if allow_one else value < 1
    if not (math.isfinite(value) and value >= 0 and hi_ok):
        interval = "[0, 1]" if allow_one else "[0, 1)"
        raise ValueError(f"{name}={value!r} must be in {interval}.")
    return float(value)


def _manifest(
    past: PastData,
    positions: np.ndarray,
    reasons: list[str] | np.ndarray,
    scores: np.ndarray | None,
    *,
    sampler: str,
    seed: int,
    task_index: int,
    budget: Budget,
    removed: np.ndarray | None = None,
    meta: dict[str, Any] | None = None,
) -> BufferManifest:
    positions = np.asarray(positions, dtype=np.int64)
    idx, eps, tasks = past.subset(positions)
    sc = (
        np.full(len(positions), np.nan) if scores is None else np.asarray(scores, dtype=np.float64)[positions]
    )
    m = BufferManifest(
        indices=idx,
        reasons=np.asarray(reasons, dtype=str),
        scores=sc,
        episode_ids=eps,
        task_ids=tasks,
        sampler=sampler,
        seed=seed,
        task_index=task_index,
        budget=budget,
        removed_indices=past.indices[removed] if removed is not None else np.zeros(0, dtype=np.int64),
        meta=dict(meta or {}),
    )
    m.meta.setdefault("n_past", len(past))
    m.meta["counts"] = m.counts()
    return m


def _mining_ranking(sampler: str, mining: MiningResult | None, n_past: int) -> tuple[np.ndarray, np.ndarray]:
    """The miner's scores and a full ranking of past positions, best anchor first.

    The ranking starts with ``mining.anchor_indices`` (the miner's own order) and continues with the
    remaining positions by ascending score (stable, ties by position), so a miner called with a small
    ``n_anchors`` still ranks everything.
    """
    if mining is None:
        raise ValueError(
            f"sampler {sampler!r} needs a MiningResult (mining=mine_anchors(...) over the past frames, in "
            "the order of past.indices)."
        )
    skip = getattr(mining, "skip_disagreement", None)
    if skip is not None:
        if sampler == "anchor_no_disagreement" and not skip:
            raise ValueError(
                "sampler 'anchor_no_disagreement' is the ablation without step 2: mine with "
                "mine_anchors(..., skip_disagreement=True)."
            )
        if sampler == "anchor" and skip:
            raise ValueError(
                "sampler 'anchor' got a MiningResult computed with skip_disagreement=True; use "
                "sampler 'anchor_no_disagreement' for that ablation, or mine with step 2."
            )
    scores = np.asarray(mining.scores, dtype=np.float64).reshape(-1)
    if len(scores) != n_past:
        raise ValueError(
            f"mining.scores has {len(scores)} entries but the past has {n_past} frames; mine over exactly "
            "the frames of past.indices, in that order."
        )
    head = np.asarray(mining.anchor_indices, dtype=np.int64).reshape(-1)
    if len(head) and (head.min() < 0 or head.max() >= n_past):
        raise ValueError(f"mining.anchor_indices must be positions in [0, {n_past}) into past.indices.")
    if len(np.unique(head)) != len(head):
        raise ValueError("mining.anchor_indices contains duplicates.")
    if len(head) == n_past:
        return scores, head
    taken = np.zeros(n_past, dtype=bool)
    taken[head] = True
    order = np.argsort(scores, kind="stable")
    return scores, np.concatenate([head, order[~taken[order]]])


def _draw(rng: np.random.Generator, pool: np.ndarray, m: int) -> np.ndarray:
    """``m`` distinct entries of ``pool`` uniformly at random, returned in ascending order."""
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    return np.sort(pool[rng.choice(len(pool), size=m, replace=False)])


def _positions_of(past: PastData, indices: np.ndarray) -> np.ndarray:
    """Positions in ``past`` of the given global indices (all must be past frames)."""
    order = np.argsort(past.indices, kind="stable")
    sorted_idx = past.indices[order]
    at = np.minimum(np.searchsorted(sorted_idx, indices), max(len(sorted_idx) - 1, 0))
    found = sorted_idx[at] == indices if len(sorted_idx) else np.zeros(len(indices), dtype=bool)
    if not found.all():
        missing = indices[~found]
        raise ValueError(
            f"{len(missing)} frames of the previous FixedER buffer (e.g. {missing[:3].tolist()}) are not in "
            "the past data any more; the past frames must not change between boundaries."
        )
    return order[at].astype(np.int64)


def _fixed_allocation(
    budget: Budget, task: int, n_frames: int, n_episodes: int, total_tasks: int | None
) -> tuple[int, str]:
    """(allocation, "frames" | "episodes") of one past task under FixedER.

    ``fraction`` budgets are per task (fraction x that task's frames). ``frames`` / ``episodes`` budgets
    are a run total, split evenly over the ``total_tasks - 1`` tasks that will be past at the last
    boundary; the remainder goes one unit each to the earliest tasks so the full buffer sums exactly to
    the budget (up to the last episode's overshoot for ``frames``).
    """
    if budget.unit == "fraction":
        return ceil_count(budget.value * n_frames), "frames"
    if total_tasks is None or total_tasks < 2:
        raise ValueError(
            f"sampler 'fixed' with a {budget.unit} budget splits it over the past tasks of the whole run: "
            f"pass total_tasks (the number of tasks in --continual.tasks, >= 2); got {total_tasks!r}."
        )
    if task >= total_tasks - 1:
        raise ValueError(f"past task {task} is not before the last task of a {total_tasks}-task run.")
    base, extra = divmod(int(budget.value), total_tasks - 1)
    return base + (1 if task < extra else 0), budget.unit


def _fixed_task(past: PastData, task: int, budget: Budget, seed: int, total_tasks: int | None) -> np.ndarray:
    """Positions of task ``task``'s FixedER episodes: whole episodes in a (seed, task)-seeded order."""
    pos = np.flatnonzero(past.task_ids == task)
    episodes = np.unique(past.episode_ids[pos])
    alloc, unit = _fixed_allocation(budget, task, len(pos), len(episodes), total_tasks)
    if alloc == 0:
        return np.zeros(0, dtype=np.int64)
    available = len(pos) if unit == "frames" else len(episodes)
    if alloc > available:
        raise ValueError(
            f"budget {alloc} {unit} for past task {task} > its {available} {unit} ({budget.describe()}); "
            "lower --continual.buffer.budget."
        )
    order = np.random.default_rng([seed, task, RNG_FIXED]).permutation(episodes)
    # Frames of each episode, in global index order (one lexsort, then split at episode changes).
    pos = pos[np.lexsort((past.indices[pos], past.episode_ids[pos]))]
    starts = np.flatnonzero(np.diff(past.episode_ids[pos])) + 1
    by_episode = {int(past.episode_ids[chunk[0]]): chunk for chunk in np.split(pos, starts)}
    if unit == "episodes":
        chosen = order[:alloc]
    else:
        # Whole episodes until the allocation is reached: the last one may overshoot it (FixedER never
        # cuts an episode), and a positive allocation always gets at least one episode.
        lengths = np.array([len(by_episode[int(e)]) for e in order])
        n_ep = int(np.searchsorted(np.cumsum(lengths), alloc) + 1)
        chosen = order[:n_ep]
    return np.concatenate([by_episode[int(e)] for e in chosen])


def _build_fixed(
    past: PastData,
    budget: Budget,
    *,
    seed: int,
    task_index: int,
    previous: BufferManifest | None,
    total_tasks: int | None,
) -> BufferManifest:
    kept = np.zeros(0, dtype=np.int64)
    sampled_tasks: list[int] = []
    if previous is not None:
        if previous.sampler != "fixed":
            raise ValueError(
                f"previous manifest was built by {previous.sampler!r}; FixedER extends a 'fixed' one."
            )
        if int(previous.seed) != seed or previous.budget != budget:
            raise ValueError(
                f"previous FixedER manifest used seed {previous.seed} and budget {previous.budget.describe()}, "
                f"this boundary uses seed {seed} and {budget.describe()}; a run keeps both fixed."
            )
        if previous.task_index >= task_index:
            raise ValueError(
                f"previous manifest is from boundary {previous.task_index}, not before boundary {task_index}."
            )
        kept = _positions_of(past, previous.indices)
        sampled_tasks = [
            int(t) for t in previous.meta.get("sampled_tasks", np.unique(previous.task_ids).tolist())
        ]
    new_tasks = [int(t) for t in np.unique(past.task_ids) if int(t) not in set(sampled_tasks)]
    added = [_fixed_task(past, t, budget, seed, total_tasks) for t in new_tasks]
    positions = (
        np.concatenate([np.asarray(kept, dtype=np.int64), *added]) if added or kept else np.zeros(0, np.int64)
    )
    return _manifest(
        past,
        positions,
        ["episode"] * len(positions),
        None,
        sampler="fixed",
        seed=seed,
        task_index=task_index,
        budget=budget,
        meta={"sampled_tasks": sorted(sampled_tasks + new_tasks), "new_tasks": new_tasks},
    )


def build_manifest(
    sampler: str,
    past: PastData,
    budget: Budget,
    *,
    seed: int,
    task_index: int,
    previous: BufferManifest | None = None,
    mining: MiningResult | None = None,
    anchor_share: float = 0.2,
    removal_share: float = 0.1,
    total_tasks: int | None = None,
) -> BufferManifest:
    """Build the replay buffer for training task ``task_index`` from the past frames.

    Args:
        sampler: one of :data:`SAMPLERS`.
        past: every past training frame (tasks ``< task_index``).
        budget: buffer size (see :class:`Budget`); more than the past holds is an error.
        seed: the run seed; with ``task_index`` it fixes every draw.
        task_index: the current task's position in the training order (the boundary).
        previous: the manifest of the previous boundary; FixedER extends it (other samplers redraw).
        mining: the miner's result over ``past`` (``scores`` / ``anchor_indices`` are positions into
            ``past.indices``); required by the mining samplers.
        anchor_share: share of the buffer filled with anchors (``anchor``, ``anchor_no_disagreement``).
        removal_share: share of past frames removed before drawing (``random_minus_anchors``).
        total_tasks: tasks in the run; FixedER needs it for ``frames`` / ``episodes`` budgets.

    An empty past (boundary 0) yields an empty manifest for every sampler.
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler {sampler!r} is unknown; --continual.sampler must be one of {SAMPLERS}.")
    if not isinstance(past, PastData):
        raise ValueError(f"past must be a PastData, got {type(past).__name__}.")
    if not isinstance(budget, Budget):
        raise ValueError(f"budget must be a Budget, got {type(budget).__name__}.")
    seed = _check_int("seed", seed)
    task_index = _check_int("task_index", task_index)
    anchor_share = _check_share("anchor_share", anchor_share)
    removal_share = _check_share("removal_share", removal_share, allow_one=False)
    if len(past) and past.task_ids.max() >= task_index:
        raise ValueError(
            f"past holds frames of task {int(past.task_ids.max())} at boundary task_index={task_index}; "
            "past data must only contain tasks before the current one (no current-task frames)."
        )
    common = {"sampler": sampler, "seed": seed, "task_index": task_index, "budget": budget}
    if sampler == "none" or len(past) == 0:
        return BufferManifest.empty(**common, n_past=len(past))
    if sampler == "fixed":
        manifest = _build_fixed(
            past, budget, seed=seed, task_index=task_index, previous=previous, total_tasks=total_tasks
        )
        logger.info(
            "FixedER buffer at boundary %d: %d frames, tasks %s", task_index, len(manifest), manifest.meta
        )
        return manifest

    n_past = len(past)
    m = budget.resolve_frames(n_past, past.n_episodes)
    all_pos = np.arange(n_past, dtype=np.int64)
    meta: dict[str, Any] = {"n_frames_budget": m}

    if sampler == "gss":
        raise ValueError(
            "sampler 'gss' selects by per-frame gradients, which need the policy: the trainer builds it "
            "(lerobot_anchors.train.baselines.gss_greedy); build_manifest only draws index-level buffers."
        )
    if sampler in ("random", "mir"):
        # MIR keeps a RandER buffer; what it changes is which buffer frames each batch replays.
        rng = np.random.default_rng([seed, task_index, RNG_RANDOM])
        manifest = _manifest(past, _draw(rng, all_pos, m), ["random"] * m, None, meta=meta, **common)
    else:
        assert sampler in MINING_SAMPLERS, sampler
        scores, ranking = _mining_ranking(sampler, mining, n_past)
        if sampler == "random_minus_anchors":
            n_rm = ceil_count(removal_share * n_past)
            removed = ranking[:n_rm]
            pool_mask = np.ones(n_past, dtype=bool)
            pool_mask[removed] = False
            pool = all_pos[pool_mask]
            if m > len(pool):
                raise ValueError(
                    f"budget {m} frames > {len(pool)} past frames left after removing the top {n_rm} anchors; "
                    "lower --continual.buffer.budget or --continual.miner.removal_share."
                )
            rng = np.random.default_rng([seed, task_index, RNG_MINUS_ANCHORS])
            meta["n_removed"] = int(n_rm)
            manifest = _manifest(
                past,
                _draw(rng, pool, m),
                ["random"] * m,
                scores,
                removed=np.sort(removed),
                meta=meta,
                **common,
            )
        else:  # anchor / anchor_no_disagreement
            n_a = min(ceil_count(anchor_share * m), m)
            head = ranking[:n_a]
            pool_mask = np.ones(n_past, dtype=bool)
            pool_mask[head] = False
            rng = np.random.default_rng([seed, task_index, RNG_ANCHOR_FILL])
            fill = _draw(rng, all_pos[pool_mask], m - n_a)
            manifest = _manifest(
                past,
                np.concatenate([head, fill]),
                ["anchor"] * n_a + ["random"] * (m - n_a),
                scores,
                meta=meta,
                **common,
            )
    logger.info(
        "%s buffer at boundary %d: %d frames %s", sampler, task_index, len(manifest), manifest.counts()
    )
    return manifest
