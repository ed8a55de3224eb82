"""Closed-loop scripted experts for ``fetch_goals`` (P-control on the mocap position deltas).

They read privileged state (block, gripper, hidden goal) from the env and re-plan every step, so a push
that drifts sideways is re-approached and a dropped block is re-grasped. Both hold still once the block
is at the goal: the demos then teach the policy to stop, which LeRobot's fixed-length rollouts need.

Fetch actions are ``[dx, dy, dz, gripper]`` in [-1, 1]; position deltas are scaled by 5 cm per step and
``gripper`` > 0 opens, < 0 closes the fingers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_STEP = 0.05  # metres per unit action (Fetch's ``pos_ctrl *= 0.05``)
_BLOCK_HALF = 0.025
_HOVER = 0.07  # clearance above the block when moving over it
_PUSH_BACKOFF = 0.05  # gripper centre behind the block centre when pushing
_HOLD_TOL = 0.015  # block-to-goal distance at which the expert stops and holds


def _move(grip: np.ndarray, target: np.ndarray, gripper: float, gain: float = 1.0) -> np.ndarray:
    delta = np.clip(gain * (np.asarray(target) - grip) / _STEP, -1.0, 1.0)
    return np.array([*delta, gripper], dtype=np.float32)


class FetchExpert:
    """Expert for one episode; ``kind`` is ``push`` (slide on the table) or ``carry`` (grasp and lift)."""

    def __init__(self, kind: str) -> None:
        if kind not in ("push", "carry"):
            raise ValueError(f"kind={kind!r} must be 'push' or 'carry'.")
        self.kind = kind
        self.phase = "approach"
        self._grasp_steps = 0

    def __call__(self, env: Any, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        u = env.unwrapped
        grip, block, goal = u.gripper_pos, u.block_pos, u.goal
        return self._push(grip, block, goal) if self.kind == "push" else self._carry(grip, block, goal, u)

    # -- push: rise, go behind the block (opposite the goal), descend, push; re-approach on lateral error --
    def _push(self, grip: np.ndarray, block: np.ndarray, goal: np.ndarray) -> np.ndarray:
        to_goal = goal[:2] - block[:2]
        dist = float(np.linalg.norm(to_goal))
        if dist < _HOLD_TOL:
            self.phase = "hold"
        if self.phase == "hold":
            if dist > 2 * _HOLD_TOL:  # pushed off the goal (rare): start over
                self.phase = "approach"
            else:
                return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
        d = to_goal / max(dist, 1e-6)
        contact = block[:2] - d * _PUSH_BACKOFF
        push_z = block[2]
        hover_z = block[2] + _HOVER
        rel = grip[:2] - block[:2]
        lateral = abs(float(d[0] * rel[1] - d[1] * rel[0]))
        along = float(rel @ d)  # negative = behind the block
        if self.phase == "push" and (lateral > 0.03 or along > -0.02):
            self.phase = "rise"
        if self.phase == "rise":
            if grip[2] > hover_z - 0.01:
                self.phase = "approach"
            else:
                return _move(grip, np.array([grip[0], grip[1], hover_z]), -1.0)
        if self.phase == "approach":
            target = np.array(
                [
                    contact[0],
                    contact[1],
                    max(hover_z, grip[2]) if np.linalg.norm(grip[:2] - contact) > 0.02 else hover_z,
                ]
            )
            if np.linalg.norm(grip[:2] - contact) < 0.012:
                self.phase = "descend"
            else:
                return _move(grip, target, -1.0)
        if self.phase == "descend":
            target = np.array([contact[0], contact[1], push_z])
            if abs(grip[2] - push_z) < 0.01:
                self.phase = "push"
            else:
                return _move(grip, target, -1.0)
        # push: aim the gripper at the contact point of the block *at the goal*, at most 3 cm per step
        step = min(dist, 0.03)
        target_xy = block[:2] + d * (step - _PUSH_BACKOFF)
        return _move(grip, np.array([target_xy[0], target_xy[1], push_z]), -1.0)

    # -- carry: over the block, descend open, close, carry the block to the goal, hold --
    def _carry(self, grip: np.ndarray, block: np.ndarray, goal: np.ndarray, u: Any) -> np.ndarray:
        held = np.linalg.norm(block - grip) < 0.02 and u.finger_width < 2 * _BLOCK_HALF + 0.004
        if self.phase in ("carry", "hold") and not held:
            self.phase = "approach"  # dropped: re-grasp
        if self.phase == "approach":
            over = np.array([block[0], block[1], block[2] + _HOVER])
            if np.linalg.norm(grip[:2] - block[:2]) < 0.01:
                self.phase = "descend"
            else:
                return _move(grip, np.array([block[0], block[1], max(grip[2], over[2])]), 1.0)
        if self.phase == "descend":
            if abs(grip[2] - block[2]) < 0.008:
                self.phase = "grasp"
                self._grasp_steps = 0
            else:
                return _move(grip, np.array([block[0], block[1], block[2]]), 1.0)
        if self.phase == "grasp":
            self._grasp_steps += 1
            if self._grasp_steps >= 3:
                self.phase = "carry"
            return _move(grip, block, -1.0)
        if self.phase == "carry" and np.linalg.norm(goal - block) < _HOLD_TOL:
            self.phase = "hold"
        if self.phase == "hold":
            if np.linalg.norm(goal - block) > 2 * _HOLD_TOL:
                self.phase = "carry"
            else:
                return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
        return _move(grip, grip + (goal - block), -1.0)
