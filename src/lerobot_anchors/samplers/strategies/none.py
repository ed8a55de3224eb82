"""``none``: sequential fine-tuning, no replay (the lower bound of every table)."""

from __future__ import annotations

from lerobot_anchors.samplers.manifest import BufferManifest
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy


class NoReplay(ReplayStrategy):
    name = "none"
    summary = "no replay: sequential fine-tuning (the forgetting lower bound)"
    replays = False

    def build(self, b: Boundary) -> BufferManifest:
        return BufferManifest.empty(
            sampler=self.name, seed=b.seed, task_index=b.task_index, budget=b.budget, n_past=len(b.past)
        )
