"""``build_manifest``: the replay buffer of one task boundary, for any registered strategy.

At boundary ``task_index = n`` the current task is ``n`` and the past is every *training* frame of tasks
``0 .. n-1`` (held-out episodes excluded), given as a :class:`~lerobot_anchors.samplers.past.PastData`.
The strategy (see :mod:`lerobot_anchors.samplers.registry`) turns that past, a
:class:`~lerobot_anchors.samplers.budget.Budget` and whatever it needs (a mining result, the policy) into a
:class:`~lerobot_anchors.samplers.manifest.BufferManifest`.

Randomness is derived from ``np.random.default_rng([seed, task_index, purpose])`` (FixedER: each past
task instead of ``task_index``), so every rank and every rerun builds the same buffer.
"""

from __future__ import annotations

import logging
from dataclasses import fields
from typing import TYPE_CHECKING, Any

from lerobot_anchors.samplers.budget import Budget
from lerobot_anchors.samplers.manifest import BufferManifest
from lerobot_anchors.samplers.past import PastData
from lerobot_anchors.samplers.registry import get_strategy
from lerobot_anchors.samplers.strategies.base import Boundary, PolicyTools, ReplayStrategy

if TYPE_CHECKING:
    from lerobot_anchors.anchors.miner import MiningResult

logger = logging.getLogger(__name__)


def _check_int(name: str, value: Any, lo: int = 0) -> int:
    if isinstance(value, bool) or int(value) != value or value < lo:
        raise ValueError(f"{name}={value!r} must be an integer >= {lo}.")
    return int(value)


def build_boundary(strategy: ReplayStrategy, b: Boundary) -> BufferManifest:
    """Run ``strategy.build`` after the checks every strategy relies on."""
    if not isinstance(b.past, PastData):
        raise ValueError(f"past must be a PastData, got {type(b.past).__name__}.")
    if not isinstance(b.budget, Budget):
        raise ValueError(f"budget must be a Budget, got {type(b.budget).__name__}.")
    b.seed = _check_int("seed", b.seed)
    b.task_index = _check_int("task_index", b.task_index)
    past = b.past
    if len(past) and past.task_ids.max() >= b.task_index:
        raise ValueError(
            f"past holds frames of task {int(past.task_ids.max())} at boundary task_index={b.task_index}; "
            "past data must only contain tasks before the current one (no current-task frames)."
        )
    if not strategy.replays or len(past) == 0:
        return BufferManifest.empty(
            sampler=strategy.name, seed=b.seed, task_index=b.task_index, budget=b.budget, n_past=len(past)
        )
    manifest = strategy.build(b)
    if b.batch_size is not None and b.replay_share is not None:
        plan = strategy.replay_plan(int(b.batch_size), float(b.replay_share), len(manifest))
        manifest.meta["replay_plan"] = plan.to_dict()
    logger.info(
        "%s buffer at boundary %d: %d frames %s", strategy.name, b.task_index, len(manifest), manifest.counts()
    )
    return manifest


def build_manifest(
    sampler: str,
    past: PastData,
    budget: Budget,
    *,
    seed: int,
    task_index: int,
    previous: BufferManifest | None = None,
    mining: MiningResult | None = None,
    total_tasks: int | None = None,
    tools: PolicyTools | None = None,
    batch_size: int | None = None,
    replay_share: float | None = None,
    **options: Any,
) -> BufferManifest:
    """Build the replay buffer for training task ``task_index`` from the past frames.

    Args:
        sampler: a registered strategy name (``--continual.sampler``).
        past: every past training frame (tasks ``< task_index``).
        budget: buffer size (see :class:`Budget`); more than the past holds is an error.
        seed: the run seed; with ``task_index`` it fixes every draw.
        task_index: the current task's position in the training order (the boundary).
        previous: this strategy's manifest of the previous boundary (GSS extends it, FixedER checks it).
        mining: the miner's result over ``past`` (``scores`` / ``anchor_indices`` are positions into
            ``past.indices``); required by the mining strategies.
        total_tasks: tasks in the run (for strategies that plan over the whole run; the built-ins do not
            need it).
        tools: the policy, for strategies that need it (GSS).
        batch_size / replay_share: the training batch and ``--continual.replay_share``; with both, the
            manifest records the strategy's replay plan (``meta["replay_plan"]``).
        **options: fields of the strategy's options dataclass (e.g. ``anchor_share=0.1`` for ``anchor``).

    An empty past (boundary 0) yields an empty manifest for every strategy.
    """
    try:
        cls = get_strategy(sampler)
    except KeyError as e:
        raise ValueError(str(e.args[0])) from None
    allowed = {f.name for f in fields(cls.Options)}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(
            f"sampler {sampler!r} has no option(s) {unknown}; its options are {sorted(allowed) or 'none'}."
        )
    opts = cls.Options(**options)
    try:
        opts.validate(f"continual.{sampler}")
    except ValueError as e:
        raise ValueError(str(e)) from None
    b = Boundary(
        past=past,
        budget=budget,
        seed=seed,
        task_index=task_index,
        total_tasks=total_tasks,
        previous=previous,
        mining=mining,
        tools=tools,
        batch_size=batch_size,
        replay_share=replay_share,
    )
    return build_boundary(cls(opts), b)
