"""The MuJoCo side of ``metaworld_pairs``: goal-hidden MetaWorld v3 envs reset to a pair-shared start.

MetaWorld (the ``[metaworld]`` extra) is imported on first use, inside functions; importing this module
costs gymnasium and numpy only.
"""

from __future__ import annotations

import functools
import logging
import os
import pickle
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_anchors.envs.common import SuiteConfigError, check_choice
from lerobot_anchors.envs.conditioning import conditioning_names, conditioning_vector
from lerobot_anchors.envs.metaworld_scenes import (
    _ARM_NQ,
    _ARM_NV,
    ACTION_DIM,
    AGENT_POS_DIM,
    DEFAULT_EPISODE_LENGTH,
    FPS,
    OBS_TYPES,
    ROOT_POS_DIM,
    TASK_TO_SCENE,
    check_episode_length,
    known_task_names,
    parse_task_list,
    task_description,
)
from lerobot_anchors.envs.sim_fixes import patch_metaworld_mocap_welds

logger = logging.getLogger(__name__)


def choose_headless_gl() -> str | None:
    """Set ``MUJOCO_GL`` for offscreen rendering when nobody chose one and there is no display.

    MuJoCo's default (GLFW) needs an X display: without one, the first ``render()`` of a camera dataset
    (``obs_type="pixels_agent_pos"``) fails deep inside MuJoCo. Here ``egl`` is picked when ``libEGL`` is
    installed (a GPU's, or Mesa's software EGL), else ``osmesa`` (Mesa's software renderer, slower; logged
    as a warning). Must run before MuJoCo is imported; returns the backend set, or ``None`` when
    ``MUJOCO_GL`` or ``DISPLAY`` is already set, MuJoCo is already imported, or neither library exists.
    """
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY") or "mujoco" in sys.modules:
        return None
    import ctypes.util

    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            (logger.info if backend == "egl" else logger.warning)(
                "No display and MUJOCO_GL unset: rendering offscreen with MUJOCO_GL=%s%s.",
                backend,
                "" if backend == "egl" else " (libEGL not found; Mesa's software renderer, slower)",
            )
            return backend
    return None


# Every MuJoCo import of this suite (MetaWorld's included) comes after this module's import: a headless
# machine gets an offscreen backend before MuJoCo reads MUJOCO_GL.
choose_headless_gl()


@functools.cache
def _metaworld() -> tuple[dict[str, type], dict[str, type], type]:
    """Import MetaWorld once: (task -> env class, task -> scripted policy class, Task).

    Also applies ``sim_fixes.patch_metaworld_mocap_welds`` (MetaWorld 3.0.0 under MuJoCo >= 3.17, where a
    weld's ``eq_data`` grew from 11 to 12 values and every env constructor fails); a no-op elsewhere.
    """
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP
    from metaworld.types import Task

    patch_metaworld_mocap_welds()
    return dict(ALL_V3_ENVIRONMENTS), dict(ENV_POLICY_MAP), Task


def _make_metaworld_env(task: str, render_size: int = 84) -> Any:
    """A goal-hidden MetaWorld env for ``task`` with its task set, before any reset.

    It can always render (``rgb_array``, LeRobot's ``corner2`` view, ``render_size`` square): MuJoCo's GL
    context is only created on the first ``render()``. Shadows and multisampling are off (about twice as
    fast with EGL software rendering) and every site is transparent: MetaWorld marks the task's goal
    with a site, which would tell the two tasks of a pair apart in the picture.
    """
    envs, _, task_cls = _metaworld()
    if task not in envs:
        raise SuiteConfigError(f"MetaWorld has no v3 env {task!r}; allowed: {', '.join(known_task_names())}.")
    env = envs[task](render_mode="rgb_array", camera_name="corner2", width=render_size, height=render_size)
    env.model.vis.quality.shadowsize = 0
    env.model.vis.quality.offsamples = 0
    env.model.site_rgba[:, 3] = 0.0
    env.model.cam_pos[env.model.camera("corner2").id] = [0.75, 0.075, 0.7]  # LeRobot's corner2 framing
    space = env._random_reset_space
    data = {"env_cls": type(env), "rand_vec": (space.low + space.high) / 2, "partially_observable": True}
    env.set_task(task_cls(env_name=task, data=pickle.dumps(data)))
    return env


