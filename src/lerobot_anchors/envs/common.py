"""The scripted suites' registry and the validation every suite shares (task lists, choices).

Each suite module (``fetch_goals``, ``metaworld_pairs``) registers a factory here with
:func:`register_suite`, so the dataset generator (``lerobot-anchors-generate --suite=...``) and the LeRobot
``EnvConfig`` types share one way of building a suite. This module imports neither LeRobot nor a simulator:
it is reachable from every LeRobot command through the plugin. The LeRobot side (features, vector envs, the
``make_env`` route of each LeRobot version) is :mod:`lerobot_anchors.envs.lerobot_env`.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover - typing only
    from lerobot_anchors.envs.base import ScriptedSuite

logger = logging.getLogger(__name__)

# Suite name -> factory ``(**kwargs) -> ScriptedSuite``. Keyword arguments are suite specific; every
# factory accepts at least ``tasks: list[str] | None`` (the conditioning vocabulary, None = the suite's
# default task list in canonical order) and ``conditioning: str``.
SUITES: dict[str, Callable[..., ScriptedSuite]] = {}

# Where each known suite registers itself. ``make_suite`` imports the module on first use, so callers
# never have to import a suite module just to populate the registry.
SUITE_MODULES: dict[str, str] = {
    "fetch_goals": "lerobot_anchors.envs.fetch_goals",
    "metaworld_pairs": "lerobot_anchors.envs.metaworld_pairs",
}


class SuiteConfigError(ValueError):
    """A suite, task or option name is invalid; the message lists the allowed values."""


def register_suite(name: str) -> Callable[[Callable[..., ScriptedSuite]], Callable[..., ScriptedSuite]]:
    """Decorator registering a suite factory (a class or a function) under ``name``."""

    def deco(factory: Callable[..., ScriptedSuite]) -> Callable[..., ScriptedSuite]:
        if name in SUITES and SUITES[name] is not factory:
            logger.warning("Suite %r registered twice; the later factory %r wins.", name, factory)
        SUITES[name] = factory
        return factory

    return deco


def available_suites() -> list[str]:
    """Names of the suites that can be built here (known modules that import cleanly, plus any
    suite registered by other code). A suite whose optional extra is missing is still listed: using it
    fails with the install command (``envs/extras.py``)."""
    for name in SUITE_MODULES:
        _ensure_registered(name, quiet=True)
    return sorted(SUITES)


def _ensure_registered(name: str, *, quiet: bool = False) -> None:
    if name in SUITES or name not in SUITE_MODULES:
        return
    module = SUITE_MODULES[name]
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        # Only swallow "the suite module itself is absent" (a suite still being written); a missing
        # dependency *inside* the module is a real error the user must see.
        if e.name != module or not quiet:
            raise


def make_suite(name: str, **kwargs: Any) -> ScriptedSuite:
    """Build a registered suite by name; unknown names fail with the list of known suites."""
    _ensure_registered(name, quiet=True)
    if name not in SUITES:
        raise SuiteConfigError(
            f"--suite={name!r} is not a known suite; allowed: {', '.join(available_suites())}."
        )
    return SUITES[name](**kwargs)


def parse_tasks(
    task: str | Sequence[str] | None,
    allowed: Sequence[str],
    *,
    flag: str = "--env.task",
    default: Sequence[str] | None = None,
) -> list[str]:
    """Turn a comma-separated task string (or a list) into a validated task list.

    ``None``, an empty string or an empty list means ``default`` (``allowed`` when not given), in order.
    Unknown or duplicated names raise :class:`SuiteConfigError` naming ``flag`` and the allowed values,
    before any simulator work. The one task-list parser of every suite.
    """
    allowed = list(allowed)
    fallback = list(allowed if default is None else default)
    if task is None:
        return fallback
    items = task.split(",") if isinstance(task, str) else list(task)
    names = [str(t).strip() for t in items if str(t).strip()]
    if not names:
        return fallback
    unknown = [t for t in names if t not in allowed]
    if unknown:
        raise SuiteConfigError(f"{flag} names unknown task(s) {unknown}; allowed: {','.join(allowed)}.")
    dup = sorted({t for t in names if names.count(t) > 1})
    if dup:
        raise SuiteConfigError(f"{flag} lists {dup} more than once; each task appears once.")
    return names


def check_choice(flag: str, value: str, allowed: Sequence[str]) -> None:
    """Raise :class:`SuiteConfigError` unless ``value`` is one of ``allowed``."""
    if value not in allowed:
        raise SuiteConfigError(f"{flag}={value!r} is not a known value; allowed: {', '.join(allowed)}.")
