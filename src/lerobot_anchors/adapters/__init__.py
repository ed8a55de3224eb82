"""Policy adapters: the only code that touches a policy's internals.

``make_adapter(policy)`` picks the adapter from the policy's LeRobot type name (``policy.name``, e.g.
``"diffusion"``) in the adapter registry (:mod:`lerobot_anchors.adapters.registry`): one
:class:`~lerobot_anchors.adapters.registry.AdapterSpec` per policy type (the adapter class as a dotted path,
its default step-2 rule, the modules it needs and how to install them), built in or declared by another
package in the ``lerobot_anchors.adapters`` entry-point group. This module stays light: nothing heavy
(torch policies, transformers, a third-party adapter's module) is imported until an adapter is built.

* ``diffusion``: :class:`~lerobot_anchors.adapters.diffusion.DiffusionAdapter`; needs diffusers, the
  ``[diffusion]`` extra (LeRobot's own ``diffusion`` extra).
* ``pi0``, ``pi05``, ``smolvla``: the flow-matching VLAs (:mod:`lerobot_anchors.adapters.flow`); they need
  the ``[vla]`` extra (LeRobot's ``pi`` and ``smolvla`` extras).

:func:`adapter_dependency_error` says, before any policy is built, what is missing for a policy type.
``ADAPTERS``, ``DEFAULT_DISAGREEMENT_THRESHOLD`` and ``ADAPTER_REQUIREMENTS`` are read-only views of the
registry by policy type (third-party adapters included).
"""

from __future__ import annotations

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
from .registry import (
    ENTRY_POINT_GROUP,
    AdapterLoadError,
    AdapterSpec,
    SpecView,
    adapter_spec,
    adapter_types,
    reload_adapters,
)

if TYPE_CHECKING:
    from torch import nn

#: LeRobot policy type name -> "module:Class" of its adapter.
ADAPTERS: SpecView = SpecView("ADAPTERS", lambda spec: spec.target)

#: Default step-2 rule (``--continual.miner.disagreement_threshold``) per policy type.
#: ``heldout`` (mu + 2 sigma on held-out old-task frames) is the paper's rule for policies trained from
#: scratch; ``top_share`` (the top ``disagreement_top_share`` of the overlap set) is its VLA setting
#: (Appendix "VLA Experiment Details": pi0.5 keeps no validation set, so the top 10 % by disagreement).
DEFAULT_DISAGREEMENT_THRESHOLD: SpecView = SpecView(
    "DEFAULT_DISAGREEMENT_THRESHOLD", lambda spec: spec.disagreement_threshold
)

#: Python modules an adapter's policy type needs beyond LeRobot's base install, and the extra with them.
ADAPTER_REQUIREMENTS: SpecView = SpecView(
    "ADAPTER_REQUIREMENTS", lambda spec: (spec.requires, spec.extra or "")
)

__all__ = [
    "ADAPTERS",
    "ADAPTER_REQUIREMENTS",
    "DEFAULT_DISAGREEMENT_THRESHOLD",
    "ENTRY_POINT_GROUP",
    "AdapterBase",
    "AdapterLoadError",
    "AdapterSpec",
    "DiffusionAdapter",
    "GeneratorLike",
    "adapter_dependency_error",
    "adapter_spec",
    "adapter_types",
    "PolicyAdapter",
    "check_level",
    "chunk_disagreement",
    "deterministic_augmentations",
    "encode_frames",
    "make_adapter",
    "reload_adapters",
    "unwrap_policy",
]


def _supported() -> str:
    return ", ".join(sorted(adapter_types()))


def adapter_dependency_error(policy_type: str) -> str | None:
    """``None`` if ``policy_type`` has an adapter whose dependencies import; otherwise why not, and the fix.

    Cheap (``importlib.util.find_spec``, nothing of the adapter is imported; a third-party spec's module is
    loaded), so config validation can call it before any data is read.
    """
    try:
        spec = adapter_spec(policy_type)
    except AdapterLoadError as e:
        return str(e)
    if spec is None:
        return (
            f"policy type {policy_type!r} has no adapter (the latent/disagreement/per-frame-loss interface "
            f"the mining samplers need); supported policy types: {_supported()}"
        )
    missing = spec.missing()
    if missing:
        return f"policy type {policy_type!r} needs {', '.join(missing)} (not installed): {spec.install_command()}"
    return None


def make_adapter(policy: nn.Module) -> PolicyAdapter:
    """Return the adapter for ``policy`` (accelerate/DDP/compile wrappers are unwrapped first).

    Raises:
        TypeError: the policy type has no adapter; the message lists the supported types.
    """
    inner = unwrap_policy(policy)
    name = getattr(inner, "name", None)
    try:
        spec = adapter_spec(name) if isinstance(name, str) else None
    except AdapterLoadError as e:
        raise TypeError(f"no policy adapter for {type(inner).__name__}: {e}") from e
    if spec is None:
        raise TypeError(
            f"no policy adapter for {type(inner).__name__} (policy type {name!r}); supported policy types: "
            f"{_supported()}. Pass a LeRobot policy of one of these types (e.g. --policy.type=diffusion), or "
            f"install a package that declares an adapter for it (entry-point group {ENTRY_POINT_GROUP!r})"
        )
    return spec.load()(inner)


def __getattr__(name: str) -> Any:
    if name == "DiffusionAdapter":
        from .diffusion import DiffusionAdapter

        return DiffusionAdapter
    if name == "encode_frames":
        from .encode import encode_frames

        return encode_frames
    raise AttributeError(f"module 'lerobot_anchors.adapters' has no attribute {name!r}")
