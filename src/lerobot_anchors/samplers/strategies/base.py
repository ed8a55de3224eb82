"""What every replay strategy is: an options dataclass and two hooks, behind the registry.

A strategy answers two questions (Avalanche keeps them apart too: storage policy vs. replay plugin):

1. **What does the buffer store at a task boundary?** :meth:`ReplayStrategy.build` turns a
   :class:`Boundary` (the past frames, the budget, the seed, the previous buffer, and whatever the strategy
   declared it needs: a mining result, the policy) into a :class:`~lerobot_anchors.samplers.manifest.BufferManifest`.
2. **What does each step replay from it?** Optional. By default batch ``b`` replays the buffer frames that
   :class:`~lerobot_anchors.samplers.batch.ReplayBatchSampler` draws (a pure function of seed, task, b).
   A strategy that chooses per step (MIR) widens the draw with :meth:`ReplayStrategy.replay_plan` and picks
   from it in :meth:`ReplayStrategy.select_replay`.

A strategy declares what it needs with class attributes (``needs_adapter``, ``needs_mining``,
``mining_skips_disagreement``) and the trainer provides exactly that; the trainer never branches on a
strategy's name. Strategies know nothing of CLIs or of training: they get plain arrays and callables.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from lerobot_anchors.samplers.budget import Budget
from lerobot_anchors.samplers.manifest import BufferManifest
from lerobot_anchors.samplers.past import PastData

if TYPE_CHECKING:
    from lerobot_anchors.anchors.miner import MiningResult


@dataclass
class NoOptions:
    """A strategy without options of its own."""

    def validate(self, prefix: str) -> None:  # noqa: D102 - nothing to check
        return None


@dataclass
class PolicyTools:
    """What a strategy that needs the policy gets: its adapter, the module, and a batch builder.

    ``batch_fn(indices)`` returns the LeRobot-preprocessed batch of those global frames (with their
    delta-timestamp windows), exactly what a training step would see.
    """

    adapter: Any
    module: Any
    batch_fn: Callable[[np.ndarray], dict]


@dataclass
class Boundary:
    """Everything a strategy may use to build the buffer of boundary ``task_index``."""

    past: PastData
    budget: Budget
    seed: int
    task_index: int
    total_tasks: int | None = None
    # This strategy's own manifest from the previous boundary (GSS extends it, FixedER checks it), else None.
    previous: BufferManifest | None = None
    # The miner's result over ``past`` (positions into past.indices), when the strategy needs mining.
    mining: MiningResult | None = None
    # The policy (adapter, module, batch builder), when the strategy needs it.
    tools: PolicyTools | None = None
    # The training batch size and --continual.replay_share, when known: the manifest then records the
    # strategy's replay plan for this buffer (meta["replay_plan"]: how many frames each batch replays and
    # how they are chosen, e.g. that MIR cannot select from a buffer no larger than its replay part).
    batch_size: int | None = None
    replay_share: float | None = None


@dataclass(frozen=True)
class ReplayPlan:
    """How the batch sampler draws for one task: ``batch_size`` frames of which ``replay_share`` replay.

    ``n_current`` / ``n_replay`` are what a training batch finally holds; when ``selects`` is true the
    sampler draws more replay candidates than ``n_replay`` and :meth:`ReplayStrategy.select_replay`
    keeps ``n_replay`` of them.
    """

    batch_size: int
    replay_share: float
    n_current: int
    n_replay: int
    selects: bool = False
    #: How the replay part is chosen, as a short code for manifests and study tables (``as_drawn`` by
    #: default; MIR: ``mir_selects``, ``mir_candidates_capped`` or ``mir_no_selection``).
    selection: str = "as_drawn"
    #: One sentence saying what the plan does, e.g. why a selecting strategy cannot select.
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form, recorded in the manifest's ``meta["replay_plan"]`` when the batch is known."""
        return {
            "batch_size": int(self.batch_size),
            "replay_share": float(self.replay_share),
            "n_current": int(self.n_current),
            "n_replay": int(self.n_replay),
            "selects": bool(self.selects),
            "selection": self.selection,
            "note": self.note,
        }


@dataclass
class StepReplay:
    """One step's draw, for strategies that select per step."""

    task_index: int
    batch_index: int
    seed: int
    current: np.ndarray  # global indices of the current-task part
    candidates: np.ndarray  # global indices of the replay candidates
    n_select: int
    lr: float
    tools: PolicyTools