@functools.cache
def object_dims(task: str) -> tuple[int, int]:
    """(number of object qpos, number of object qvel) of ``task``'s scene (1, 1 for the built-in ones)."""
    if task in TASK_TO_SCENE:
        return 1, 1
    env = _make_metaworld_env(task)
    try:
        return int(env.model.nq) - _ARM_NQ, int(env.model.nv) - _ARM_NV
    finally:
        env.close()


@dataclass(frozen=True)
class ObsLayout:
    """Sizes of the pieces of ``environment_state`` for a task list (the same for every task in it)."""

    n_qpos: int
    n_qvel: int
    cond_names: tuple[str, ...]

    @property
    def n_cond(self) -> int:
        return len(self.cond_names)

    @property
    def env_state_dim(self) -> int:
        return ROOT_POS_DIM + self.n_qpos + self.n_qvel + self.n_cond

    @property
    def env_state_names(self) -> list[str]:
        return (
            ["obj_x", "obj_y", "obj_z"]
            + [f"obj_qpos_{i}" for i in range(self.n_qpos)]
            + [f"obj_qvel_{i}" for i in range(self.n_qvel)]
            + list(self.cond_names)
        )


def obs_layout(tasks: Sequence[str], kind: str) -> ObsLayout:
    """Object joints padded to the largest object of ``tasks``, then the conditioning entries."""
    dims = [object_dims(t) for t in tasks]
    return ObsLayout(
        n_qpos=max(d[0] for d in dims),
        n_qvel=max(d[1] for d in dims),
        cond_names=tuple(conditioning_names(kind, list(tasks))),
    )


# ----------------------------------------------------------------------------------------------------
# the single gymnasium env


