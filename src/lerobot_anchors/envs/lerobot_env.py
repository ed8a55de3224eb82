"""The suites as LeRobot env types, on every supported LeRobot: features, vector envs, the ``make_env`` route.

LeRobot builds an env from its ``EnvConfig`` in one of two ways, and :class:`ScriptedEnvConfigMixin`
provides the one the installed LeRobot uses (``compat.make_env_uses_sim_settings``):

* **0.6.1** — ``make_env`` calls ``cfg.create_envs(n_envs, use_async_envs)``: :func:`make_vector_envs`,
  ``{suite: {i: VectorEnv}}`` with ``i`` the task's position in ``--env.task``.
* **0.7** — ``make_env`` refuses a config that overrides ``create_envs`` and builds every env from
  ``cfg.sim_settings()``. A plugin cannot add a simulator type (they are ``lerobot.sim.integrations.<type>``
  modules), so the settings name LeRobot's ``envhub`` integration with the ``env.py`` shipped in this
  package (``envs/envhub/env.py``, trusted: it is ours). Its ``make_env`` returns one *suite* per task,
  ``{task: {0: SyncVectorEnv}}``, because 0.7's ``make_env`` reads each comma-separated item of
  ``--env.task`` as a suite name; a task's env is then ``envs[task][0]``, a ``LocalVectorEnv`` (no
  autoreset; ``call("task_description")`` only after ``reset()``). The suite's features are declared in
  the settings, so nothing is simulated to describe the env.

Either way the single envs come from the same ``suite.make_env(task)``: same seeds, same observations.
Nothing here imports a simulator.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_anchors import compat
from lerobot_anchors.envs.common import make_suite

if TYPE_CHECKING:  # pragma: no cover - typing only
    import gymnasium as gym

    from lerobot_anchors.envs.base import ScriptedSuite

logger = logging.getLogger(__name__)

# Env observation key -> LeRobot policy key (``preprocess_observation`` uses the same mapping).
DEFAULT_FEATURES_MAP: dict[str, str] = {
    "action": "action",
    "agent_pos": "observation.state",
    "environment_state": "observation.environment_state",
    "pixels": "observation.image",
}

#: The folder holding the ``env.py`` LeRobot 0.7's ``envhub`` integration loads (``--env.hub_path``).
ENVHUB_DIR = Path(__file__).resolve().parent / "envhub"
#: On LeRobot 0.7, a state-only suite also reports its rendered view as ``observation.images.eval_view``:
#: 0.7's vector env takes eval videos from the observation's RGB frames (``StepResult.frames``) and stock
#: ``lerobot-train``/``lerobot-eval`` always record some, so without a frame they stop with "This
#: environment exposes no RGB observation". A policy ignores it (not among its input features).
EVAL_VIEW = "eval_view"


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


def single_env_factories(suite: ScriptedSuite, task: str, n_envs: int) -> list[partial]:
    """``n_envs`` picklable factories of ``task``'s single env (``functools.partial`` over the suite)."""
    return [partial(_make_single, suite, task) for _ in range(n_envs)]


