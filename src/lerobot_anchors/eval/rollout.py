"""Evaluate a policy on a set of tasks in a LeRobot env, with LeRobot's own eval functions.

Why fresh envs every time: ``eval_policy_all`` closes every env it evaluates, so each evaluation makes
its own with ``make_env`` (as ``lerobot_train`` does). Why a seeded context: evaluation samples the
diffusion noise from torch's global RNG; forking it keeps evaluation reproducible *and* leaves the
training RNG untouched, so a resumed run trains exactly like an uninterrupted one.

Envs are always built with the installed LeRobot's own ``lerobot.envs.make_env``, which accepts the
plugin's env types on both supported versions (``envs/lerobot_env.py``: ``create_envs`` on 0.6.1,
``sim_settings`` on 0.7). Only the shape of its result differs — ``{suite: {i: env}}`` vs
``{task: {0: env}}`` — so tasks are found by the text each env reports, never by position.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EnvTask:
    """Where a dataset task lives in the env dict returned by ``make_env``."""

    group: str
    task_id: int
    description: str


def _call_task_description(vec_env) -> str:
    """The instruction ``vec_env`` reports, read after a ``reset()``: LeRobot 0.7's ``LocalVectorEnv``
    knows it only from a reset (before one, ``call`` raises), and for 0.6.1's vector envs the reset is
    harmless (every evaluation resets with its own seeds)."""
    vec_env.reset(seed=0)
    for attr in ("task_description", "task"):
        try:
            values = vec_env.call(attr)
        except (AttributeError, NotImplementedError):
            continue
        if values and isinstance(values[0], str):
            return values[0]
    return ""


def discover_env_tasks(env_cfg) -> dict[str, EnvTask]:
    """Map each env task's text (as LeRobot's eval reads it) to its (group, id).

    Builds (and resets) one env per task, once per run, to read the text through the same ``call`` that
    ``eval_policy_all`` uses.
    """
    from lerobot.envs import close_envs, make_env

    envs = make_env(env_cfg, n_envs=1, use_async_envs=False)
    try:
        found: dict[str, EnvTask] = {}
        for group, tasks in envs.items():
            for task_id, vec in tasks.items():
                desc = _call_task_description(vec)
                found[desc] = EnvTask(group, task_id, desc)
        return found
    finally:
        close_envs(envs)


def match_tasks_to_env(tasks: list[str], env_tasks: dict[str, EnvTask], env_type: str) -> dict[str, EnvTask]:
    missing = [t for t in tasks if t not in env_tasks]
    if missing:
        raise ValueError(
            f"--env.type={env_type} has no task whose description matches {missing}; the env's tasks are "
            f"{sorted(env_tasks)}. Pass an --env.task list that covers the dataset's tasks."
        )
    return {t: env_tasks[t] for t in tasks}


def evaluate_tasks(
    policy,
    env_cfg,
    policy_cfg,
    tasks: list[str],
    task_map: dict[str, EnvTask],
    *,
    preprocessor,
    postprocessor,
    n_episodes: int,
    batch_size: int,
    seed: int,
) -> dict[str, dict]:
    """Success rate per task (dataset task string -> {"success": float, "successes": [...]})."""
    from lerobot.envs import close_envs, make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.utils.random_utils import seeded_context

    wanted = {(task_map[t].group, task_map[t].task_id): t for t in tasks}
    envs = make_env(env_cfg, n_envs=min(batch_size, n_episodes), use_async_envs=False)
    selected: dict[str, dict] = {}
    try:
        for group, group_envs in envs.items():
            for task_id, vec in group_envs.items():
                if (group, task_id) in wanted:
                    selected.setdefault(group, {})[task_id] = vec
        env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
        with seeded_context(seed), torch.no_grad():
            info = eval_policy_all(
                envs=selected,
                policy=policy,
                env_preprocessor=env_pre,
                env_postprocessor=env_post,
                preprocessor=preprocessor,
                postprocessor=postprocessor,
                n_episodes=n_episodes,
                start_seed=seed,
            )
    finally:
        close_envs(envs)  # closes the unselected ones; closing twice is harmless
    results: dict[str, dict] = {}
    for entry in info["per_task"]:
        task = wanted[(entry["task_group"], entry["task_id"])]
        successes = [bool(s) for s in entry["metrics"]["successes"]]
        results[task] = {
            "success": float(np.mean(successes)) if successes else float("nan"),
            "successes": successes,
        }
    return results
