"""The MuJoCo side of ``fetch_goals``: a hidden-goal FetchPickAndPlace and its LeRobot-style gym env.

Imported lazily (only when an env is built): it pulls gymnasium-robotics and MuJoCo, which every LeRobot
command would otherwise pay for through the plugin.

Two changes to the stock ``FetchPickAndPlace-v4`` make the suite:

* **Start state**: the block is drawn uniformly within ``±block_range`` (default 4 cm) of the point under
  the gripper, with no minimum distance (the stock 10 cm minimum would loop forever at this range), and
  this is the *only* random draw of a reset. Every task therefore sees the same start distribution and,
  for the same seed, the same start state.
* **Goal**: a deterministic function of the task and of the block's start position (no RNG draw). It is
  never shown to the policy: ``desired_goal`` is dropped and the target sphere is transparent.

Success is the env's own ``_is_success`` (block within ``distance_threshold`` = 5 cm of the goal).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; must precede the mujoco import

from collections.abc import Sequence  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium_robotics.envs.fetch.pick_and_place import MujocoFetchPickAndPlaceEnv  # noqa: E402

from lerobot_anchors.envs.conditioning import conditioning_vector  # noqa: E402
from lerobot_anchors.envs.fetch_tasks import (  # noqa: E402
    AGENT_POS_DIM,
    BLOCK_STATE_DIM,
    FETCH_FPS,
    TASKS,
    goal_position,
)
from lerobot_anchors.envs.sim_fixes import fetch_mujoco_utils  # noqa: E402

# gymnasium-robotics' joint helpers, or (under MuJoCo >= 3.12, where they fail) int-comparing copies of
# them: ``sim_fixes.fetch_mujoco_utils``. Used only by our subclass (through its ``_utils``), never patched
# into gymnasium-robotics.
_UTILS = fetch_mujoco_utils()

# A camera framing the table top for the (optional) policy images and eval videos.
CAMERA_CONFIG = {"distance": 1.0, "azimuth": 135.0, "elevation": -35.0, "lookat": np.array([1.34, 0.75, 0.5])}


class HiddenGoalFetchEnv(MujocoFetchPickAndPlaceEnv):
    """``FetchPickAndPlace`` with a narrow block start and a task-defined, deterministic goal."""

    def __init__(self, task: str, block_range: float = 0.04, **kwargs: Any) -> None:
        self._task = task
        self._block_range = float(block_range)
        self.block_start = np.zeros(3)
        kwargs.setdefault("default_camera_config", CAMERA_CONFIG)
        super().__init__(reward_type="sparse", **kwargs)

    # gymnasium-robotics assigns ``self._utils = mujoco_utils`` in its constructor; keep ours instead.
    @property
    def _utils(self) -> Any:
        return _UTILS

    @_utils.setter
    def _utils(self, value: Any) -> None:
        pass

    def _reset_sim(self) -> bool:
        mujoco.mj_resetData(self.model, self.data)
        self.data.time = self.initial_time
        self.data.qpos[:] = np.copy(self.initial_qpos)
        self.data.qvel[:] = np.copy(self.initial_qvel)
        if self.model.na != 0:
            self.data.act[:] = None
        xy = self.initial_gripper_xpos[:2] + self.np_random.uniform(
            -self._block_range, self._block_range, size=2
        )
        qpos = _UTILS.get_joint_qpos(self.model, self.data, "object0:joint")
        qpos[:2] = xy
        _UTILS.set_joint_qpos(self.model, self.data, "object0:joint", qpos)
        mujoco.mj_forward(self.model, self.data)
        self.block_start = np.array([xy[0], xy[1], self.height_offset])
        return True

    def _sample_goal(self) -> np.ndarray:
        return goal_position(self._task, self.block_start, self.initial_gripper_xpos, self.height_offset)


class FetchGoalsTaskEnv(gym.Env):
    """One ``fetch_goals`` task as a LeRobot-style env.

    Observations: ``agent_pos`` (gripper position, finger positions, gripper velocity, finger
    velocities; 10 floats), ``environment_state`` (block position, block-minus-gripper, block rotation,
    block linear and angular velocity; 15 floats, then the task conditioning vector), and ``pixels``
    (uint8 HWC) when ``obs_type='pixels_agent_pos'``. The episode is never terminated by success (the
    expert holds, the policy should too); it is truncated after ``episode_length`` steps.
    ``info['is_success']`` is reported on every step.

    ``task``/``task_description`` are plain attributes so that LeRobot's ``env.call("task_description")``
    reaches them through any gymnasium wrapper (``get_wrapper_attr``), as does ``_max_episode_steps``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FETCH_FPS}

    def __init__(
        self,
        task: str,
        task_names: Sequence[str],
        conditioning: str = "onehot",
        block_range: float = 0.04,
        episode_length: int = 50,
        obs_type: str = "state",
        image_size: int = 84,
        render_mode: str = "rgb_array",
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"task={task!r} is not a fetch_goals task; allowed: {', '.join(TASKS)}.")
        self.task = task
        self.task_description = TASKS[task].description
        self._max_episode_steps = int(episode_length)
        self.obs_type = obs_type
        self.render_mode = render_mode
        self._cond = conditioning_vector(conditioning, list(task_names), task, self.task_description)
        self._sim_kwargs = {"block_range": block_range, "image_size": image_size}
        self._sim: HiddenGoalFetchEnv | None = None  # built on first use (``sim``)
        self._scratch: Any = None  # an MjData for render_view
        self._t = 0

        env_dim = BLOCK_STATE_DIM + self._cond.shape[0]
        obs_spaces: dict[str, spaces.Space] = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), dtype=np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (env_dim,), dtype=np.float32),
        }
        if obs_type == "pixels_agent_pos":
            obs_spaces["pixels"] = spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

    @property
    def sim(self) -> HiddenGoalFetchEnv:
        """The MuJoCo Fetch env, built on first use: constructing this env costs no physics, so LeRobot 0.7
        (which builds every task's envs to collect their factories) and vector envs of tasks that are never
        evaluated stay cheap. Its constructor draws no random numbers and ``reset(seed=...)`` reseeds it, so
        the observations of a seeded episode do not depend on when it was built."""
        if self._sim is None:
            size = self._sim_kwargs["image_size"]
            sim = HiddenGoalFetchEnv(
                self.task,
                block_range=self._sim_kwargs["block_range"],
                render_mode="rgb_array",
                width=size,
                height=size,
            )
            model = sim.model
            target = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "target0")
            model.site_rgba[target, 3] = 0.0  # the goal must not be visible in images
            mocap = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot0:mocap")
            model.geom_rgba[model.geom_bodyid == mocap, 3] = 0.0  # the mocap's 1 m crosshair geoms
            model.vis.quality.shadowsize = 0  # cheap CPU rendering: no shadows, no MSAA
            model.vis.quality.offsamples = 0
            self._sim = sim
        return self._sim

    # -- privileged state for the scripted expert (never part of the observation) --
    @property
    def goal(self) -> np.ndarray:
        return self.sim.goal.copy()

    @property
    def block_pos(self) -> np.ndarray:
        return _UTILS.get_site_xpos(self.sim.model, self.sim.data, "object0").copy()

    @property
    def gripper_pos(self) -> np.ndarray:
        return _UTILS.get_site_xpos(self.sim.model, self.sim.data, "robot0:grip").copy()

    @property
    def finger_width(self) -> float:
        return float(
            np.sum(_UTILS.get_joint_qpos(self.sim.model, self.sim.data, "robot0:l_gripper_finger_joint"))
            + np.sum(_UTILS.get_joint_qpos(self.sim.model, self.sim.data, "robot0:r_gripper_finger_joint"))
        )

    def is_success(self) -> bool:
        return bool(self.sim._is_success(self.block_pos, self.sim.goal))

    def _obs(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        o = raw["observation"]
        # Fetch layout: grip_pos 0:3, object_pos 3:6, object_rel_pos 6:9, gripper_state 9:11,
        # object_rot 11:14, object_velp 14:17, object_velr 17:20, grip_velp 20:23, gripper_vel 23:25.
        agent = np.concatenate([o[0:3], o[9:11], o[20:23], o[23:25]])
        block = np.concatenate([o[3:6], o[6:9], o[11:14], o[14:17], o[17:20]])
        out = {
            "agent_pos": agent.astype(np.float32),
            "environment_state": np.concatenate([block.astype(np.float32), self._cond]),
        }
        if self.obs_type == "pixels_agent_pos":
            out["pixels"] = self.render()
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        raw, _ = self.sim.reset(seed=seed)
        self._t = 0
        return self._obs(raw), {"is_success": self.is_success()}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64).reshape(4)
        raw, reward, _, _, info = self.sim.step(action)
        self._t += 1
        truncated = self._t >= self._max_episode_steps
        return self._obs(raw), float(reward), False, truncated, {"is_success": bool(info["is_success"])}

    def render(self) -> np.ndarray:
        return np.ascontiguousarray(self.sim.render(), dtype=np.uint8)

    def render_view(self) -> np.ndarray:
        """``render()`` that leaves the physics exactly as it was (LeRobot 0.7's eval view).

        gymnasium-robotics' render runs ``mj_forward`` to place the target marker, which refreshes the body
        positions that the next step's mocap reset reads, so an episode rendered every step drifts from an
        unrendered one by ~5e-4 within a few steps. The simulator data is copied aside and restored.
        (``pixels_agent_pos`` observations keep rendering through ``render()``: their datasets were made so.)
        """
        sim = self.sim
        if self._scratch is None:
            self._scratch = mujoco.MjData(sim.model)
        mujoco.mj_copyData(self._scratch, sim.model, sim.data)
        frame = self.render()
        mujoco.mj_copyData(sim.data, sim.model, self._scratch)
        return frame

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
