"""``fetch_goals``: ten hidden-goal block tasks on one Fetch table, and its LeRobot env type.

One table, one block, one start distribution (the block within ``±block_range`` of the point under the
gripper). Tasks differ only by the goal, which the policy never sees: it knows the task only through the
conditioning vector appended to ``environment_state``. So, for the same seed, two tasks start from the
same observation (up to conditioning) and the expert's first actions differ — exactly the overlap that
continual learning has to protect.

Axes (the robot looks along +x): ``far`` = +x, ``near`` = -x, ``left`` = +y, ``right`` = -y.

This module is imported by every LeRobot command (through the plugin), so it only defines data and the
``EnvConfig`` dataclass: gymnasium-robotics and MuJoCo are imported in :mod:`fetch_sim` when an env is
built.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_anchors.envs.common import (
    ScriptedEnvConfigMixin,
    SuiteConfigError,
    check_choice,
    env_policy_features,
    parse_tasks,
    register_suite,
)
from lerobot_anchors.envs.conditioning import CONDITIONINGS, conditioning_dim, conditioning_names

if TYPE_CHECKING:  # pragma: no cover
    from lerobot_anchors.envs.base import Expert

SUITE_NAME = "fetch_goals"
FETCH_FPS = 25  # 20 MuJoCo substeps of 2 ms per env step
AGENT_POS_DIM = 10
BLOCK_STATE_DIM = 15
OBS_TYPES: tuple[str, ...] = ("state", "pixels_agent_pos")

AGENT_POS_NAMES = [
    "grip_x", "grip_y", "grip_z", "finger_l", "finger_r",
    "grip_vx", "grip_vy", "grip_vz", "finger_l_vel", "finger_r_vel",
]  # fmt: skip
BLOCK_STATE_NAMES = [
    "block_x", "block_y", "block_z", "block_rel_x", "block_rel_y", "block_rel_z",
    "block_rot_x", "block_rot_y", "block_rot_z", "block_vx", "block_vy", "block_vz",
    "block_wx", "block_wy", "block_wz",
]  # fmt: skip
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]


@dataclass(frozen=True)
class FetchTask:
    """A goal as an offset: from the block's start position (``anchor='block'``) or from the table point
    under the gripper at the block's resting height (``anchor='centre'``)."""

    name: str
    kind: str  # "push" (block stays on the table) or "carry" (grasp and lift)
    offset: tuple[float, float, float]
    description: str
    anchor: str = "block"


_TASK_LIST = [
    FetchTask("push_left", "push", (0.0, 0.12, 0.0), "push the block to the left"),
    FetchTask("push_right", "push", (0.0, -0.12, 0.0), "push the block to the right"),
    FetchTask("push_far", "push", (0.12, 0.0, 0.0), "push the block away from the robot"),
    FetchTask("push_near", "push", (-0.12, 0.0, 0.0), "push the block towards the robot"),
    FetchTask("push_far_left", "push", (0.1, 0.1, 0.0), "push the block away from the robot and to the left"),
    FetchTask(
        "push_near_right", "push", (-0.1, -0.1, 0.0), "push the block towards the robot and to the right"
    ),
    FetchTask(
        "lift_center", "carry", (0.0, 0.0, 0.15), "lift the block above the centre of the table", "centre"
    ),
    FetchTask(
        "place_left_high", "carry", (0.0, 0.12, 0.12), "pick up the block and hold it high on the left"
    ),
    FetchTask(
        "place_right_high", "carry", (0.0, -0.12, 0.12), "pick up the block and hold it high on the right"
    ),
    FetchTask(
        "place_far_high", "carry", (0.12, 0.0, 0.12), "pick up the block and hold it high away from the robot"
    ),
]
TASKS: dict[str, FetchTask] = {t.name: t for t in _TASK_LIST}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)

# Pairs whose expert actions differ from the very first step although their observations at reset are
# identical (same seed, conditioning aside): opposite push directions, opposite place sides, and a push
# vs a grasp towards the same side. Training on one then the other overwrites the shared start states.
CONFLICTING_PAIRS: tuple[tuple[str, str], ...] = (
    ("push_left", "push_right"),
    ("push_far", "push_near"),
    ("push_far_left", "push_near_right"),
    ("place_left_high", "place_right_high"),
    ("push_left", "place_left_high"),
    ("push_far", "place_far_high"),
)


def goal_position(task: str, block_start: np.ndarray, gripper_start: np.ndarray, rest_z: float) -> np.ndarray:
    """The hidden goal of ``task`` (deterministic: no random draw, so every task's reset consumes the same
    random numbers)."""
    spec = TASKS[task]
    if spec.anchor == "centre":
        base = np.array([gripper_start[0], gripper_start[1], rest_z], dtype=np.float64)
    else:
        base = np.asarray(block_start, dtype=np.float64)
    return base + np.asarray(spec.offset, dtype=np.float64)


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

    def __post_init__(self) -> None:
        self.tasks = parse_tasks(self.tasks, TASK_NAMES, flag="--env.task")
        check_choice("conditioning", self.conditioning, CONDITIONINGS)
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
    LeRobot itself goes through ``FetchGoalsEnv.create_envs``."""
    import gymnasium as gym

    gym_id = "lerobot_anchors/FetchGoals-v0"
    if gym_id not in gym.registry:
        gym.register(
            gym_id, entry_point="lerobot_anchors.envs.fetch_sim:FetchGoalsTaskEnv", disable_env_checker=True
        )


_register_gym_id()

__all__ = [
    "CONFLICTING_PAIRS",
    "FetchGoalsEnv",
    "FetchGoalsSuite",
    "FetchTask",
    "TASKS",
    "TASK_NAMES",
    "env_policy_features",
    "goal_position",
]
