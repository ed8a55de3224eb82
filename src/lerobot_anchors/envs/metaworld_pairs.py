"""``metaworld_pairs``: opposite MetaWorld v3 tasks that share one scene, started from the same state.

Each pair (drawer open/close, window open/close, handle press/pull, faucet open/close, door lock/unlock)
uses one MuJoCo scene. MetaWorld's stock start states give the task away (the drawer starts closed for
"open" and open for "close"), so both tasks of a pair are reset to the *same* random intermediate joint
state (the same object placement, hand position and joint value for the same seed) and the policy sees a
task-agnostic observation:

* ``agent_pos`` (4): hand xyz and the gripper opening (MetaWorld's ``obs[:4]``);
* ``environment_state``: the object's root-body position (3), its joint positions and velocities (padded to
  the largest object of the task list) and the task conditioning (one-hot position in the task list, or a
  language embedding) appended last;
* optionally ``pixels`` (``obs_type="pixels_agent_pos"``): a small RGB view with MetaWorld's goal sites
  hidden. ``render()`` always works (LeRobot's eval videos).

Only the conditioning says which way to go. The shipped scripted policies (``metaworld.policies``) are the
experts; they read MetaWorld's own 39-d observation (privileged: the task-specific handle site), which the
env keeps in ``raw_obs``. Success is MetaWorld's ``info["success"]``, reported as ``info["is_success"]``;
an episode terminates on success and is truncated after ``episode_length`` steps.

Any MetaWorld v3 task name may be listed. Tasks of the built-in scenes (``SCENES``) get the shared
intermediate start distribution; other tasks keep MetaWorld's own start distribution, seeded by
``reset(seed=...)`` (MetaWorld freezes it otherwise), with the same observation layout.

Split like ``fetch_goals``: scenes and task names (``metaworld_scenes``), the gym env (``metaworld_sim``),
the expert (``metaworld_expert``), and here the suite and the LeRobot env type. This module is imported by
every LeRobot command (through the plugin), so MetaWorld and MuJoCo (the ``[metaworld]`` extra) are
imported lazily, when an env is built.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_STATE

from lerobot_anchors.envs.common import check_choice, register_suite
from lerobot_anchors.envs.conditioning import check_conditioning
from lerobot_anchors.envs.extras import require_extra
from lerobot_anchors.envs.lerobot_env import ScriptedEnvConfigMixin
from lerobot_anchors.envs.metaworld_scenes import (
    ACTION_DIM,
    ACTION_NAMES,
    AGENT_POS_DIM,
    AGENT_POS_NAMES,
    DEFAULT_EPISODE_LENGTH,
    DEFAULT_TASKS,
    FPS,
    OBS_TYPES,
    SUITE_NAME,
    check_episode_length,
    known_task_names,
    parse_task_list,
    task_description,
)

if TYPE_CHECKING:  # pragma: no cover
    from lerobot_anchors.envs.base import Expert
    from lerobot_anchors.envs.metaworld_sim import MetaWorldPairsGymEnv

logger = logging.getLogger(__name__)


@register_suite(SUITE_NAME)
class MetaWorldPairsSuite:
    """``ScriptedSuite`` for ``metaworld_pairs`` (see ``envs/base.py``); picklable (async vector envs)."""

    name = SUITE_NAME
    fps = FPS
    robot_type = "sawyer"  # LeRobot 0.7's sim settings

    def __init__(
        self,
        tasks: str | Sequence[str] | None = None,
        conditioning: str = "onehot",
        episode_length: int = DEFAULT_EPISODE_LENGTH,
        obs_type: str = "state",
        render_size: int = 84,
    ) -> None:
        require_extra("metaworld", f"--suite={SUITE_NAME}")
        check_conditioning(conditioning, "conditioning")
        check_choice("obs_type", obs_type, OBS_TYPES)
        check_episode_length(episode_length, "episode_length")
        self.tasks = parse_task_list(tasks, flag="tasks")
        self.conditioning = conditioning
        self.episode_length = int(episode_length)
        self.obs_type = obs_type
        self.render_size = int(render_size)

    def task_names(self) -> list[str]:
        return list(self.tasks)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """Shape of ``render()`` (and of ``pixels``): HWC."""
        return (self.render_size, self.render_size, 3)

    @staticmethod
    def allowed_task_names() -> list[str]:
        """Every task name this suite accepts in ``tasks`` (all MetaWorld v3 tasks), beyond the defaults."""
        return known_task_names()

    def task_description(self, task: str) -> str:
        return task_description(task)

    def make_env(self, task: str) -> MetaWorldPairsGymEnv:
        from lerobot_anchors.envs.metaworld_sim import MetaWorldPairsGymEnv

        return MetaWorldPairsGymEnv(
            task,
            tasks=self.tasks,
            conditioning=self.conditioning,
            episode_length=self.episode_length,
            obs_type=self.obs_type,
            render_size=self.render_size,
        )

    def make_expert(self, env: Any) -> Expert:
        from lerobot_anchors.envs.metaworld_expert import MetaWorldExpert

        return MetaWorldExpert(env.unwrapped.task)

    def features(self) -> dict[str, dict]:
        from lerobot_anchors.envs.metaworld_sim import obs_layout

        layout = obs_layout(self.tasks, self.conditioning)
        features = {
            OBS_STATE: {"dtype": "float32", "shape": (AGENT_POS_DIM,), "names": list(AGENT_POS_NAMES)},
            OBS_ENV_STATE: {
                "dtype": "float32",
                "shape": (layout.env_state_dim,),
                "names": layout.env_state_names,
            },
            ACTION: {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)},
        }
        if self.obs_type == "pixels_agent_pos":
            features[OBS_IMAGE] = {
                "dtype": "image",
                "shape": (self.render_size, self.render_size, 3),
                "names": ["height", "width", "channels"],
            }
        return features


# ----------------------------------------------------------------------------------------------------
# LeRobot env type


@EnvConfig.register_subclass(SUITE_NAME)
@dataclass
class MetaWorldPairsEnv(ScriptedEnvConfigMixin, EnvConfig):
    """``--env.type=metaworld_pairs``: one vector env per task of ``task`` (comma-separated v3 names).

    ``lerobot.envs.make_env`` builds ``n_envs`` rollouts per task of ``task`` (``envs/lerobot_env.py``: on
    LeRobot 0.6.1 ``{"metaworld_pairs": {i: VectorEnv}}``, ``i`` the position in ``task``; on 0.7
    ``{task: {0: LocalVectorEnv}}``). Features come from the suite, so env and dataset feature names and
    shapes agree by construction.
    """

    task: str = ",".join(DEFAULT_TASKS)
    fps: int = FPS
    episode_length: int = DEFAULT_EPISODE_LENGTH
    conditioning: str = "onehot"
    # "state" (default) or "pixels_agent_pos" (adds a render_size RGB view; needs MUJOCO_GL=egl)
    obs_type: str = "state"
    render_size: int = 84
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        require_extra("metaworld", f"--env.type={SUITE_NAME}")
        check_conditioning(self.conditioning, "--env.conditioning")
        check_choice("--env.obs_type", self.obs_type, OBS_TYPES)
        check_episode_length(self.episode_length, "--env.episode_length")
        parse_task_list(self.task, flag="--env.task")  # fail early, naming the flag
        self.init_suite_features()

    def suite_kwargs(self) -> dict[str, Any]:
        return {
            "tasks": parse_task_list(self.task, flag="--env.task"),
            "conditioning": self.conditioning,
            "episode_length": self.episode_length,
            "obs_type": self.obs_type,
            "render_size": self.render_size,
        }
