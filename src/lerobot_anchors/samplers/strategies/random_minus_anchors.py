"""``random_minus_anchors``: the removal experiment (paper §5.1): RandER after excluding the top
``ceil(removal_share * N_past)`` mined anchors from the pool. If anchors matter, removing them hurts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_anchors.checks import check_share
from lerobot_anchors.samplers.budget import ceil_count
from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.strategies.base import (
    Boundary,
    ReplayStrategy,
    draw,
    make_manifest,
    mining_ranking,
)
from lerobot_anchors.utils import RngPurpose, task_rng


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
        pool_mask = np.ones(n_past, dtype=bool)
        pool_mask[removed] = False
        pool = np.arange(n_past, dtype=np.int64)[pool_mask]
        if m > len(pool):
            raise ValueError(
                f"budget {m} frames > {len(pool)} past frames left after removing the top {n_rm} anchors; "
                "lower --continual.buffer.budget or --continual.random_minus_anchors.removal_share."
            )
        rng = task_rng(b.seed, b.task_index, RngPurpose.MINUS_ANCHORS_DRAW)
        return make_manifest(
            b,
            self.name,
            draw(rng, pool, m),
            [Reason.RANDOM] * m,
            scores,
            removed=np.sort(removed),
            meta={"n_frames_budget": m, "n_removed": int(n_rm)},
        )
