"""``fetch_goals``: the suite and the LeRobot env type over the hidden-goal Fetch tasks (``fetch_tasks``).

One table, one block, one start distribution (the block within ``±block_range`` of the point under the
gripper). Tasks differ only by the goal, which the policy never sees: it knows the task only through the
conditioning vector appended to ``environment_state``. So, for the same seed, two tasks start from the
same observation (up to conditioning) and the expert's first actions differ — exactly the overlap that
continual learning has to protect.

This module is imported by every LeRobot command (through the plugin), so it only defines data and the
``EnvConfig`` dataclass: gymnasium-robotics and MuJoCo (the ``[fetch]`` extra) are imported in
:mod:`fetch_sim` when an env is built, and checked for when a suite is configured.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_anchors.envs.common import SuiteConfigError, check_choice, parse_tasks, register_suite
from lerobot_anchors.envs.conditioning import check_conditioning, conditioning_dim, conditioning_names
from lerobot_anchors.envs.extras import require_extra
from lerobot_anchors.envs.fetch_tasks import (
    ACTION_NAMES,
    AGENT_POS_DIM,
    AGENT_POS_NAMES,
    BLOCK_STATE_DIM,
    BLOCK_STATE_NAMES,
    CONFLICTING_PAIRS,
    FETCH_FPS,
    OBS_TYPES,
    SUITE_NAME,
    TASK_NAMES,
    TASKS,
    FetchTask,
    goal_position,
)
from lerobot_anchors.envs.lerobot_env import ScriptedEnvConfigMixin, env_policy_features

if TYPE_CHECKING:  # pragma: no cover
    from lerobot_anchors.envs.base import Expert


@register_suite(SUITE_NAME)
@dataclass
class FetchGoalsSuite:
    """The :class:`~lerobot_anchors.envs.base.ScriptedSuite` of ``fetch_goals``.

    ``tasks`` is the conditioning vocabulary (one-hot position = list position); keep the same list for
    the dataset and every evaluation. Picklable, so async vector envs can rebuild envs from it.
    """

    tasks: list[str] | None = None
    conditioning: str = "onehot"
    block_range: float = 0.04
    episode_length: int = 50
    obs_type: str = "state"
    image_size: int = 84
    name: str = SUITE_NAME
    fps: int = FETCH_FPS
    robot_type: ClassVar[str] = "fetch"  # LeRobot 0.7's sim settings (not a suite option)

    def __post_init__(self) -> None:
        require_extra("fetch", f"--suite={SUITE_NAME}")
        self.tasks = parse_tasks(self.tasks, TASK_NAMES, flag="--env.task")
        check_conditioning(self.conditioning, "conditioning")
        check_choice("obs_type", self.obs_type, OBS_TYPES)
        if not 0 < self.block_range <= 0.1:
            raise SuiteConfigError(
                f"block_range={self.block_range!r} must be in (0, 0.1] metres (default 0.04)."
            )
        if self.episode_length < 1:
            raise SuiteConfigError(f"episode_length={self.episode_length!r} must be >= 1 step.")
        if self.fps != FETCH_FPS:
            raise SuiteConfigError(
                f"fps={self.fps!r}: the Fetch sim steps at {FETCH_FPS} Hz; leave fps unset."
            )

    def task_names(self) -> list[str]:
        return list(self.tasks)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """Shape of ``render()`` (and of ``pixels``): HWC."""
        return (self.image_size, self.image_size, 3)

    def task_description(self, task: str) -> str:
        if task not in TASKS:
            raise SuiteConfigError(
                f"task={task!r} is not a fetch_goals task; allowed: {', '.join(TASK_NAMES)}."
            )
        return TASKS[task].description

    def make_env(self, task: str) -> Any:
        if task not in self.tasks:
            raise SuiteConfigError(f"task={task!r} is not in this suite's task list {self.tasks}.")
        from lerobot_anchors.envs.fetch_sim import FetchGoalsTaskEnv

        return FetchGoalsTaskEnv(
            task,
            self.tasks,
            conditioning=self.conditioning,
            block_range=self.block_range,
            episode_length=self.episode_length,
            obs_type=self.obs_type,
            image_size=self.image_size,
        )

    def make_expert(self, env: Any) -> Expert:
        from lerobot_anchors.envs.fetch_expert import FetchExpert

        return FetchExpert(TASKS[env.unwrapped.task].kind)

    def features(self) -> dict[str, dict]:
        cond = conditioning_names(self.conditioning, self.tasks)
        feats: dict[str, dict] = {
            "observation.state": {
                "dtype": "float32",
                "shape": (AGENT_POS_DIM,),
                "names": list(AGENT_POS_NAMES),
            },
            "observation.environment_state": {
                "dtype": "float32",
                "shape": (BLOCK_STATE_DIM + conditioning_dim(self.conditioning, len(self.tasks)),),
                "names": list(BLOCK_STATE_NAMES) + cond,
            },
            "action": {"dtype": "float32", "shape": (4,), "names": list(ACTION_NAMES)},
        }
        if self.obs_type == "pixels_agent_pos":
            feats["observation.image"] = {
                "dtype": "image",
                "shape": (self.image_size, self.image_size, 3),
                "names": ["height", "width", "channels"],
            }
        return feats


@EnvConfig.register_subclass(SUITE_NAME)
@dataclass
class FetchGoalsEnv(ScriptedEnvConfigMixin, EnvConfig):
    """``--env.type=fetch_goals``: one vector env per task of ``task`` (comma-separated short names).

    ``--env.conditioning=onehot|language``; ``--env.obs_type=state|pixels_agent_pos``.
    """

    task: str | None = ",".join(TASK_NAMES)
    fps: int = FETCH_FPS
    episode_length: int = 50
    conditioning: str = "onehot"
    block_range: float = 0.04
    obs_type: str = "state"
    image_size: int = 84
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # The extras first, naming this command's flags; then the suite validates every option.
        require_extra("fetch", f"--env.type={SUITE_NAME}")
        check_conditioning(self.conditioning, "--env.conditioning")
        self.init_suite_features()

    def suite_kwargs(self) -> dict[str, Any]:
        return {
            "tasks": self.task,
            "conditioning": self.conditioning,
            "block_range": self.block_range,
            "episode_length": self.episode_length,
            "obs_type": self.obs_type,
            "image_size": self.image_size,
            "fps": self.fps,
        }


def _register_gym_id() -> None:
    """``gym.make("lerobot_anchors/FetchGoals-v0", task=..., task_names=[...])`` for direct gym users;
    LeRobot itself goes through ``FetchGoalsEnv`` (``envs/lerobot_env.py``)."""
    import gymnasium as gym

    gym_id = "lerobot_anchors/FetchGoals-v0"
    if gym_id not in gym.registry:
        gym.register(
            gym_id, entry_point="lerobot_anchors.envs.fetch_sim:FetchGoalsTaskEnv", disable_env_checker=True
        )


_register_gym_id()

__all__ = [
    "BLOCK_STATE_DIM",
    "CONFLICTING_PAIRS",
    "FetchGoalsEnv",
    "FetchGoalsSuite",
    "FetchTask",
    "TASKS",
    "TASK_NAMES",
    "env_policy_features",
    "goal_position",
]
