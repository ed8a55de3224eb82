"""``fixed``: FixedER (LIBERO's ER): each past task's share of the buffer is drawn once, when the task
ends, and kept for the rest of the run (never resampled), in frames never more than RandER's buffer of
the same budget.

The budget is counted in frames, as RandER's (before, whole episodes made FixedER about twice RandER's
buffer at a 1 % budget: one ~15-frame episode a task against RandER's 7-8 frames):

* ``fraction`` ``f``: task ``j`` keeps ``ceil(f * N_0..j) - ceil(f * N_0..j-1)`` frames (``N``: the frame
  counts of the tasks in training order), so at every boundary the buffer holds exactly RandER's
  ``ceil(f * N_past)`` frames.
* ``frames`` ``B``: a run total, split evenly over the ``total_tasks - 1`` tasks that will be past at the
  last boundary (the remainder one frame each to the earliest tasks): the buffer grows to exactly
  RandER's ``B`` at the last boundary and holds less before (RandER holds ``B`` from the first; a kept
  share cannot be both equal early and kept later).
* ``episodes`` ``K``: ``K`` split the same way into episode counts ``k_j``; task ``j`` keeps ``k_j`` of its
  mean episode length in frames, capped so that the buffer never holds more than RandER's frame count at
  the boundary where ``j`` ends.

Within a task (correlated, episode-level): its episodes are put in one order seeded by (seed, task), each
with a seeded centre frame; a share of ``q`` frames is the first whole episodes of that order while they
fit, then one contiguous window of the next episode, grown around its centre to the frames left.

The buffer is a pure function of (seed, past frames, budget, total_tasks); ``previous`` (this strategy's
manifest of the boundary before) is only checked against it: it must be the head of the new one.
"""

from __future__ import annotations

import numpy as np

from lerobot_anchors.samplers.budget import Budget, ceil_count
from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.past import PastData
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy, make_manifest
from lerobot_anchors.utils import RngPurpose, task_rng


def fixed_shares(
    budget: Budget, task_frames: list[int], task_episodes: list[int], total_tasks: int | None
) -> list[tuple[int, str]]:
    """(frames, why) of each past task (in training order) in a FixedER buffer; see the module docstring.

    A task's share depends only on the tasks up to it, so it never changes once the task has ended.

    Raises:
        ValueError: a ``frames`` / ``episodes`` budget without ``total_tasks``, or a task too small for
            its share (naming the task and the flag to lower).
    """
    n = len(task_frames)
    if budget.unit == "fraction":
        cum = np.concatenate([[0], np.cumsum(np.asarray(task_frames, dtype=np.int64))])
        bounds = [ceil_count(budget.value * int(c)) for c in cum]
        return [(bounds[j + 1] - bounds[j], "fraction of the cumulative past frames") for j in range(n)]
    if total_tasks is None or total_tasks < 2:
        raise ValueError(
            f"sampler 'fixed' with a {budget.unit} budget splits it over the past tasks of the whole run: "
            f"pass total_tasks (the number of tasks in --continual.tasks, >= 2); got {total_tasks!r}."
        )
    if n > total_tasks - 1:
        raise ValueError(f"past task {n - 1} is not before the last task of a {total_tasks}-task run.")
    base, extra = divmod(int(budget.value), total_tasks - 1)
    alloc = [base + (1 if j < extra else 0) for j in range(n)]
    out: list[tuple[int, str]] = []
    held = 0
    for j, (k, n_j, e_j) in enumerate(zip(alloc, task_frames, task_episodes)):
        available = n_j if budget.unit == "frames" else e_j
        if k > available:
            raise ValueError(
                f"budget {k} {budget.unit} for past task {j} > its {available} {budget.unit} "
                f"({budget.describe()}); lower --continual.buffer.budget."
            )
        if budget.unit == "frames":
            out.append((k, f"{k} of the run's {int(budget.value)} frames"))
        else:
            q = k * n_j // e_j if e_j else 0  # k episodes of the task's mean length
            # never more than RandER's frame count at the boundary where task j ends
            n_cum, e_cum = sum(task_frames[: j + 1]), sum(task_episodes[: j + 1])
            rander = min(n_cum, ceil_count(budget.value * n_cum / e_cum)) if e_cum else 0
            q = max(0, min(q, rander - held))
            out.append((q, f"{k} episodes of the task's mean length, capped at RandER's count"))
        held += out[-1][0]
    return out


def _centre_out(length: int, centre: int) -> np.ndarray:
    """Frame offsets ``0..length-1`` ordered outwards from ``centre`` (left first): every prefix of this
    order is one contiguous window around the centre, clipped at the episode's ends."""
    offsets = np.arange(length)
    return offsets[np.lexsort((offsets > centre, np.abs(offsets - centre)))]


