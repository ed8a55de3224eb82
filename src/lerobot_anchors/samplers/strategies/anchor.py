"""``anchor``: AnchorER (the paper's method). ``ceil(anchor_share * M)`` buffer slots hold the top mined
Memory Anchors (old frames whose observations overlap the new task's while the new task asks for other
actions), the rest is RandER over the other past frames."""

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
class AnchorOptions:
    """Options of AnchorER (``--continual.anchor.*``)."""

    # Share of the buffer filled with the top mined anchors; the rest is RandER (paper: 0.1 or 0.2).
    anchor_share: float = 0.2

    def validate(self, prefix: str) -> None:
        check_share(f"{prefix}.anchor_share", self.anchor_share, allow_zero=True)


def anchor_buffer(b: Boundary, name: str, anchor_share: float, *, skip_expected: bool) -> BufferManifest:
    """Top anchors first, then a RandER fill over the remaining past frames."""
    n_past = len(b.past)
    m = b.budget.resolve_frames(n_past, b.past.n_episodes)
    scores, ranking = mining_ranking(name, b.mining, n_past, skip_expected=skip_expected)
    n_a = min(ceil_count(anchor_share * m), m)
    head = ranking[:n_a]
    pool_mask = np.ones(n_past, dtype=bool)
    pool_mask[head] = False
    rng = task_rng(b.seed, b.task_index, RngPurpose.ANCHOR_FILL)
    fill = draw(rng, np.arange(n_past, dtype=np.int64)[pool_mask], m - n_a)
    return make_manifest(
        b,
        name,
        np.concatenate([head, fill]),
        [Reason.ANCHOR] * n_a + [Reason.RANDOM] * (m - n_a),
        scores,
        meta={"n_frames_budget": m},
    )


class AnchorER(ReplayStrategy):
    name = "anchor"
    summary = "AnchorER: the top mined Memory Anchors (anchor_share of the buffer) plus a RandER fill"
    Options = AnchorOptions
    needs_adapter = True
    needs_mining = True

    def build(self, b: Boundary) -> BufferManifest:
        return anchor_buffer(b, self.name, self.options.anchor_share, skip_expected=False)
