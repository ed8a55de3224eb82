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

This module is imported by every LeRobot command (through the plugin), so MetaWorld and MuJoCo are
imported lazily, inside functions.
"""

from __future__ import annotations

import functools
import json
import logging
import pickle
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_STATE

from lerobot_anchors.envs import common, conditioning
from lerobot_anchors.envs.common import ScriptedEnvConfigMixin, SuiteConfigError, register_suite

logger = logging.getLogger(__name__)

SUITE_NAME = "metaworld_pairs"
# MetaWorld steps the simulator 5 x 2.5 ms per action: 80 Hz, as LeRobot's own metaworld env declares.
FPS = 80
# The slowest default expert episode measured over 100 seeds per task took 126 steps (handle-pull;
# means 26-78): see docs/suites_metaworld.md.
DEFAULT_EPISODE_LENGTH = 150
ACTION_DIM = 4
AGENT_POS_DIM = 4
ROOT_POS_DIM = 3
# qpos/qvel indices below this belong to the Sawyer arm (7 joints) and its two gripper fingers; every
# MetaWorld v3 scene puts its object joints after them.
_ARM_NQ = 9
_ARM_NV = 9
_METAWORLD_MAX_PATH_LENGTH = 500
CONDITIONING_MODES = conditioning.CONDITIONINGS
# "state": agent_pos + environment_state. "pixels_agent_pos" adds an RGB "pixels" view (-> observation.image).
OBS_TYPES = ("state", "pixels_agent_pos")

AGENT_POS_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_open"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "grip_effort"]


@dataclass(frozen=True)
class SceneSpec:
    """How the tasks of one shared scene are started so that they cannot be told apart.

    ``joint_range`` bounds the intermediate value of the object joint (``qpos[9]``); it is chosen inside
    the gap between the two tasks' success regions (measured at rest, see the docs) so that *both* tasks
    need real motion. ``place_low``/``place_high`` is one object placement box for the whole scene
    (MetaWorld samples e.g. window-open and window-close at different heights), and ``hand_init`` the
    hand start shared by the pair.
    """

    name: str
    tasks: tuple[str, ...]
    root_body: str
    joint_range: tuple[float, float]
    place_low: tuple[float, float, float]
    place_high: tuple[float, float, float]
    hand_init: tuple[float, float, float]
    # Joint values at rest where each task counts as solved, measured with MetaWorld's evaluate_state
    # (documentation and tests: the start range must lie strictly between them).
    success_at_rest: dict[str, tuple[float, float]] = field(default_factory=dict)


SCENES: dict[str, SceneSpec] = {
    "drawer": SceneSpec(
        name="drawer",
        tasks=("drawer-open-v3", "drawer-close-v3"),
        root_body="drawer",
        # slide joint in [-0.16, 0]; open succeeds only fully out (-0.16), close at >= -0.031
        joint_range=(-0.125, -0.065),
        place_low=(-0.1, 0.9, 0.0),
        place_high=(0.1, 0.9, 0.0),
        hand_init=(0.0, 0.6, 0.2),
        success_at_rest={"drawer-open-v3": (-0.16, -0.16), "drawer-close-v3": (-0.0312, 0.0)},
    ),
    "window": SceneSpec(
        name="window",
        tasks=("window-open-v3", "window-close-v3"),
        root_body="window",
        # slide joint in [0, 0.2]; open succeeds at >= 0.19, close at <= 0.04
        joint_range=(0.08, 0.15),
        # one height for both (stock: 0.16 for open, 0.2 for close), the x/y box both stock boxes share
        place_low=(-0.1, 0.75, 0.16),
        place_high=(0.1, 0.9, 0.16),
        hand_init=(0.0, 0.4, 0.2),
        success_at_rest={"window-open-v3": (0.1905, 0.2), "window-close-v3": (0.0, 0.04)},
    ),
    "handle": SceneSpec(
        name="handle",
        tasks=("handle-press-v3", "handle-pull-v3"),
        root_body="box",
        # slide joint in [-0.1, 0]; press succeeds at <= -0.077, pull at >= -0.042
        joint_range=(-0.064, -0.056),
        place_low=(-0.1, 0.8, -0.001),
        place_high=(0.1, 0.9, 0.001),
        hand_init=(0.0, 0.6, 0.2),
        success_at_rest={"handle-press-v3": (-0.1, -0.077), "handle-pull-v3": (-0.042, 0.0)},
    ),
    "faucet": SceneSpec(
        name="faucet",
        tasks=("faucet-open-v3", "faucet-close-v3"),
        root_body="faucetBase",
        # hinge in [-1.57, 1.57]; open succeeds at >= 1.38, close at <= -1.26. Beyond |0.3| rad the
        # opposite expert slows down sharply (faucet-open fails from <= -0.7).
        joint_range=(-0.3, 0.3),
        place_low=(-0.05, 0.8, 0.0),
        place_high=(0.05, 0.85, 0.0),
        hand_init=(0.0, 0.4, 0.2),
        success_at_rest={"faucet-open-v3": (1.3816, 1.57), "faucet-close-v3": (-1.57, -1.2639)},
    ),
    "door": SceneSpec(
        name="door",
        tasks=("door-lock-v3", "door-unlock-v3"),
        root_body="door",
        # lock hinge in [0, 1.57]; lock succeeds at >= 1.20, unlock at <= 0.377
        joint_range=(0.6, 0.97),
        place_low=(-0.1, 0.8, 0.15),
        place_high=(0.1, 0.85, 0.15),
        hand_init=(0.0, 0.6, 0.2),
        success_at_rest={"door-lock-v3": (1.1971, 1.57), "door-unlock-v3": (0.0, 0.3768)},
    ),
}
TASK_TO_SCENE: dict[str, SceneSpec] = {t: s for s in SCENES.values() for t in s.tasks}
DEFAULT_PAIRS: tuple[tuple[str, ...], ...] = tuple(s.tasks for s in SCENES.values())
DEFAULT_TASKS: tuple[str, ...] = tuple(t for pair in DEFAULT_PAIRS for t in pair)

TASK_DESCRIPTIONS: dict[str, str] = {
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "window-open-v3": "open the window",
    "window-close-v3": "close the window",
    "handle-press-v3": "press the handle down",
    "handle-pull-v3": "pull the handle up",
    "faucet-open-v3": "turn the faucet open",
    "faucet-close-v3": "turn the faucet closed",
    "door-lock-v3": "lock the door",
    "door-unlock-v3": "unlock the door",
}


# ----------------------------------------------------------------------------------------------------
# task names (no MetaWorld import: LeRobot ships the MT50 task list as JSON)


@functools.cache
def _lerobot_metaworld_descriptions() -> dict[str, str]:
    """MetaWorld v3 task name -> LeRobot's description, from LeRobot's ``metaworld_config.json``.

    Read as JSON rather than through ``lerobot.envs.metaworld``, which imports MetaWorld at import time.
    """
    import lerobot.envs

    path = Path(lerobot.envs.__file__).parent / "metaworld_config.json"
    with open(path) as f:
        return dict(json.load(f)["TASK_DESCRIPTIONS"])


def known_task_names() -> list[str]:
    """All MetaWorld v3 task names this suite accepts."""
    return sorted(set(_lerobot_metaworld_descriptions()) | set(TASK_DESCRIPTIONS))


def parse_tasks(task: str | Sequence[str] | None, argument: str = "--env.task") -> list[str]:
    """Turn ``"a,b"`` (or a list) into a validated, duplicate-free task list; ``None``/empty = the pairs."""
    if (
        task is None
        or (isinstance(task, str) and not task.strip())
        or (not isinstance(task, str) and not task)
    ):
        return list(DEFAULT_TASKS)
    return common.parse_tasks(task, known_task_names(), flag=argument)


def task_description(task: str) -> str:
    """Natural-language instruction for ``task`` (also the dataset's ``task`` string)."""
    if task in TASK_DESCRIPTIONS:
        return TASK_DESCRIPTIONS[task]
    desc = _lerobot_metaworld_descriptions().get(task)
    if desc is None:
        raise SuiteConfigError(
            f"unknown MetaWorld v3 task {task!r}; allowed: {', '.join(known_task_names())}."
        )
    return desc[0].lower() + desc[1:]


def check_episode_length(value: int, flag: str) -> None:
    """MetaWorld raises once an episode passes its ``max_path_length`` (500 steps): refuse longer ones."""
    if not 1 <= int(value) <= _METAWORLD_MAX_PATH_LENGTH:
        raise SuiteConfigError(
            f"{flag}={value} must be in [1, {_METAWORLD_MAX_PATH_LENGTH}] steps (MetaWorld's max_path_length); "
            f"the default {DEFAULT_EPISODE_LENGTH} covers the slowest expert."
        )


def pairs_in(tasks: Sequence[str]) -> list[tuple[str, ...]]:
    """The built-in scenes' task groups that ``tasks`` contains completely (the conflicting pairs)."""
    return [s.tasks for s in SCENES.values() if all(t in tasks for t in s.tasks)]


# ----------------------------------------------------------------------------------------------------
# lazy MetaWorld access


@functools.cache
def _metaworld() -> tuple[dict[str, type], dict[str, type], type]:
    """Import MetaWorld once: (task -> env class, task -> scripted policy class, Task).

    Also repairs MetaWorld 3.0.0 under MuJoCo >= 3.5/4.x, where a weld's ``eq_data`` grew from 11 to 12
    values (``mjNEQDATA``): MetaWorld's ``reset_mocap_welds`` assigns 11 and crashes every env
    constructor. The replacement writes the same 11 values and zeroes the new flag (which would make
    ``mj_setConst`` recompute the relative pose), i.e. MetaWorld's weld exactly.
    """
    import mujoco
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP
    from metaworld.sawyer_xyz_env import SawyerMocapBase
    from metaworld.types import Task

    if mujoco.mjNEQDATA != 11 and not getattr(SawyerMocapBase.reset_mocap_welds, "_anchors_patched", False):
        weld = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])

        def reset_mocap_welds(self: Any) -> None:
            if self.model.nmocap > 0 and self.model.eq_data is not None:
                for i in range(self.model.eq_data.shape[0]):
                    if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                        self.model.eq_data[i] = 0.0
                        self.model.eq_data[i][: weld.size] = weld
            mujoco.mj_forward(self.model, self.data)

        reset_mocap_welds._anchors_patched = True  # type: ignore[attr-defined]
        SawyerMocapBase.reset_mocap_welds = reset_mocap_welds
        logger.debug("patched MetaWorld reset_mocap_welds for mjNEQDATA=%d", mujoco.mjNEQDATA)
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
        cond_names=tuple(conditioning.conditioning_names(kind, list(tasks))),
    )


