"""Policy adapters: the only code that touches a policy's internals.

``make_adapter(policy)`` picks the adapter from the policy's LeRobot type name (``policy.name``, e.g.
``"diffusion"``). Adapters register in ``ADAPTERS`` (name -> dotted path of the class), which keeps this
module light: nothing heavy (torch policies, transformers) is imported until an adapter is built.

* ``diffusion``: :class:`~lerobot_anchors.adapters.diffusion.DiffusionAdapter` (LeRobot's base install).
* ``pi0``, ``pi05``, ``smolvla``: the flow-matching VLAs (:mod:`lerobot_anchors.adapters.flow`); they need
  the ``[vla]`` extra (LeRobot's ``pi`` and ``smolvla`` extras). :func:`adapter_dependency_error` says,
  before any policy is built, what is missing for a policy type.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

from .base import (
    AdapterBase,
    GeneratorLike,
    PolicyAdapter,
    check_level,
    chunk_disagreement,
    deterministic_augmentations,
    unwrap_policy,
)

if TYPE_CHECKING:
    from torch import nn

#: LeRobot policy type name -> "module:Class" of its adapter.
ADAPTERS: dict[str, str] = {
    "diffusion": "lerobot_anchors.adapters.diffusion:DiffusionAdapter",
    "pi0": "lerobot_anchors.adapters.pi0:PI0Adapter",
    "pi05": "lerobot_anchors.adapters.pi0:PI05Adapter",
    "smolvla": "lerobot_anchors.adapters.smolvla:SmolVLAAdapter",
}

#: Default step-2 rule (``--continual.miner.disagreement_threshold``) per policy type.
#: ``heldout`` (mu + 2 sigma on held-out old-task frames) is the paper's rule for policies trained from
#: scratch; ``top_share`` (the top ``disagreement_top_share`` of the overlap set) is its VLA setting
#: (Appendix "VLA Experiment Details": pi0.5 keeps no validation set, so the top 10 % by disagreement).
DEFAULT_DISAGREEMENT_THRESHOLD: dict[str, str] = {
    "diffusion": "heldout",
    "pi0": "top_share",
    "pi05": "top_share",
    "smolvla": "top_share",
}

#: Python modules an adapter's policy type needs beyond LeRobot's base install, and the extra with them.
ADAPTER_REQUIREMENTS: dict[str, tuple[tuple[str, ...], str]] = {
    "pi0": (("transformers", "scipy"), "vla"),
    "pi05": (("transformers", "scipy"), "vla"),
    "smolvla": (("transformers", "num2words"), "vla"),
}

__all__ = [
    "ADAPTERS",
    "ADAPTER_REQUIREMENTS",
    "DEFAULT_DISAGREEMENT_THRESHOLD",
    "AdapterBase",
    "DiffusionAdapter",
    "GeneratorLike",
    "adapter_dependency_error",
    "PolicyAdapter",
    "check_level",
    "chunk_disagreement",
    "deterministic_augmentations",
    "encode_frames",
    "make_adapter",
    "unwrap_policy",
]


def adapter_dependency_error(policy_type: str) -> str | None:
    """``None`` if ``policy_type`` has an adapter whose dependencies import; otherwise why not, and the fix.

    Cheap (``importlib.util.find_spec``, nothing is imported), so config validation can call it before any
    data is read.
    """
    if policy_type not in ADAPTERS:
        supported = ", ".join(sorted(ADAPTERS))
        return (
            f"policy type {policy_type!r} has no adapter (the latent/disagreement/per-frame-loss interface "
            f"the mining samplers need); supported policy types: {supported}"
        )
    modules, extra = ADAPTER_REQUIREMENTS.get(policy_type, ((), ""))
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        return (
            f"policy type {policy_type!r} needs {', '.join(missing)} (not installed): "
            f"pip install 'lerobot_policy_anchors[{extra}]'"
        )
    return None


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
