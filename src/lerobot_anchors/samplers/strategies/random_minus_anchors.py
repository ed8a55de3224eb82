"""``random_minus_anchors``: the removal experiment (paper §5.1): RandER after excluding the top
``ceil(removal_share * N_past)`` mined anchors from the pool. If anchors matter, removing them hurts.

The draw is RandER's own (common random numbers): the first ``M`` frames of RandER's permutation of
this (seed, task) (:func:`~lerobot_anchors.samplers.strategies.random.rander_order`) that were not
removed. Every frame of RandER's buffer that is not a removed anchor is kept, and only the removed ones
are replaced (by the next frames of the same permutation), so the paired difference to RandER measures
the removal, not two independent draws."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_anchors.checks import check_share
from lerobot_anchors.samplers.budget import ceil_count
from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.strategies.base import (
    Boundary,
    ReplayStrategy,
    make_manifest,
    mining_ranking,
)
from lerobot_anchors.samplers.strategies.random import first_of_order, rander_order


@dataclass
class RemovalOptions:
    """Options of the removal study (``--continual.random_minus_anchors.*``)."""

    # Share of the past frames (the top anchors) removed from the pool before drawing RandER (paper:
    # 1, 5 and 10 percent).
    removal_share: float = 0.1

    def validate(self, prefix: str) -> None:
        check_share(f"{prefix}.removal_share", self.removal_share, allow_zero=True, allow_one=False)


class RandomMinusAnchors(ReplayStrategy):
    name = "random_minus_anchors"
    summary = "removal study: RandER after removing the top removal_share of past frames as ranked by the miner"
    Options = RemovalOptions
    needs_adapter = True
    needs_mining = True

    def check_boundary(self, past, budget, total_tasks) -> None:
        m = budget.resolve_frames(len(past), past.n_episodes)
        left = len(past) - ceil_count(self.options.removal_share * len(past))
        if m > left:
            raise ValueError(
                f"budget {m} frames > {left} past frames left after removing the top anchors; lower "
                "--continual.buffer.budget or --continual.random_minus_anchors.removal_share."
            )

    def build(self, b: Boundary) -> BufferManifest:
        n_past = len(b.past)
        m = b.budget.resolve_frames(n_past, b.past.n_episodes)
        scores, ranking = mining_ranking(self.name, b.mining, n_past, skip_expected=False)
        n_rm = ceil_count(self.options.removal_share * n_past)
        removed = ranking[:n_rm]
        if m > n_past - n_rm:
            raise ValueError(
                f"budget {m} frames > {n_past - n_rm} past frames left after removing the top {n_rm} "
                "anchors; lower --continual.buffer.budget or --continual.random_minus_anchors.removal_share."
            )
        order = rander_order(b.seed, b.task_index, n_past)
        return make_manifest(
            b,
            self.name,
            first_of_order(order, m, exclude=removed),
            [Reason.RANDOM] * m,
            scores,
            removed=np.sort(removed),
            meta={
                "n_frames_budget": m,
                "n_removed": int(n_rm),
                "draw": "RandER's permutation of this (seed, task) without the removed frames (common random numbers)",
                # How many of RandER's frames the removal replaced (the removed anchors RandER would hold).
                "n_removed_from_rander_buffer": int(np.isin(removed, order[:m]).sum()),
            },
        )
