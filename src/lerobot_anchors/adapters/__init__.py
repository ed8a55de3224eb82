"""Policy adapters: the only code that touches a policy's internals.

``make_adapter(policy)`` picks the adapter from the policy's LeRobot type name (``policy.name``, e.g.
``"diffusion"``). Adapters for other families register themselves in ``ADAPTERS`` (name -> dotted path
of the class), which keeps this module light: nothing heavy is imported until an adapter is built.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .base import AdapterBase, GeneratorLike, PolicyAdapter, check_level, chunk_disagreement, unwrap_policy

if TYPE_CHECKING:
    from torch import nn

#: LeRobot policy type name -> "module:Class" of its adapter.
ADAPTERS: dict[str, str] = {
    "diffusion": "lerobot_anchors.adapters.diffusion:DiffusionAdapter",
}

__all__ = [
    "ADAPTERS",
    "AdapterBase",
    "DiffusionAdapter",
    "GeneratorLike",
    "PolicyAdapter",
    "check_level",
    "chunk_disagreement",
    "encode_frames",
    "make_adapter",
    "unwrap_policy",
]


def make_adapter(policy: nn.Module) -> PolicyAdapter:
    """Return the adapter for ``policy`` (accelerate/DDP/compile wrappers are unwrapped first).

    Raises:
        TypeError: the policy type has no adapter; the message lists the supported types.
    """
    inner = unwrap_policy(policy)
    name = getattr(inner, "name", None)
    if not isinstance(name, str) or name not in ADAPTERS:
        supported = ", ".join(sorted(ADAPTERS))
        raise TypeError(
            f"no policy adapter for {type(inner).__name__} (policy type {name!r}); supported policy types: "
            f"{supported}. Pass a LeRobot policy of one of these types (e.g. --policy.type=diffusion)"
        )
    module, cls = ADAPTERS[name].split(":")
    return getattr(importlib.import_module(module), cls)(inner)


def __getattr__(name: str) -> Any:
    if name == "DiffusionAdapter":
        from .diffusion import DiffusionAdapter

        return DiffusionAdapter
    if name == "encode_frames":
        from .encode import encode_frames

        return encode_frames
    raise AttributeError(f"module 'lerobot_anchors.adapters' has no attribute {name!r}")
