"""The ``metaworld_pairs`` experts: MetaWorld's shipped scripted policies, fed MetaWorld's own observation."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from lerobot_anchors.envs.metaworld_sim import MetaWorldPairsGymEnv, _metaworld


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
