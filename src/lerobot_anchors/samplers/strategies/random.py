"""``random``: RandER, transitions drawn uniformly without replacement from the whole past, redrawn at
every boundary (the paper's main baseline)."""

from __future__ import annotations

import numpy as np

from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy, draw, make_manifest
from lerobot_anchors.utils import RngPurpose, task_rng


def random_buffer(b: Boundary, name: str) -> BufferManifest:
    """The RandER buffer of a boundary (also what MIR stores)."""
    n_past = len(b.past)
    m = b.budget.resolve_frames(n_past, b.past.n_episodes)
    rng = task_rng(b.seed, b.task_index, RngPurpose.RANDOM_DRAW)
    positions = draw(rng, np.arange(n_past, dtype=np.int64), m)
    return make_manifest(b, name, positions, [Reason.RANDOM] * m, meta={"n_frames_budget": m})


class RandER(ReplayStrategy):
    name = "random"
    summary = "RandER: uniform over all past training frames, redrawn at every task boundary"

    def build(self, b: Boundary) -> BufferManifest:
        return random_buffer(b, self.name)
