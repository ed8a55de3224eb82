"""``fixed``: FixedER (LIBERO's ER): whole episodes; task ``j``'s episodes are drawn once, when ``j``
ends, and kept for the rest of the run."""

from __future__ import annotations

import numpy as np

from lerobot_anchors.samplers.budget import Budget, ceil_count
from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.past import PastData
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy, make_manifest
from lerobot_anchors.utils import RngPurpose, task_rng


def fixed_allocation(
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
    alloc, unit = fixed_allocation(budget, task, len(pos), len(episodes), total_tasks)
    if alloc == 0:
        return np.zeros(0, dtype=np.int64)
    available = len(pos) if unit == "frames" else len(episodes)
    if alloc > available:
        raise ValueError(
            f"budget {alloc} {unit} for past task {task} > its {available} {unit} ({budget.describe()}); "
            "lower --continual.buffer.budget."
        )
    order = task_rng(seed, task, RngPurpose.FIXED_EPISODES).permutation(episodes)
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


class FixedER(ReplayStrategy):
    name = "fixed"
    summary = "FixedER: whole episodes, drawn once per task when it ends and kept (LIBERO's ER)"

    def check_boundary(self, past, budget, total_tasks) -> None:
        for t in np.unique(past.task_ids):
            pos = np.flatnonzero(past.task_ids == t)
            n_eps = len(np.unique(past.episode_ids[pos]))
            alloc, unit = fixed_allocation(budget, int(t), len(pos), n_eps, total_tasks)
            available = len(pos) if unit == "frames" else n_eps
            if alloc > available:
                raise ValueError(
                    f"budget {alloc} {unit} for past task {int(t)} > its {available} {unit} "
                    f"({budget.describe()}); lower --continual.buffer.budget."
                )

    def build(self, b: Boundary) -> BufferManifest:
        past, previous = b.past, b.previous
        kept = np.zeros(0, dtype=np.int64)
        sampled_tasks: list[int] = []
        if previous is not None:
            if previous.sampler != self.name:
                raise ValueError(
                    f"previous manifest was built by {previous.sampler!r}; FixedER extends a 'fixed' one."
                )
            if int(previous.seed) != b.seed or previous.budget != b.budget:
                raise ValueError(
                    f"previous FixedER manifest used seed {previous.seed} and budget "
                    f"{previous.budget.describe()}, this boundary uses seed {b.seed} and "
                    f"{b.budget.describe()}; a run keeps both fixed."
                )
            if previous.task_index >= b.task_index:
                raise ValueError(
                    f"previous manifest is from boundary {previous.task_index}, not before boundary "
                    f"{b.task_index}."
                )
            try:
                kept = past.positions_of(previous.indices)
            except KeyError as e:
                raise ValueError(
                    f"{e.args[0]} of the previous FixedER buffer are not in the past data any more; the past "
                    "frames must not change between boundaries."
                ) from None
            sampled_tasks = [
                int(t) for t in previous.meta.get("sampled_tasks", np.unique(previous.task_ids).tolist())
            ]
        new_tasks = [int(t) for t in np.unique(past.task_ids) if int(t) not in set(sampled_tasks)]
        added = [_fixed_task(past, t, b.budget, b.seed, b.total_tasks) for t in new_tasks]
        positions = (
            np.concatenate([np.asarray(kept, dtype=np.int64), *added])
            if added or len(kept)
            else np.zeros(0, np.int64)
        )
        return make_manifest(
            b,
            self.name,
            positions,
            [Reason.EPISODE] * len(positions),
            meta={"sampled_tasks": sorted(sampled_tasks + new_tasks), "new_tasks": new_tasks},
        )
