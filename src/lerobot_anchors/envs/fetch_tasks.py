"""The ``fetch_goals`` task table: ten hidden-goal block tasks on one Fetch table (no simulator, no LeRobot).

Its own module so that the suite (``fetch_goals``), the MuJoCo env (``fetch_sim``) and the measurement
script all read it without importing each other. Axes (the robot looks along +x): ``far`` = +x,
``near`` = -x, ``left`` = +y, ``right`` = -y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
