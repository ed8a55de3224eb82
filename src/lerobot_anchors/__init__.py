"""lerobot-anchors: continual learning for LeRobot policies with Memory Anchors (AnchorER).

This top-level module is imported by *every* LeRobot command (through the plugin shim), so it stays
light: the public API is resolved lazily on first attribute access.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "mine_anchors": ("lerobot_anchors.anchors.miner", "mine_anchors"),
    "MiningResult": ("lerobot_anchors.anchors.miner", "MiningResult"),
    "ContinualConfig": ("lerobot_anchors.config", "ContinualConfig"),
    "make_adapter": ("lerobot_anchors.adapters", "make_adapter"),
    "build_manifest": ("lerobot_anchors.samplers", "build_manifest"),
    "BufferManifest": ("lerobot_anchors.samplers", "BufferManifest"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'lerobot_anchors' has no attribute {name!r}")
