"""``anchor``: AnchorER (the paper's method). ``ceil(anchor_share * M)`` buffer slots hold the top mined
Memory Anchors (old frames whose observations overlap the new task's while the new task asks for other
actions), the rest is RandER over the other past frames.

The RandER fill reads RandER's own permutation of the past (:func:`~lerobot_anchors.samplers.strategies.
random.rander_order`, common random numbers): it is the first ``M - n_anchors`` non-anchor frames of the
stream RandER takes its ``M`` from, so every fill frame is also in RandER's buffer of the same (seed,
task), and AnchorER differs from RandER only by the anchors and the RandER frames they displaced."""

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
class AnchorOptions:
    """Options of AnchorER (``--continual.anchor.*``)."""

    # Share of the buffer filled with the top mined anchors; the rest is RandER (paper: 0.1 or 0.2).
    anchor_share: float = 0.2

    def validate(self, prefix: str) -> None:
        check_share(f"{prefix}.anchor_share", self.anchor_share, allow_zero=True)


def anchor_buffer(b: Boundary, name: str, anchor_share: float, *, skip_expected: bool) -> BufferManifest:
    """Top anchors first, then RandER's draw of the same (seed, task) with the anchors skipped."""
    n_past = len(b.past)
    m = b.budget.resolve_frames(n_past, b.past.n_episodes)
    scores, ranking = mining_ranking(name, b.mining, n_past, skip_expected=skip_expected)
    n_a = min(ceil_count(anchor_share * m), m)
    head = ranking[:n_a]
    order = rander_order(b.seed, b.task_index, n_past)
    fill = first_of_order(order, m - n_a, exclude=head)
    # What the anchors displaced: RandER's frames of this (seed, task) that AnchorER does not hold.
    displaced = np.setdiff1d(order[:m], np.concatenate([head, fill]))
    return make_manifest(
        b,
        name,
        np.concatenate([head, fill]),
        [Reason.ANCHOR] * n_a + [Reason.RANDOM] * (m - n_a),
        scores,
        meta={
            "n_frames_budget": m,
            "fill": "RandER's permutation of this (seed, task) without the anchors (common random numbers)",
            "n_anchors_in_rander_buffer": int(np.isin(head, order[:m]).sum()),
            "displaced_rander_indices": b.past.indices[displaced].tolist(),
        },
    )


class AnchorER(ReplayStrategy):
    name = "anchor"
    summary = "AnchorER: the top mined Memory Anchors (anchor_share of the buffer) plus a RandER fill"
    Options = AnchorOptions
    needs_adapter = True
    needs_mining = True

    def build(self, b: Boundary) -> BufferManifest:
        return anchor_buffer(b, self.name, self.options.anchor_share, skip_expected=False)