def conditioning_vector(task: str, tasks: Sequence[str], kind: str) -> np.ndarray:
    """One-hot position of ``task`` in ``tasks`` or the language embedding of its instruction."""
    return conditioning.conditioning_vector(kind, list(tasks), task, task_description(task))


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
        self.tasks = parse_tasks(tasks if tasks is not None else [task], argument="tasks")
        if task not in self.tasks:
            raise ValueError(f"`task` {task!r} is not in `tasks` {self.tasks}; add it to the vocabulary")
        check_episode_length(episode_length, "episode_length")
        common.check_choice("obs_type", obs_type, OBS_TYPES)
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
        self._cond = conditioning_vector(task, self.tasks, conditioning)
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
        """Upright ``render_size`` RGB frame (uint8 HWC); needs ``MUJOCO_GL=egl`` on a headless machine."""
        # MetaWorld's corner2 camera renders upside down (LeRobot flips it the same way).
        return np.ascontiguousarray(np.flip(self.metaworld_env.render(), (0, 1)))

    def close(self) -> None:
        if self._mw is not None:
            self._mw.close()
            self._mw = None


# ----------------------------------------------------------------------------------------------------
# the scripted suite (generator protocol, envs/base.py)


class MetaWorldExpert:
    """The shipped ``metaworld.policies`` policy of the env's task, fed MetaWorld's own observation."""

    def __init__(self, task: str) -> None:
        _, policies, _ = _metaworld()
        if task not in policies:
            raise ValueError(f"MetaWorld ships no scripted policy for {task!r}")
        self.task = task
        self.policy = policies[task]()

    def __call__(self, env: Any, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        inner = env.unwrapped
        if not isinstance(inner, MetaWorldPairsGymEnv) or inner.raw_obs is None:
            raise ValueError(
                "the expert needs a reset MetaWorldPairsGymEnv (from MetaWorldPairsSuite.make_env)"
            )
        with warnings.catch_warnings():
            # The shipped policies use gains that saturate the [-1, 1] action box on purpose and warn
            # on every such step; we clip, as MetaWorld does.
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
            action = self.policy.get_action(inner.raw_obs)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


@register_suite(SUITE_NAME)
class MetaWorldPairsSuite:
    """``ScriptedSuite`` for ``metaworld_pairs`` (see ``envs/base.py``); picklable (async vector envs)."""

    name = SUITE_NAME
    fps = FPS

    def __init__(
        self,
        tasks: str | Sequence[str] | None = None,
        conditioning: str = "onehot",
        episode_length: int = DEFAULT_EPISODE_LENGTH,
        obs_type: str = "state",
        render_size: int = 84,
    ) -> None:
        common.check_choice("conditioning", conditioning, CONDITIONING_MODES)
        common.check_choice("obs_type", obs_type, OBS_TYPES)
        check_episode_length(episode_length, "episode_length")
        self.tasks = parse_tasks(tasks, argument="tasks")
        self.conditioning = conditioning
        self.episode_length = int(episode_length)
        self.obs_type = obs_type
        self.render_size = int(render_size)

    def task_names(self) -> list[str]:
        return list(self.tasks)

    @staticmethod
    def allowed_task_names() -> list[str]:
        """Every task name this suite accepts in ``tasks`` (all MetaWorld v3 tasks), beyond the defaults."""
        return known_task_names()

    def task_description(self, task: str) -> str:
        return task_description(task)

    def make_env(self, task: str) -> MetaWorldPairsGymEnv:
        return MetaWorldPairsGymEnv(
            task,
            tasks=self.tasks,
            conditioning=self.conditioning,
            episode_length=self.episode_length,
            obs_type=self.obs_type,
            render_size=self.render_size,
        )

    def make_expert(self, env: Any) -> Callable[[Any, dict[str, np.ndarray]], np.ndarray]:
        return MetaWorldExpert(env.unwrapped.task)

    def features(self) -> dict[str, dict]:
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

    ``create_envs(n_envs)`` returns ``{"metaworld_pairs": {i: VectorEnv}}`` with ``i`` the position in
    ``task`` and ``n_envs`` rollouts per task (``envs/common.py``). Features come from the suite, so env
    and dataset feature names and shapes agree by construction.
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
        common.check_choice("--env.conditioning", self.conditioning, CONDITIONING_MODES)
        common.check_choice("--env.obs_type", self.obs_type, OBS_TYPES)
        check_episode_length(self.episode_length, "--env.episode_length")
        parse_tasks(self.task, argument="--env.task")  # fail early, naming the flag
        self.init_suite_features()

    def suite_kwargs(self) -> dict[str, Any]:
        return {
            "tasks": parse_tasks(self.task, argument="--env.task"),
            "conditioning": self.conditioning,
            "episode_length": self.episode_length,
            "obs_type": self.obs_type,
            "render_size": self.render_size,
        }