def make_vector_envs(
    suite: ScriptedSuite, tasks: Sequence[str], n_envs: int, use_async_envs: bool = False
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """``{suite.name: {i: VectorEnv}}``, one vector env of ``n_envs`` copies per task, ``i`` = the task's
    position in ``tasks`` (the shape LeRobot 0.6.1's ``EnvConfig.create_envs`` must return).

    Sync (``use_async_envs=False`` or ``n_envs == 1``): ``SyncVectorEnv`` with SAME_STEP autoreset, as
    LeRobot's default ``create_envs`` (the truncating step carries ``final_info['is_success']``).
    Async: LeRobot 0.6.1's own lazy async env (as LIBERO does), so worker processes start only when a task
    is evaluated and at most ``n_envs`` are alive at once (``eval_policy_all`` closes each task's env
    before the next); without it (other LeRobot versions), gymnasium's ``AsyncVectorEnv``.
    """
    import gymnasium as gym

    if n_envs < 1:
        raise ValueError(f"n_envs={n_envs} must be >= 1 (episodes run in parallel per task).")
    use_async = use_async_envs and n_envs > 1
    lazy_cls = None
    if use_async:
        try:
            from lerobot.envs.utils import _LazyAsyncVectorEnv as lazy_cls
        except ImportError:  # LeRobot 0.7 removed it (and builds through sim_settings anyway)
            lazy_cls = None
    out: dict[int, gym.vector.VectorEnv] = {}
    cached: tuple[Any, Any, Any] | None = None
    for i, task in enumerate(tasks):
        fns = single_env_factories(suite, task, n_envs)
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


# ----------------------------------------------------------------------------------------------------
# LeRobot 0.7: the envhub route (called from envs/envhub/env.py)
# ----------------------------------------------------------------------------------------------------


def _has_image(suite: ScriptedSuite) -> bool:
    return any(ft["dtype"] in ("image", "video") for ft in suite.features().values())


@functools.cache
def _eval_view_wrapper() -> type:
    """The wrapper adding :data:`EVAL_VIEW` (defined on first use: gymnasium is imported lazily)."""
    import gymnasium as gym
    from gymnasium import spaces

    class EvalView(gym.ObservationWrapper):
        """Adds ``pixels = {EVAL_VIEW: env.render()}`` (-> ``observation.images.eval_view``)."""

        def __init__(self, env: gym.Env, frame_shape: tuple[int, int, int]) -> None:
            super().__init__(env)
            # gymnasium 1.x wrappers do not forward attributes; LeRobot 0.7 reads these two directly.
            self.task = env.task
            self.task_description = env.task_description
            view = spaces.Dict({EVAL_VIEW: spaces.Box(0, 255, frame_shape, dtype=np.uint8)})
            self.observation_space = spaces.Dict({**env.observation_space.spaces, "pixels": view})

        def observation(self, observation: dict) -> dict:
            # An env whose render() disturbs its physics offers render_view() (fetch_goals); MetaWorld's
            # render leaves the physics alone (measured), so render() is the fallback.
            inner = self.env.unwrapped
            frame = inner.render_view() if hasattr(inner, "render_view") else self.env.render()
            return {**observation, "pixels": {EVAL_VIEW: frame}}

    return EvalView


def _make_single_with_view(suite: ScriptedSuite, task: str) -> gym.Env:
    return _eval_view_wrapper()(suite.make_env(task), tuple(suite.frame_shape))


def hub_make_env(
    n_envs: int, use_async_envs: bool, suite: str, suite_kwargs: dict[str, Any]
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """``{task: {0: SyncVectorEnv}}``, one suite per task, for LeRobot 0.7's ``envhub`` integration.

    LeRobot takes only the per-env factories from these vector envs (and closes them), then builds and
    runs the envs itself (``LocalVectorEnv``, in worker processes with ``use_async_envs``). The single
    envs defer their simulator to the first ``reset``/``step``/``render``, so this costs no physics. A
    state-only suite gets the :data:`EVAL_VIEW` frame added (LeRobot 0.7 records videos from it).
    """
    import gymnasium as gym

    s = make_suite(suite, **suite_kwargs)
    make = _make_single if _has_image(s) else _make_single_with_view
    return {
        task: {0: gym.vector.SyncVectorEnv([partial(make, s, task) for _ in range(n_envs)])}
        for task in s.task_names()
    }


def hub_sim_settings(suite: str, suite_kwargs: dict[str, Any]) -> dict[str, Any]:
    """What LeRobot 0.7 needs to describe a suite without building it: fps, delta control, the names of
    state and action, and the shape of each observation (LeRobot keys, images HWC) and of the action."""
    s = make_suite(suite, **suite_kwargs)
    feats = s.features()
    keys = ("observation.state", "observation.environment_state", "observation.image", "action")
    shapes = {k: list(feats[k]["shape"]) for k in keys if k in feats}
    if not _has_image(s):
        shapes[f"observation.images.{EVAL_VIEW}"] = list(s.frame_shape)
    return {
        "fps": s.fps,
        "control_mode": "delta",
        "state_names": list(feats["observation.state"].get("names") or []),
        "action_names": list(feats["action"].get("names") or []),
        "robot_type": getattr(s, "robot_type", ""),
        "features": shapes,
    }


class ScriptedEnvConfigMixin:
    """Methods shared by the suites' LeRobot ``EnvConfig`` types (no fields).

    Use as ``@EnvConfig.register_subclass("my_suite") @dataclass class MyEnv(ScriptedEnvConfigMixin,
    EnvConfig)`` with fields ``task`` and the suite's options, implement :meth:`suite_kwargs`, and call
    :meth:`init_suite_features` from ``__post_init__``. The suite is looked up in ``SUITES`` under the env
    type's name, so the registered suite and the env type must share that name.
    """

    task: str | None

    def suite_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of the suite factory (``tasks`` and ``conditioning`` at least), JSON-safe:
        LeRobot 0.7 passes them through its sim settings."""
        raise NotImplementedError

    def make_suite(self) -> ScriptedSuite:
        return make_suite(self.type, **self.suite_kwargs())  # type: ignore[attr-defined]

    def task_list(self) -> list[str]:
        """The conditioning vocabulary, in order (validated)."""
        return self.make_suite().task_names()

    def init_suite_features(self) -> None:
        """Set ``features``/``features_map`` from the suite (validates task names, options and the suite's
        extra early: ``__post_init__`` runs while draccus parses the command line)."""
        self.features, self.features_map = env_policy_features(self.make_suite())

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return self.suite_kwargs()

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's route: the ``envhub`` integration over ``envs/envhub/env.py``, one suite per task.

        ``task`` is the validated task list, so ``make_env`` builds exactly the suites the env.py returns;
        fps, names and features come from the env.py's ``sim_settings`` (:func:`hub_sim_settings`).
        """
        return {
            "type": "envhub",
            "task": ",".join(self.task_list()),
            "kwargs": {
                "hub_path": str(ENVHUB_DIR),
                "trust_remote_code": True,  # our own file, shipped in this package
                "make_env_kwargs": {"suite": self.type, "suite_kwargs": self.suite_kwargs()},  # type: ignore[attr-defined]
            },
        }

    if not compat.make_env_uses_sim_settings():
        # LeRobot 0.6.1 calls this; 0.7 refuses any config that defines it (it builds from sim_settings).

        def create_envs(
            self, n_envs: int, use_async_envs: bool = False
        ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
            suite = self.make_suite()
            return make_vector_envs(suite, suite.task_names(), n_envs, use_async_envs)
