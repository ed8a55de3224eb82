"""Replay budgets, buffer manifests, the replay samplers and the mixed batch sampler (numpy only)."""

from lerobot_anchors.samplers.batch import ReplayBatchSampler
from lerobot_anchors.samplers.budget import BUDGET_UNITS, Budget
from lerobot_anchors.samplers.build import MINING_SAMPLERS, SAMPLERS, PastData, build_manifest
from lerobot_anchors.samplers.manifest import REASONS, BufferManifest

__all__ = [
    "BUDGET_UNITS",
    "MINING_SAMPLERS",
    "REASONS",
    "SAMPLERS",
    "Budget",
    "BufferManifest",
    "PastData",
    "ReplayBatchSampler",
    "build_manifest",
]
