"""Evaluate a policy on a set of tasks in a LeRobot env, with LeRobot's own eval functions.

Why fresh envs every time: ``eval_policy_all`` closes every env it evaluates, so each evaluation makes
its own with ``make_env`` (as ``lerobot_train`` does). Why a seeded context: evaluation samples the
diffusion noise from torch's global RNG; forking it keeps evaluation reproducible *and* leaves the
training RNG untouched, so a resumed run trains exactly like an uninterrupted one.

Envs are always built with the installed LeRobot's own ``lerobot.envs.make_env``, which accepts the
plugin's env types on both supported versions (``envs/lerobot_env.py``: ``create_envs`` on 0.6.1,
``sim_settings`` on 0.7). Only the shape of its result differs — ``{suite: {i: env}}`` vs
``{task: {0: env}}`` — so tasks are found by the text each env reports, never by position.

LeRobot's own env types work the same way (``--env.type=metaworld``, ``--env.type=libero``, ...): their
envs report ``task_description`` too, so a dataset recorded in such an env (its ``task`` strings are the
env's descriptions, as LeRobot's LIBERO and Meta-World datasets are) is matched by text. What a stock type
needs from us is in :func:`prepare_env_type` (docs/libero.md).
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


def prepare_env_type(env_cfg) -> None:
    """Make the installed simulator of a stock LeRobot env type usable before ``make_env`` builds it.

    ``metaworld``: MetaWorld 3.0.0's mocap weld no longer fits MuJoCo >= 3.17's ``eq_data`` rows, and every
    env constructor then raises "could not broadcast input array from shape (11,) into shape (12,)";
    :func:`lerobot_anchors.envs.sim_fixes.patch_metaworld_mocap_welds` (also used by our own Meta-World
    suite) writes MetaWorld's own weld. Envs are stepped in this process (``use_async_envs=False``), so the
    patch reaches them. Other types need nothing.
    """
    if getattr(env_cfg, "type", None) == "metaworld":
        from lerobot_anchors.envs.sim_fixes import patch_metaworld_mocap_welds

        patch_metaworld_mocap_welds()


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

    prepare_env_type(env_cfg)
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


def _episode_cap_kwargs(eval_fn, envs: dict, max_episode_steps: int | None) -> dict:
    """How to cap rollouts at ``max_episode_steps`` with the installed LeRobot.

    LeRobot 0.7's ``eval_policy_all`` takes ``max_episode_steps``; 0.6.1's reads the cap only from each
    env's ``_max_episode_steps`` (``env.call``), so there it is lowered on the (in-process) single envs.
    """
    import inspect

    if max_episode_steps is None:
        return {}
    if "max_episode_steps" in inspect.signature(eval_fn).parameters:
        return {"max_episode_steps": int(max_episode_steps)}
    for group_envs in envs.values():
        for vec in group_envs.values():
            for single in getattr(vec, "envs", ()):
                for env in {id(single): single, id(single.unwrapped): single.unwrapped}.values():
                    own = getattr(env, "_max_episode_steps", None)
                    env._max_episode_steps = min(own, max_episode_steps) if own else max_episode_steps
    return {}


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
    max_episode_steps: int | None = None,
) -> dict[str, dict]:
    """Success rate per task (dataset task string -> {"success": float, "successes": [...]}).

    ``max_episode_steps`` caps every rollout below the env's own episode length (LeRobot 0.7's
    ``--eval.max_episode_steps``): e.g. LeRobot's Meta-World env always runs 500 steps, LIBERO-Goal 300.
    """
    from lerobot.envs import close_envs, make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.utils.random_utils import seeded_context

    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps={max_episode_steps} must be >= 1 (or None: the env's own length).")
    wanted = {(task_map[t].group, task_map[t].task_id): t for t in tasks}
    prepare_env_type(env_cfg)
    envs = make_env(env_cfg, n_envs=min(batch_size, n_episodes), use_async_envs=False)
    selected: dict[str, dict] = {}
    try:
        for group, group_envs in envs.items():
            for task_id, vec in group_envs.items():
                if (group, task_id) in wanted:
                    selected.setdefault(group, {})[task_id] = vec
        env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
        cap = _episode_cap_kwargs(eval_policy_all, selected, max_episode_steps)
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
                **cap,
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
