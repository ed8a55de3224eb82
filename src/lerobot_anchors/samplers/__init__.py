"""Replay budgets, buffer manifests, the replay strategies (registry) and the mixed batch sampler."""

from lerobot_anchors.samplers.batch import ReplayBatchSampler
from lerobot_anchors.samplers.budget import BUDGET_UNITS, Budget
from lerobot_anchors.samplers.build import build_boundary, build_manifest
from lerobot_anchors.samplers.manifest import REASONS, BufferManifest
from lerobot_anchors.samplers.past import PastData
from lerobot_anchors.samplers.registry import get_strategy, make_strategy, strategies, strategy_names

__all__ = [
    "BUDGET_UNITS",
    "REASONS",
    "Budget",
    "BufferManifest",
    "PastData",
    "ReplayBatchSampler",
    "build_boundary",
    "build_manifest",
    "get_strategy",
    "make_strategy",
    "strategies",
    "strategy_names",
]
