"""``metaworld_pairs`` scenes and task names: which MetaWorld v3 tasks share a scene, how their starts are
shared, and what each is called (no MetaWorld, MuJoCo or LeRobot import).

See ``docs/suites_metaworld.md`` for how the start ranges were measured.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field

from lerobot_anchors import compat
from lerobot_anchors.envs.common import SuiteConfigError, parse_tasks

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

    Read as JSON rather than through LeRobot's MetaWorld module, which imports MetaWorld at import time;
    the file moved between LeRobot 0.6 and 0.7 (``compat.lerobot_metaworld_config_path``).
    """
    with open(compat.lerobot_metaworld_config_path()) as f:
        return dict(json.load(f)["TASK_DESCRIPTIONS"])


def known_task_names() -> list[str]:
    """All MetaWorld v3 task names this suite accepts."""
    return sorted(set(_lerobot_metaworld_descriptions()) | set(TASK_DESCRIPTIONS))


def parse_task_list(task: str | Sequence[str] | None, flag: str = "--env.task") -> list[str]:
    """``common.parse_tasks`` over every MetaWorld v3 task name, defaulting to the built-in pairs."""
    return parse_tasks(task, known_task_names(), flag=flag, default=DEFAULT_TASKS)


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
