"""The one table of suites, the scripted suites' registry and the validation every suite shares.

**The table** (:data:`BUILTIN_SUITES` plus the entry-point group :data:`ENTRY_POINT_GROUP`) lists every suite
by name: the module whose import registers it and the extra its simulator needs. A suite is registered
twice by that import, under the same name: in LeRobot's own env registry (``@EnvConfig.register_subclass``:
``--env.type=<name>`` for ``lerobot-train``/``lerobot-eval``) and here (:func:`register_suite`: the factory
the dataset generator, ``lerobot-anchors-generate --suite=<name>``, and the env types build from). The
plugin imports every module of the table when LeRobot loads it (``plugin.register_envs``); ``make_suite``
imports a suite's module on first use, so callers never import a suite module just to populate the
registry (LeRobot 0.7's env worker processes among them).

A suite from another package joins without any edit here::

    # pyproject.toml of the other package
    [project.entry-points."lerobot_anchors.suites"]
    my_suite = "my_package.my_suite"              # a module, or "my_package.my_suite:SPEC" (a SuiteSpec)

whose import runs ``@EnvConfig.register_subclass("my_suite")`` (a ``ScriptedEnvConfigMixin`` env type,
``envs/lerobot_env.py``) and ``@register_suite("my_suite")``. That module is imported by every LeRobot
command (through this plugin), so it must stay light: import the simulator when an env is built.

This module imports neither LeRobot nor a simulator: it is reachable from every LeRobot command through the
plugin. The LeRobot side (features, vector envs, the ``make_env`` route of each LeRobot version) is
:mod:`lerobot_anchors.envs.lerobot_env`.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any

from lerobot_anchors.errors import UsageError

if TYPE_CHECKING:  # pragma: no cover - typing only
    from lerobot_anchors.envs.base import ScriptedSuite

logger = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "lerobot_anchors.suites"


@dataclass(frozen=True)
class SuiteSpec:
    """One row of the suite table.

    Attributes:
        name: the suite's name: ``--env.type``, ``--suite`` and its key in :data:`SUITES`.
        module: the module whose import registers the suite (here and in LeRobot's env registry).
        extra: the extra of this distribution its simulator needs (``envs/extras.py``), for built-ins.
        requires: importable modules its simulator needs (a third-party suite; ``extra`` covers built-ins).
        install: the command that installs ``requires`` (a third-party suite).
        origin: ``lerobot_anchors`` or ``entry point <value>``, for messages.
    """

    name: str
    module: str
    extra: str | None = None
    requires: tuple[str, ...] = ()
    install: str | None = None
    origin: str = field(default="lerobot_anchors", compare=False)

    def missing(self) -> list[str]:
        """What the suite's simulator needs and is not installed (``find_spec``: nothing is imported)."""
        if self.extra:
            from lerobot_anchors.envs.extras import missing_modules

            return missing_modules(self.extra)
        out = []
        for name in self.requires:
            try:
                found = importlib.util.find_spec(name) is not None
            except (ImportError, ValueError):
                found = False
            if not found:
                out.append(name)
        return out

    def install_command(self) -> str:
        if self.extra:
            from lerobot_anchors.envs.extras import install_command

            return install_command(self.extra)
        return self.install or "pip install " + " ".join(self.requires)


#: The suites of this distribution.
BUILTIN_SUITES: dict[str, SuiteSpec] = {
    spec.name: spec
    for spec in (
        SuiteSpec("fetch_goals", "lerobot_anchors.envs.fetch_goals", extra="fetch"),
        SuiteSpec("metaworld_pairs", "lerobot_anchors.envs.metaworld_pairs", extra="metaworld"),
    )
}

# Suite name -> factory ``(**kwargs) -> ScriptedSuite``, filled by :func:`register_suite` when a suite's
# module is imported. Keyword arguments are suite specific; every factory accepts at least
# ``tasks: list[str] | None`` (the conditioning vocabulary, None = the suite's default task list in
# canonical order) and ``conditioning: str``.
SUITES: dict[str, Callable[..., ScriptedSuite]] = {}


class SuiteConfigError(UsageError):
    """A suite, task or option name is invalid; the message lists the allowed values."""


@lru_cache(maxsize=1)
def suite_specs() -> dict[str, SuiteSpec]:
    """The suite table: built-ins first, then the entry points of :data:`ENTRY_POINT_GROUP` by name.

    An entry point naming a module is read without importing it; one naming a :class:`SuiteSpec`
    (``module:ATTR``) is loaded (keep such a module light). A broken one is logged and skipped, one that
    takes a built-in name is ignored with a warning: a third-party plugin must not break LeRobot's CLI.
    """
    out = dict(BUILTIN_SUITES)
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (e.name, e.value)):
        if ep.name in out:
            logger.warning("suite %r from entry point %s is already in the suite table; ignored", ep.name, ep.value)
            continue
        origin = f"entry point {ep.value}"
        if not ep.attr:
            out[ep.name] = SuiteSpec(ep.name, ep.module, origin=origin)
            continue
        try:
            spec = ep.load()
        except Exception as e:  # noqa: BLE001
            logger.error("could not load suite %r (%s): %s: %s", ep.name, ep.value, type(e).__name__, e)
            continue
        if not isinstance(spec, SuiteSpec) or spec.name != ep.name:
            logger.error("suite entry point %r (%s) is not a SuiteSpec named %r; ignored", ep.name, ep.value, ep.name)
            continue
        out[ep.name] = replace(spec, origin=origin)
    return out


