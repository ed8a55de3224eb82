"""The built-in replay strategies, one module each (see :mod:`lerobot_anchors.samplers.registry`)."""

from lerobot_anchors.samplers.strategies.base import (
    Boundary,
    NoOptions,
    PolicyTools,
    ReplayPlan,
    ReplayStrategy,
    StepReplay,
)

__all__ = ["Boundary", "NoOptions", "PolicyTools", "ReplayPlan", "ReplayStrategy", "StepReplay"]
