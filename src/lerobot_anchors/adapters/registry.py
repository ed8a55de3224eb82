"""The policy-adapter registry: one :class:`AdapterSpec` per LeRobot policy type, built-in or from a package.

A spec says everything the plugin needs to know about a policy family before it builds anything: the policy
type (``--policy.type``), the adapter class (a ``"module:Class"`` path, imported only when an adapter is
built), the default step-2 rule of the miner (``--continual.miner.disagreement_threshold``) and the Python
modules the adapter needs beyond LeRobot's base install, with the command that installs them.

Built-in specs are :data:`BUILTIN`; another package (e.g. a third-party LeRobot policy plugin) ships the
adapter of its own policy type through the entry-point group :data:`ENTRY_POINT_GROUP`, without any edit
here::

    # pyproject.toml of the other package
    [project.entry-points."lerobot_anchors.adapters"]
    my_policy = "my_package.mining:ADAPTER"      # an AdapterSpec (policy_type="my_policy"), or the class

The entry point's name is the policy type. It may point at an :class:`AdapterSpec` or directly at the
adapter class (then the spec takes the class's ``default_disagreement_threshold``, ``requires`` and
``install`` attributes when it has them, the defaults otherwise). Entry points are loaded one at a time,
when their policy type is asked for, so a broken or heavy third-party module costs nothing to runs that
do not use it; one that fails to load makes :func:`adapter_dependency_error` say so (and which module).
A built-in policy type cannot be taken over (the entry point is ignored with a warning).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from functools import cache, lru_cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from lerobot_anchors.errors import RunError

logger = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "lerobot_anchors.adapters"
DISTRIBUTION = "lerobot_policy_anchors"
#: The miner's step-2 rules (``--continual.miner.disagreement_threshold``) a spec may default to.
STEP2_RULES = ("heldout", "top_share")


@dataclass(frozen=True)
class AdapterSpec:
    """What the plugin knows about one policy type's adapter (nothing here is imported until used).

    Attributes:
        policy_type: LeRobot's policy type name (``--policy.type``, the policy object's ``name``).
        adapter: ``"module:Class"`` of the adapter (a :class:`~lerobot_anchors.adapters.base.PolicyAdapter`,
            built as ``Class(policy)``), or the class itself.
        disagreement_threshold: default step-2 rule when ``--continual.miner.disagreement_threshold`` is
            unset: ``heldout`` (mu + 2 sigma on held-out old-task frames, the paper's rule for policies
            trained from scratch) or ``top_share`` (its VLA setting).
        requires: importable modules the adapter (and its policy) need beyond LeRobot's base install.
        extra: this distribution's extra that installs ``requires`` (built-in adapters).
        install: the command that installs ``requires`` (third-party adapters; overrides ``extra``).
        origin: where the spec came from (``lerobot_anchors`` or ``entry point <value>``), for messages.
    """

    policy_type: str
    adapter: str | type
    disagreement_threshold: str = "heldout"
    requires: tuple[str, ...] = ()
    extra: str | None = None
    install: str | None = None
    origin: str = field(default="lerobot_anchors", compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.policy_type, str) or not self.policy_type:
            raise TypeError(f"AdapterSpec.policy_type must be a non-empty string, got {self.policy_type!r}")
        if self.disagreement_threshold not in STEP2_RULES:
            raise ValueError(
                f"adapter spec for policy type {self.policy_type!r}: disagreement_threshold="
                f"{self.disagreement_threshold!r} must be one of {', '.join(STEP2_RULES)}"
            )
        if isinstance(self.adapter, str) and ":" not in self.adapter:
            raise ValueError(
                f"adapter spec for policy type {self.policy_type!r}: adapter={self.adapter!r} must be "
                "'module:Class' (or the class itself)"
            )
        object.__setattr__(self, "requires", tuple(self.requires))

    @property
    def target(self) -> str:
        """``"module:Class"`` of the adapter."""
        if isinstance(self.adapter, str):
            return self.adapter
        return f"{self.adapter.__module__}:{self.adapter.__qualname__}"

    def install_command(self) -> str:
        """The command that installs :attr:`requires`."""
        if self.install:
            return self.install
        if self.extra:
            return f"pip install '{DISTRIBUTION}[{self.extra}]'"
        return "pip install " + " ".join(self.requires)

    def missing(self) -> list[str]:
        """Modules of :attr:`requires` that cannot be found here (``find_spec``: nothing is imported)."""
        out = []
        for name in self.requires:
            try:
                found = importlib.util.find_spec(name) is not None
            except (ImportError, ValueError):  # a broken or half-removed install counts as missing
                found = False
            if not found:
                out.append(name)
        return out

    def load(self) -> type:
        """The adapter class (imports its module)."""
        if not isinstance(self.adapter, str):
            return self.adapter
        module, cls = self.adapter.split(":")
        return getattr(importlib.import_module(module), cls)


#: The adapters of this distribution, one per policy type.
BUILTIN: dict[str, AdapterSpec] = {
    spec.policy_type: spec
    for spec in (
        # LeRobot's DiffusionPolicy needs diffusers: LeRobot's own `diffusion` extra, an extra here too
        # (not core: diffusers caps huggingface-hub<2, docs/install.md).
        AdapterSpec("diffusion", "lerobot_anchors.adapters.diffusion:DiffusionAdapter", "heldout", ("diffusers",), "diffusion"),
        # The flow-matching VLAs: the paper's VLA setting keeps no validation set (top 10 % by disagreement).
        AdapterSpec("pi0", "lerobot_anchors.adapters.pi0:PI0Adapter", "top_share", ("transformers", "scipy"), "vla"),
        AdapterSpec("pi05", "lerobot_anchors.adapters.pi0:PI05Adapter", "top_share", ("transformers", "scipy"), "vla"),
        AdapterSpec("smolvla", "lerobot_anchors.adapters.smolvla:SmolVLAAdapter", "top_share", ("transformers", "num2words"), "vla"),
    )
}


class AdapterLoadError(RunError):
    """A third-party adapter entry point could not be loaded or is not a valid spec."""


@lru_cache(maxsize=1)
def _entry_points() -> dict[str, EntryPoint]:
    """Entry points of :data:`ENTRY_POINT_GROUP` by policy type (not loaded), built-in names excluded."""
    out: dict[str, EntryPoint] = {}
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (e.name, e.value)):
        if ep.name in BUILTIN:
            logger.warning("policy adapter %r from entry point %s shadows a built-in one; ignored", ep.name, ep.value)
            continue
        if ep.name in out:
            logger.warning("policy adapter %r is declared twice (%s and %s); %s is used", ep.name, out[ep.name].value, ep.value, out[ep.name].value)
            continue
        out[ep.name] = ep
    return out


def _spec_from(name: str, obj: Any, origin: str) -> AdapterSpec:
    if isinstance(obj, AdapterSpec):
        if obj.policy_type != name:
            raise AdapterLoadError(
                f"policy adapter registered as {name!r} from {origin} declares policy_type={obj.policy_type!r}; "
                "the entry point's name must be the policy type"
            )
        return replace(obj, origin=origin)
    if isinstance(obj, type):
        return AdapterSpec(
            name,
            obj,
            getattr(obj, "default_disagreement_threshold", "heldout"),
            tuple(getattr(obj, "requires", ())),
            install=getattr(obj, "install", None),
            origin=origin,
        )
    raise AdapterLoadError(
        f"policy adapter {name!r} from {origin} is neither an AdapterSpec nor an adapter class: {obj!r}"
    )


@cache
def _load_entry_point(name: str) -> AdapterSpec:
    ep = _entry_points()[name]
    origin = f"entry point {ep.value}"
    try:
        obj = ep.load()
    except Exception as e:  # noqa: BLE001 - a broken third-party plugin must not break the others
        raise AdapterLoadError(f"the adapter of policy type {name!r} ({origin}) could not be loaded: {type(e).__name__}: {e}") from e
    return _spec_from(name, obj, origin)


def adapter_types() -> tuple[str, ...]:
    """Every policy type with an adapter: built-ins first, then entry points by name (none is loaded)."""
    return (*BUILTIN, *(n for n in _entry_points() if n not in BUILTIN))


def adapter_spec(policy_type: str | None) -> AdapterSpec | None:
    """The spec of ``policy_type``; None when it has no adapter.

    Raises:
        AdapterLoadError: the type's entry point exists but does not load to a valid spec.
    """
    if not isinstance(policy_type, str):
        return None
    if policy_type in BUILTIN:
        return BUILTIN[policy_type]
    if policy_type in _entry_points():
        return _load_entry_point(policy_type)
    return None


def reload_adapters() -> None:
    """Forget the entry points read so far (after installing a package in a running interpreter)."""
    _entry_points.cache_clear()
    _load_entry_point.cache_clear()


class SpecView(Mapping):
    """A read-only ``{policy type: field of its spec}`` view over every registered adapter.

    Keeps the names other modules import (``ADAPTERS``, ``DEFAULT_DISAGREEMENT_THRESHOLD``,
    ``ADAPTER_REQUIREMENTS``) working as dicts while the registry also holds third-party adapters: keys
    come from :func:`adapter_types` (nothing loaded), a value loads that type's spec.
    """

    def __init__(self, what: str, value) -> None:
        self._what, self._value = what, value

    def __getitem__(self, policy_type: str):
        try:
            spec = adapter_spec(policy_type)
        except AdapterLoadError as e:
            raise KeyError(f"{policy_type!r}: {e}") from None
        if spec is None:
            raise KeyError(policy_type)
        return self._value(spec)

    def __contains__(self, policy_type: object) -> bool:
        return isinstance(policy_type, str) and policy_type in adapter_types()

    def __iter__(self) -> Iterator[str]:
        return iter(adapter_types())

    def __len__(self) -> int:
        return len(adapter_types())

    def __repr__(self) -> str:
        return f"<{self._what}: {', '.join(adapter_types())}>"