def task_order(past: PastData, task: int, seed: int) -> list[np.ndarray]:
    """Task ``task``'s FixedER order: its episodes (as past positions, centre-out) in a seeded order.

    Drawn from ``task_rng(seed, task, FIXED_EPISODES)`` (the episode permutation first, then one centre
    frame per episode), so it depends on (seed, task, the task's frames) only, never on the boundary.
    """
    pos = np.flatnonzero(past.task_ids == task)
    # Frames of each episode, in global index order (one lexsort, then split at episode changes).
    pos = pos[np.lexsort((past.indices[pos], past.episode_ids[pos]))]
    starts = np.flatnonzero(np.diff(past.episode_ids[pos])) + 1
    by_episode = {int(past.episode_ids[chunk[0]]): chunk for chunk in np.split(pos, starts)} if len(pos) else {}
    rng = task_rng(seed, task, RngPurpose.FIXED_EPISODES)
    order = rng.permutation(np.asarray(sorted(by_episode), dtype=np.int64))
    centres = [int(rng.integers(0, len(by_episode[int(e)]))) for e in order]
    return [by_episode[int(e)][_centre_out(len(by_episode[int(e)]), c)] for e, c in zip(order, centres)]


def take_share(episodes: list[np.ndarray], share: int) -> tuple[np.ndarray, int, int]:
    """(positions, whole episodes, partial episodes) of the first ``share`` frames of a task's order:
    whole episodes while they fit, then a contiguous window of the next; each episode in time order."""
    out: list[np.ndarray] = []
    left, whole, partial = int(share), 0, 0
    for ep in episodes:
        if left <= 0:
            break
        part = ep[: min(left, len(ep))]
        whole, partial = (whole + 1, partial) if len(part) == len(ep) else (whole, partial + 1)
        out.append(np.sort(part))
        left -= len(part)
    if left > 0:
        raise ValueError(f"a FixedER share of {share} frames > the task's {share - left} frames.")
    return (np.concatenate(out) if out else np.zeros(0, dtype=np.int64)), whole, partial


def _check_previous(b: Boundary, name: str, past: PastData, positions: np.ndarray) -> None:
    """The previous FixedER manifest must be this rule's buffer of an earlier boundary of the same run,
    i.e. the head of this one (every task's share was drawn once and is kept)."""
    previous = b.previous
    if previous is None:
        return
    if previous.sampler != name:
        raise ValueError(f"previous manifest was built by {previous.sampler!r}; FixedER extends a 'fixed' one.")
    if int(previous.seed) != b.seed or previous.budget != b.budget:
        raise ValueError(
            f"previous FixedER manifest used seed {previous.seed} and budget {previous.budget.describe()}, "
            f"this boundary uses seed {b.seed} and {b.budget.describe()}; a run keeps both fixed."
        )
    if previous.task_index >= b.task_index:
        raise ValueError(
            f"previous manifest is from boundary {previous.task_index}, not before boundary {b.task_index}."
        )
    try:
        prev_pos = past.positions_of(previous.indices)
    except KeyError as e:
        raise ValueError(
            f"{e.args[0]} of the previous FixedER buffer are not in the past data any more; the past "
            "frames must not change between boundaries."
        ) from None
    if not np.array_equal(prev_pos, positions[: len(prev_pos)]):
        raise ValueError(
            "the previous FixedER buffer is not the head of this boundary's (a buffer from another FixedER "
            "rule, e.g. an older lerobot-anchors, or other total_tasks); rebuild the run's buffers from "
            "its first boundary."
        )


def _task_sizes(past: PastData) -> tuple[list[int], list[int], list[int]]:
    """(past tasks in training order, their frame counts, their episode counts)."""
    tasks = [int(t) for t in np.unique(past.task_ids)]
    frames = [int((past.task_ids == t).sum()) for t in tasks]
    episodes = [len(np.unique(past.episode_ids[past.task_ids == t])) for t in tasks]
    return tasks, frames, episodes


class FixedER(ReplayStrategy):
    name = "fixed"
    summary = (
        "FixedER: each past task's share drawn once and kept (whole episodes, then one contiguous window), "
        "never more frames than RandER's buffer"
    )

    def check_boundary(self, past, budget, total_tasks) -> None:
        _, frames, episodes = _task_sizes(past)
        fixed_shares(budget, frames, episodes, total_tasks)

    def build(self, b: Boundary) -> BufferManifest:
        past = b.past
        tasks, frames, episodes = _task_sizes(past)
        shares = fixed_shares(b.budget, frames, episodes, b.total_tasks)
        chosen: list[np.ndarray] = []
        detail: dict[str, dict] = {}
        for t, (q, why) in zip(tasks, shares):
            part, whole, partial = take_share(task_order(past, t, b.seed), q)
            chosen.append(part)
            detail[str(t)] = {"frames": int(q), "whole_episodes": whole, "partial_episodes": partial, "share": why}
        positions = np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)
        _check_previous(b, self.name, past, positions)
        prev = b.previous
        sampled = [int(t) for t in prev.meta.get("sampled_tasks", np.unique(prev.task_ids).tolist())] if prev else []
        return make_manifest(
            b,
            self.name,
            positions,
            [Reason.EPISODE] * len(positions),
            meta={
                "n_frames_budget": int(len(positions)),
                "per_task": detail,
                "sampled_tasks": tasks,
                "new_tasks": [t for t in tasks if t not in set(sampled)],
            },
        )