class MetaWorldPairsGymEnv(gym.Env):
    """One MetaWorld v3 task with a task-agnostic observation and a pair-shared start distribution.

    ``task_description``, ``task`` and ``_max_episode_steps`` are plain attributes, so that
    ``VectorEnv.call(...)`` reaches them through gymnasium 1.x wrappers (``get_wrapper_attr``), which is
    how LeRobot's ``rollout`` reads the instruction and the horizon. The MetaWorld env is built on first
    use, inside the worker process of an ``AsyncVectorEnv``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str,
        tasks: Sequence[str] | None = None,
        conditioning: str = "onehot",
        episode_length: int = DEFAULT_EPISODE_LENGTH,
        obs_type: str = "state",
        render_size: int = 84,
    ) -> None:
        super().__init__()
        self.tasks = parse_task_list(tasks if tasks is not None else [task], flag="tasks")
        if task not in self.tasks:
            raise ValueError(f"`task` {task!r} is not in `tasks` {self.tasks}; add it to the vocabulary")
        check_episode_length(episode_length, "episode_length")
        check_choice("obs_type", obs_type, OBS_TYPES)
        if not 16 <= int(render_size) <= 1024:
            raise SuiteConfigError(f"render_size={render_size} must be in [16, 1024] pixels.")
        self.task = task
        self.task_description = task_description(task)
        self.conditioning = conditioning
        self.episode_length = int(episode_length)
        self._max_episode_steps = self.episode_length
        self.obs_type = obs_type
        self.render_mode = "rgb_array"  # for LeRobot's eval videos; pixels are observed only on request
        self.render_size = int(render_size)
        self.scene = TASK_TO_SCENE.get(task)
        self.layout = obs_layout(self.tasks, conditioning)
        self._cond = conditioning_vector(conditioning, self.tasks, task, self.task_description)
        obs_spaces: dict[str, spaces.Space] = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), dtype=np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (self.layout.env_state_dim,), dtype=np.float32),
        }
        if obs_type == "pixels_agent_pos":
            obs_spaces["pixels"] = spaces.Box(0, 255, (self.render_size, self.render_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self._mw: Any = None
        self._root_body: str | None = None
        self.raw_obs: np.ndarray | None = None  # MetaWorld's own 39-d observation (for the expert)
        self._steps = 0

    # -- simulator -----------------------------------------------------------------------------------

    @property
    def metaworld_env(self) -> Any:
        """The underlying MetaWorld env (built on first access)."""
        if self._mw is None:
            self._mw = _make_metaworld_env(self.task, self.render_size)
            # Freeze on *our* vector: we draw the placement from our own seeded generator below.
            self._mw._freeze_rand_vec = True
            if self.scene is not None:
                self._root_body = self.scene.root_body
            else:
                import mujoco

                m = self._mw.model
                joints = [j for j in range(m.njnt) if m.jnt_qposadr[j] >= _ARM_NQ]
                body = int(m.body_rootid[m.jnt_bodyid[joints[0]]]) if joints else 0
                self._root_body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body) or "world"
        return self._mw

    def _observation(self) -> dict[str, np.ndarray]:
        mw = self.metaworld_env
        qpos = np.zeros(self.layout.n_qpos)
        qvel = np.zeros(self.layout.n_qvel)
        obj_qpos = mw.data.qpos[_ARM_NQ:]
        obj_qvel = mw.data.qvel[_ARM_NV:]
        qpos[: obj_qpos.size] = obj_qpos
        qvel[: obj_qvel.size] = obj_qvel
        root = mw.data.body(self._root_body).xpos
        env_state = np.concatenate([root, qpos, qvel, self._cond]).astype(np.float32)
        obs = {
            "agent_pos": np.asarray(self.raw_obs[:AGENT_POS_DIM], dtype=np.float32),
            "environment_state": env_state,
        }
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = self.render()
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; the same ``seed`` gives the same state for every task of a scene."""
        import mujoco

        super().reset(seed=seed)
        mw = self.metaworld_env
        rng = self.np_random  # seeded from `seed` only, never from the task: pairs share the draw
        if self.scene is not None:
            vec = rng.uniform(self.scene.place_low, self.scene.place_high)
            joint = float(rng.uniform(*self.scene.joint_range))
            mw.hand_init_pos = np.array(self.scene.hand_init)
        else:
            space = mw._random_reset_space
            vec = rng.uniform(space.low, space.high)
            joint = None
        mw._last_rand_vec = np.asarray(vec, dtype=np.float64)
        mw._freeze_rand_vec = True
        raw, _ = mw.reset()  # stock reset: places the object and computes its (stock) goal
        if joint is not None:
            # The stock resets leave the arm in task-specific states (door-lock steps the physics 5 more
            # times than door-unlock, which moves the hand by ~0.5 mm): rebuild the state the same way
            # for every task of the scene - fresh data, MetaWorld's own hand reset - then move the object
            # joint to the shared intermediate value, at rest. Goals computed by the stock reset stay.
            mujoco.mj_resetData(mw.model, mw.data)
            mw._reset_hand()
            mw.data.qpos[_ARM_NQ] = joint
            mw.data.qvel[_ARM_NV:] = 0.0
            mujoco.mj_forward(mw.model, mw.data)
            current = mw._get_curr_obs_combined_no_goal()
            mw._prev_obs = current  # MetaWorld frame-stacks: at reset, previous == current
            raw = mw._get_obs()
        self.raw_obs = np.asarray(raw, dtype=np.float64)
        self._steps = 0
        return self._observation(), {"is_success": False, "task": self.task}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self.raw_obs is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (ACTION_DIM,):
            raise ValueError(
                f"`action` must have {ACTION_DIM} values (dx, dy, dz, grip), got shape {action.shape}"
            )
        raw, reward, _, _, mw_info = self.metaworld_env.step(np.clip(action, -1.0, 1.0))
        self.raw_obs = np.asarray(raw, dtype=np.float64)
        self._steps += 1
        is_success = bool(mw_info.get("success", 0.0))
        terminated = is_success
        truncated = self._steps >= self.episode_length and not terminated
        info = {"is_success": is_success, "task": self.task}
        return self._observation(), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray:
        """Upright ``render_size`` RGB frame (uint8 HWC); on a headless machine ``MUJOCO_GL`` must be egl or
        osmesa (chosen for you when unset, :func:`choose_headless_gl`)."""
        import mujoco

        try:
            frame = self.metaworld_env.render()
        except mujoco.FatalError as e:  # no OpenGL context: the one fix is the rendering backend
            raise RuntimeError(
                f"MuJoCo could not render (MUJOCO_GL={os.environ.get('MUJOCO_GL', '<unset>')}): {e}. On a machine "
                "without a display, set MUJOCO_GL=egl (a GPU's or Mesa's EGL) or MUJOCO_GL=osmesa before starting."
            ) from e
        # MetaWorld's corner2 camera renders upside down (LeRobot flips it the same way).
        return np.ascontiguousarray(np.flip(frame, (0, 1)))

    def close(self) -> None:
        if self._mw is not None:
            self._mw.close()
            self._mw = None
