"""The replay-strategy registry: the only place that knows which strategies exist.

Built-in strategies are listed in :data:`BUILTIN` (``name -> "module:Class"``); a user's own package adds
one without forking through the entry-point group :data:`ENTRY_POINT_GROUP`::

    # pyproject.toml of the user's package
    [project.entry-points."lerobot_anchors.strategies"]
    my_strategy = "my_package.my_strategy:MyStrategy"

where ``MyStrategy`` subclasses :class:`~lerobot_anchors.samplers.strategies.base.ReplayStrategy` with
``name = "my_strategy"``. ``--continual.sampler=my_strategy`` then selects it and its options dataclass
appears as ``--continual.my_strategy.*``. Strategy modules must import only light dependencies at module
level (numpy, dataclasses): the registry is loaded when the ``continual`` config class is built.
"""

from __future__ import annotations

import importlib
import logging
from functools import lru_cache
from importlib.metadata import entry_points

from lerobot_anchors.samplers.strategies.base import ReplayStrategy

logger = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "lerobot_anchors.strategies"

#: Built-in strategies in the order ``--help`` lists them.
BUILTIN: dict[str, str] = {
    "none": "lerobot_anchors.samplers.strategies.none:NoReplay",
    "fixed": "lerobot_anchors.samplers.strategies.fixed:FixedER",
    "random": "lerobot_anchors.samplers.strategies.random:RandER",
    "anchor": "lerobot_anchors.samplers.strategies.anchor:AnchorER",
    "random_minus_anchors": "lerobot_anchors.samplers.strategies.random_minus_anchors:RandomMinusAnchors",
    "anchor_no_disagreement": "lerobot_anchors.samplers.strategies.anchor_no_disagreement:AnchorNoDisagreement",
    "mir": "lerobot_anchors.samplers.strategies.mir:MIR",
    "gss": "lerobot_anchors.samplers.strategies.gss:GSS",
    "joint": "lerobot_anchors.samplers.strategies.joint:JointTraining",
}


def _load(target: str) -> type[ReplayStrategy]:
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)


def _check(name: str, cls: object, origin: str) -> type[ReplayStrategy]:
    if not (isinstance(cls, type) and issubclass(cls, ReplayStrategy)):
        raise TypeError(f"replay strategy {name!r} from {origin} is not a ReplayStrategy subclass: {cls!r}")
    if cls.name != name:
        raise TypeError(
            f"replay strategy registered as {name!r} from {origin} declares name={cls.name!r}; they must match."
        )
    if not name.isidentifier():
        raise TypeError(f"replay strategy name {name!r} from {origin} must be a Python identifier.")
    return cls


@lru_cache(maxsize=1)
def strategies() -> dict[str, type[ReplayStrategy]]:
    """Every registered strategy, built-ins first, then entry points in name order."""
    out = {name: _check(name, _load(target), "lerobot_anchors") for name, target in BUILTIN.items()}
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        if ep.name in out:
            logger.warning("replay strategy %r from entry point %s shadows a built-in; ignored", ep.name, ep.value)
            continue
        try:
            out[ep.name] = _check(ep.name, ep.load(), f"entry point {ep.value}")
        except Exception as e:  # noqa: BLE001 - a broken third-party plugin must not break the CLI
            logger.error("could not load replay strategy %r (%s): %s", ep.name, ep.value, e)
    return out


def strategy_names() -> tuple[str, ...]:
    return tuple(strategies())


def get_strategy(name: str) -> type[ReplayStrategy]:
    """The strategy class called ``name``; the error lists the registered names."""
    table = strategies()
    if name not in table:
        raise KeyError(
            f"replay strategy {name!r} is not registered; --continual.sampler must be one of "
            f"{', '.join(table)}."
        )
    return table[name]


def make_strategy(name: str, options: object | None = None) -> ReplayStrategy:
    return get_strategy(name)(options)


def sampler_help() -> str:
    """One line per strategy, for ``--help`` and the docs."""
    return "\n".join(f"{name}: {cls.summary}" for name, cls in strategies().items())
