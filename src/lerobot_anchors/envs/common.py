"""Shared plumbing for the scripted suites: the suite registry, task-list parsing, LeRobot features and
vector-env construction.

Each suite module (``fetch_goals``, ``metaworld_pairs``) registers a factory here with
:func:`register_suite`, so the dataset generator (``lerobot-anchors-generate --suite=...``) and the
LeRobot ``EnvConfig`` types share one way of building a suite and its envs. Nothing here imports a
simulator, and LeRobot is imported only inside the functions that need it: this module is reachable from
every LeRobot command through the plugin.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover - typing only
    import gymnasium as gym

    from lerobot_anchors.envs.base import ScriptedSuite

logger = logging.getLogger(__name__)

# Suite name -> factory ``(**kwargs) -> ScriptedSuite``. Keyword arguments are suite specific; every
# factory accepts at least ``tasks: list[str] | None`` (the conditioning vocabulary, None = all tasks in
# canonical order) and ``conditioning: str``.
SUITES: dict[str, Callable[..., ScriptedSuite]] = {}

# Where each known suite registers itself. ``make_suite`` imports the module on first use, so callers
# never have to import a suite module just to populate the registry.
SUITE_MODULES: dict[str, str] = {
    "fetch_goals": "lerobot_anchors.envs.fetch_goals",
    "metaworld_pairs": "lerobot_anchors.envs.metaworld_pairs",
}

# Env observation key -> LeRobot policy key (``preprocess_observation`` uses the same mapping).
DEFAULT_FEATURES_MAP: dict[str, str] = {
    "action": "action",
    "agent_pos": "observation.state",
    "environment_state": "observation.environment_state",
    "pixels": "observation.image",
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
    suite registered by other code)."""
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
    task: str | Sequence[str] | None, allowed: Sequence[str], *, flag: str = "--env.task"
) -> list[str]:
    """Turn a comma-separated task string (or a list) into a validated task list.

    ``None`` or an empty string means every allowed task in canonical order. Unknown or duplicated names
    raise :class:`SuiteConfigError` naming ``flag`` and the allowed values, before any simulator work.
    """
    allowed = list(allowed)
    if task is None:
        return allowed
    items = task.split(",") if isinstance(task, str) else list(task)
    names = [str(t).strip() for t in items if str(t).strip()]
    if not names:
        return allowed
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


def env_policy_features(suite: ScriptedSuite) -> tuple[dict[str, Any], dict[str, str]]:
    """``EnvConfig.features`` / ``features_map`` derived from the suite's dataset features.

    Deriving both the env features and the dataset features from ``suite.features()`` is what keeps their
    names and shapes identical (LeRobot builds a policy from either, depending on the command).
    Images are HWC here, as ``EnvConfig.features`` expects; ``env_to_policy_features`` flips them.
    """
    from lerobot.configs import FeatureType, PolicyFeature

    dataset_to_env = {v: k for k, v in DEFAULT_FEATURES_MAP.items()}
    features: dict[str, Any] = {}
    for key, ft in suite.features().items():
        if key not in dataset_to_env:
            continue  # e.g. next.success: recorded in the dataset, not a policy input
        env_key = dataset_to_env[key]
        if ft["dtype"] in ("image", "video"):
            ftype = FeatureType.VISUAL
        elif key == "action":
            ftype = FeatureType.ACTION
        elif key == "observation.environment_state":
            ftype = FeatureType.ENV
        else:
            ftype = FeatureType.STATE
        features[env_key] = PolicyFeature(type=ftype, shape=tuple(ft["shape"]))
    features_map = {k: DEFAULT_FEATURES_MAP[k] for k in features}
    return features, features_map


def _make_single(suite: ScriptedSuite, task: str) -> gym.Env:
    return suite.make_env(task)


def make_vector_envs(
    suite: ScriptedSuite, tasks: Sequence[str], n_envs: int, use_async_envs: bool = False
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """``{suite.name: {i: VectorEnv}}``, one vector env of ``n_envs`` copies per task, ``i`` = the task's
    position in ``tasks`` (the shape ``EnvConfig.create_envs`` must return).

    Sync (``use_async_envs=False`` or ``n_envs == 1``): ``SyncVectorEnv`` with SAME_STEP autoreset, as
    LeRobot's default ``create_envs`` (the truncating step carries ``final_info['is_success']``).
    Async: LeRobot's own lazy async env (as LIBERO does), so worker processes start only when a task is
    evaluated and at most ``n_envs`` are alive at once (``eval_policy_all`` closes each task's env
    before the next); the factories are ``functools.partial`` objects over the picklable suite.
    """
    import gymnasium as gym

    if n_envs < 1:
        raise ValueError(f"n_envs={n_envs} must be >= 1 (episodes run in parallel per task).")
    use_async = use_async_envs and n_envs > 1
    lazy_cls = None
    if use_async:
        try:
            from lerobot.envs.utils import _LazyAsyncVectorEnv as lazy_cls
        except ImportError:  # pragma: no cover - other LeRobot versions
            lazy_cls = None
    out: dict[int, gym.vector.VectorEnv] = {}
    cached: tuple[Any, Any, Any] | None = None
    for i, task in enumerate(tasks):
        fns = [partial(_make_single, suite, task) for _ in range(n_envs)]
        if use_async and lazy_cls is not None:
            # All tasks of a suite share the spaces: probe them once (one in-process env), not per task.
            vec = lazy_cls(fns, *(cached or (None, None, None)))
            cached = cached or (vec.observation_space, vec.action_space, vec.metadata)
        elif use_async:
            vec = gym.vector.AsyncVectorEnv(
                fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
            )
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        out[i] = vec
    return {suite.name: out}


class ScriptedEnvConfigMixin:
    """Methods shared by the suites' LeRobot ``EnvConfig`` types (no fields, no LeRobot import).

    Use as ``@EnvConfig.register_subclass("my_suite") @dataclass class MyEnv(ScriptedEnvConfigMixin,
    EnvConfig)`` with fields ``task`` and the suite's options, implement :meth:`suite_kwargs`, and call
    :meth:`init_suite_features` from ``__post_init__``. The suite is looked up in :data:`SUITES` under
    the env type's name, so the registered suite and the env type must share that name.
    """

    task: str | None

    def suite_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of the suite factory (``tasks`` and ``conditioning`` at least)."""
        raise NotImplementedError

    def make_suite(self) -> ScriptedSuite:
        return make_suite(self.type, **self.suite_kwargs())  # type: ignore[attr-defined]

    def task_list(self) -> list[str]:
        """The conditioning vocabulary, in order (validated)."""
        return self.make_suite().task_names()

    def init_suite_features(self) -> None:
        """Set ``features``/``features_map`` from the suite (validates task names and options early:
        ``__post_init__`` runs while draccus parses the command line)."""
        self.features, self.features_map = env_policy_features(self.make_suite())

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return self.suite_kwargs()

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        suite = self.make_suite()
        return make_vector_envs(suite, suite.task_names(), n_envs, use_async_envs)
