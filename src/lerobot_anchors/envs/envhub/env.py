"""EnvHub entry point of the plugin's suites for LeRobot 0.7 (``--env.type=fetch_goals|metaworld_pairs``).

LeRobot 0.7 builds every env from its config's ``sim_settings()``; the plugin's env types point its
``envhub`` integration at this file (``hub_path`` = this folder, ``make_env_kwargs`` = the suite name and
options). LeRobot loads it by path, so it only forwards to the installed package, whose objects are
importable (and picklable) in LeRobot's env worker processes.
"""

from __future__ import annotations

from typing import Any

from lerobot_anchors.envs.lerobot_env import hub_make_env, hub_sim_settings


def make_env(
    n_envs: int = 1, use_async_envs: bool = False, *, suite: str, suite_kwargs: dict[str, Any]
) -> dict[str, Any]:
    """``{task: {0: SyncVectorEnv}}``: one suite per task of ``suite_kwargs['tasks']``."""
    return hub_make_env(n_envs, use_async_envs, suite, suite_kwargs)


def sim_settings(task: str, *, suite: str, suite_kwargs: dict[str, Any]) -> dict[str, Any]:
    """fps, control mode, names and features of ``suite`` (the same for each of its tasks)."""
    return hub_sim_settings(suite, suite_kwargs)