class ReplayStrategy:
    """Base class of a replay strategy. Subclass it in one module and register it (see registry)."""

    #: ``--continual.sampler=<name>``; its options are ``--continual.<name>.*``.
    name: ClassVar[str] = ""
    #: One line for ``--help`` and the docs.
    summary: ClassVar[str] = ""
    #: The options dataclass (draccus), or :class:`NoOptions`.
    Options: ClassVar[type] = NoOptions
    #: Needs the policy (an adapter for its type) to build the buffer or to select per step.
    needs_adapter: ClassVar[bool] = False
    #: Needs a Memory Anchor mining result over the past at each boundary.
    needs_mining: ClassVar[bool] = False
    #: The mining it needs skips step 2 (action disagreement): the no-disagreement ablation.
    mining_skips_disagreement: ClassVar[bool] = False
    #: Anchor concentration is measured over the buffer frames replayed most (MIR), not the whole buffer.
    concentration_from_replay_counts: ClassVar[bool] = False
    #: False only for ``none`` and ``joint``: no buffer, nothing replayed, no buffer flags apply.
    replays: ClassVar[bool] = True
    #: True only for ``joint``: the trainer trains once on every task's data (steps_per_task x tasks)
    #: instead of task by task, and evaluates that one policy on every task.
    trains_jointly: ClassVar[bool] = False

    def __init__(self, options: Any | None = None) -> None:
        self.options = options if options is not None else self.Options()

    # -- configuration ------------------------------------------------------------------------------

    def validate(self) -> None:
        """Check this strategy's options; raise ContinualConfigError naming ``--continual.<name>.<field>``."""
        self.options.validate(f"continual.{self.name}")

    def own(self, manifest: BufferManifest | None) -> BufferManifest | None:
        """``manifest`` if this strategy built it, else None: a strategy extends only its own buffers
        (task 0's buffer is always the empty ``none`` one, and a buffer source's is not a strategy's)."""
        return manifest if manifest is not None and manifest.sampler == self.name else None

    @classmethod
    def option_fields(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls.Options))

    def check_boundary(self, past: PastData, budget: Budget, total_tasks: int | None) -> None:
        """Raise ValueError if ``budget`` cannot be met at a boundary with this past (called for every
        boundary before any training, so a too-large budget fails in seconds, not after task 0)."""
        budget.resolve_frames(len(past), past.n_episodes)

    # -- hook 1: what the buffer stores ---------------------------------------------------------------

    def build(self, b: Boundary) -> BufferManifest:
        raise NotImplementedError

    # -- hook 2 (optional): what each step replays ----------------------------------------------------

    def replay_plan(self, batch_size: int, replay_share: float, buffer_size: int) -> ReplayPlan:
        """How each batch is drawn. The default, which every strategy's replay count must equal (the same
        share of each batch for every baseline): ``round(replay_share * batch_size)`` replay frames
        (half up; none from an empty buffer), drawn by the batch sampler."""
        n_replay = 0 if buffer_size == 0 else min(batch_size, math.floor(replay_share * batch_size + 0.5))
        return ReplayPlan(
            batch_size,
            replay_share,
            batch_size - n_replay,
            n_replay,
            note=f"{n_replay} of {batch_size} frames per batch replay the {buffer_size}-frame buffer as drawn",
        )

    def select_replay(self, step: StepReplay) -> np.ndarray:
        """Global indices of the replay frames this step trains on (default: the candidates as drawn)."""
        return step.candidates


# ----------------------------------------------------------------------------------------------------
# Shared building blocks of the index-level strategies
# ----------------------------------------------------------------------------------------------------


def draw(rng: np.random.Generator, pool: np.ndarray, m: int) -> np.ndarray:
    """``m`` distinct entries of ``pool`` uniformly at random, returned in ascending order."""
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    return np.sort(pool[rng.choice(len(pool), size=m, replace=False)])


def make_manifest(
    b: Boundary,
    name: str,
    positions: np.ndarray,
    reasons: list[str] | np.ndarray,
    scores: np.ndarray | None = None,
    *,
    removed: np.ndarray | None = None,
    meta: dict[str, Any] | None = None,
    budget: Budget | None = None,
    per_frame_scores: bool = False,
) -> BufferManifest:
    """A manifest of the past frames at ``positions``.

    ``scores`` are per *past* frame (indexed by position) unless ``per_frame_scores``, in which case they
    are already one per buffer frame.
    """
    past = b.past
    positions = np.asarray(positions, dtype=np.int64)
    idx, eps, tasks = past.subset(positions)
    if scores is None:
        sc = np.full(len(positions), np.nan)
    elif per_frame_scores:
        sc = np.asarray(scores, dtype=np.float64)
    else:
        sc = np.asarray(scores, dtype=np.float64)[positions]
    m = BufferManifest(
        indices=idx,
        reasons=np.asarray(reasons, dtype=str),
        scores=sc,
        episode_ids=eps,
        task_ids=tasks,
        sampler=name,
        seed=b.seed,
        task_index=b.task_index,
        budget=budget or b.budget,
        removed_indices=past.indices[removed] if removed is not None else np.zeros(0, dtype=np.int64),
        meta=dict(meta or {}),
    )
    m.meta.setdefault("n_past", len(past))
    m.meta["counts"] = m.counts()
    return m


def mining_ranking(name: str, mining: MiningResult | None, n_past: int, *, skip_expected: bool):
    """The miner's scores and a full ranking of past positions, best anchor first.

    The ranking starts with ``mining.anchor_indices`` (the miner's own order) and continues with the
    remaining positions as the miner ranks them (ascending score, equal scores in the order seeded by
    ``mining.seed``: :func:`lerobot_anchors.anchors.miner.rank_scores`), so a miner called with a small
    ``n_anchors`` still ranks everything, exactly as one called without it.
    """
    if mining is None:
        raise ValueError(
            f"sampler {name!r} needs a MiningResult (mining=mine_anchors(...) over the past frames, in "
            "the order of past.indices)."
        )
    skip = getattr(mining, "skip_disagreement", None)
    if skip is not None and bool(skip) != skip_expected:
        if skip_expected:
            raise ValueError(
                f"sampler {name!r} is the ablation without step 2: mine with "
                "mine_anchors(..., skip_disagreement=True)."
            )
        raise ValueError(
            f"sampler {name!r} got a MiningResult computed with skip_disagreement=True; use "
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
    from lerobot_anchors.anchors.miner import rank_scores

    taken = np.zeros(n_past, dtype=bool)
    taken[head] = True
    order = rank_scores(scores, int(getattr(mining, "seed", 0)))
    return scores, np.concatenate([head, order[~taken[order]]])