def reload_suites() -> None:
    """Forget the entry points read so far (after installing a suite package in a running interpreter)."""
    suite_specs.cache_clear()


class _ModuleView(Mapping):
    """``{suite name: module}`` over the suite table (the name this module always exported)."""

    def __getitem__(self, name: str) -> str:
        return suite_specs()[name].module

    def __iter__(self):
        return iter(suite_specs())

    def __len__(self) -> int:
        return len(suite_specs())


#: Where each known suite registers itself (a view of the suite table).
SUITE_MODULES: Mapping[str, str] = _ModuleView()


def register_suite(name: str) -> Callable[[Callable[..., ScriptedSuite]], Callable[..., ScriptedSuite]]:
    """Decorator registering a suite factory (a class or a function) under ``name``."""

    def deco(factory: Callable[..., ScriptedSuite]) -> Callable[..., ScriptedSuite]:
        if name in SUITES and SUITES[name] is not factory:
            logger.warning("Suite %r registered twice; the later factory %r wins.", name, factory)
        SUITES[name] = factory
        return factory

    return deco


def import_suite_modules(*, strict: bool = False) -> list[str]:
    """Import the module of every suite in the table (registering its env type and factory); returns the
    names of those that could not be imported.

    A built-in module that is absent is skipped (a suite still being written); any other import error of a
    built-in is raised (a real bug). A third-party module that fails is logged and skipped unless ``strict``.
    """
    failed = []
    for name, spec in suite_specs().items():
        try:
            importlib.import_module(spec.module)
        except ModuleNotFoundError as e:
            if spec.origin == "lerobot_anchors" and e.name != spec.module:
                raise
            failed.append(name)
            if spec.origin != "lerobot_anchors":
                if strict:
                    raise
                logger.error("could not import suite %r (%s): %s", name, spec.origin, e)
        except Exception as e:  # noqa: BLE001 - a broken third-party suite must not break LeRobot's CLI
            if spec.origin == "lerobot_anchors" or strict:
                raise
            failed.append(name)
            logger.error("could not import suite %r (%s): %s: %s", name, spec.origin, type(e).__name__, e)
    return failed


def available_suites() -> list[str]:
    """Names of the suites that can be built here (those of the table whose module imports, plus any
    suite registered by other code). A suite whose optional extra is missing is still listed: using it
    fails with the install command (``envs/extras.py``)."""
    for name, spec in suite_specs().items():
        try:
            _ensure_registered(name, quiet=True)
        except Exception as e:  # noqa: BLE001 - a broken third-party suite is left out of the list, not fatal
            if spec.origin == "lerobot_anchors":
                raise
            logger.error("could not import suite %r (%s): %s: %s", name, spec.origin, type(e).__name__, e)
    return sorted(SUITES)


def _ensure_registered(name: str, *, quiet: bool = False) -> None:
    specs = suite_specs()
    if name in SUITES or name not in specs:
        return
    spec = specs[name]
    try:
        importlib.import_module(spec.module)
    except ModuleNotFoundError as e:
        # Only swallow "the suite module itself is absent" (a suite still being written); a missing
        # dependency *inside* the module is a real error the user must see, with the install command.
        if e.name == spec.module and quiet:
            return
        missing = spec.missing()
        if missing and e.name != spec.module:
            from lerobot_anchors.envs.extras import MissingExtraError

            raise MissingExtraError(
                f"suite {name!r} needs {', '.join(missing)} (not installed): {spec.install_command()}"
            ) from e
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
