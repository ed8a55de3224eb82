"""The contract between a scripted task suite, the dataset generator and the LeRobot env types.

A suite is a family of tasks that share one MuJoCo scene (homogeneous tasks) and differ only in what
the policy is asked to do. It provides single (non-vector) gymnasium envs that emit LeRobot-style
observations, and a scripted expert per task. Both the generator (``data/generate.py``) and the LeRobot
env types (``envs/lerobot_env.py``, on every supported LeRobot) are written against this protocol only.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

# An expert maps the env (it may read privileged simulator state, e.g. the hidden goal) and the last
# observation to an action. It is stateful per episode: ``make_expert`` is called once per episode.
Expert = Callable[[Any, dict[str, np.ndarray]], np.ndarray]


class ScriptedSuite(Protocol):
    name: str  # the env type, e.g. "fetch_goals"
    fps: int
    episode_length: int  # max steps per episode

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """HWC shape of a single env's ``render()`` (LeRobot 0.7 records eval videos from it)."""

    def task_names(self) -> list[str]:
        """Short task names in conditioning-vocabulary order (one-hot position = list position)."""

    def task_description(self, task: str) -> str:
        """Language instruction; also the dataset's ``task`` string and ``env.call('task_description')``."""

    def make_env(self, task: str) -> Any:
        """A single gymnasium env for ``task``: ``reset(seed=...)`` -> obs dict with ``agent_pos`` and
        ``environment_state`` (float32), ``step`` -> ``info['is_success']``."""

    def make_expert(self, env: Any) -> Expert:
        """A fresh scripted expert for one episode of ``env``."""

    def features(self) -> dict[str, dict]:
        """LeRobot dataset features for ``observation.state``, ``observation.environment_state``, ``action``."""
