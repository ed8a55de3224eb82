"""Measure the ``metaworld_pairs`` experts: the numbers in ``docs/suites_metaworld.md``.

``python benchmarks/measure_metaworld_pairs.py --episodes 100`` prints, per task, the expert's success
rate and steps to success from the shared intermediate starts, a do-nothing baseline, the object travel
each task needs at least, the wall time per episode, and, per pair, how different the two experts' first
actions are on the identical start observation (the conflict the policy must resolve from conditioning).
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from tqdm import tqdm

from lerobot_anchors.envs.metaworld_pairs import MetaWorldPairsSuite
from lerobot_anchors.envs.metaworld_scenes import DEFAULT_TASKS, TASK_TO_SCENE, pairs_in

logger = logging.getLogger(__name__)


@dataclass
class TaskStats:
    task: str
    episodes: int
    success_rate: float
    steps_mean: float  # over successful episodes
    steps_median: float
    steps_max: int
    noop_success_rate: float
    min_travel: float | None  # joint units (m or rad) the object must move at least, from the start range
    seconds_per_episode: float


@dataclass
class PairStats:
    pair: tuple[str, str]
    first_action_l2: float  # mean over seeds, xyz part of the action
    diverge_step_median: float  # first step at which the two experts' actions differ by > 0.1 (L2, xyz)


def min_travel(task: str) -> float | None:
    """The smallest joint distance from the scene's start range to ``task``'s success region at rest."""
    scene = TASK_TO_SCENE.get(task)
    if scene is None:
        return None
    lo, hi = scene.joint_range
    s_lo, s_hi = scene.success_at_rest[task]
    return float(s_lo - hi) if s_lo >= hi else float(lo - s_hi)


def measure_task(
    suite: MetaWorldPairsSuite, task: str, episodes: int, seed0: int = 0, noop_episodes: int = 10
) -> TaskStats:
    env = suite.make_env(task)
    successes, steps = [], []
    t0 = time.perf_counter()
    for seed in range(seed0, seed0 + episodes):
        obs, _ = env.reset(seed=seed)
        expert = suite.make_expert(env)
        n = 0
        while n < suite.episode_length:
            obs, _, terminated, truncated, info = env.step(expert(env, obs))
            n += 1
            if terminated or truncated:
                break
        successes.append(bool(info["is_success"]))
        steps.append(n)
    seconds = (time.perf_counter() - t0) / episodes
    noop = []
    for seed in range(seed0, seed0 + noop_episodes):
        env.reset(seed=seed)
        info = {"is_success": False}
        for _ in range(suite.episode_length):
            _, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
            if terminated or truncated:
                break
        noop.append(bool(info["is_success"]))
    env.close()
    ok_steps = [s for s, ok in zip(steps, successes) if ok] or [0]
    return TaskStats(
        task=task,
        episodes=episodes,
        success_rate=float(np.mean(successes)),
        steps_mean=float(np.mean(ok_steps)),
        steps_median=float(np.median(ok_steps)),
        steps_max=int(max(ok_steps)),
        noop_success_rate=float(np.mean(noop)),
        min_travel=min_travel(task),
        seconds_per_episode=seconds,
    )


def measure_pair(suite: MetaWorldPairsSuite, pair: Sequence[str], seeds: Sequence[int]) -> PairStats:
    """Run both experts from the same start; compare their xyz actions step by step."""
    envs = [suite.make_env(t) for t in pair]
    first, diverge = [], []
    for seed in seeds:
        actions = []
        for env in envs:
            obs, _ = env.reset(seed=seed)
            expert = suite.make_expert(env)
            acts = []
            for _ in range(suite.episode_length):
                a = expert(env, obs)
                acts.append(a[:3])
                obs, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    break
            actions.append(np.array(acts))
        n = min(len(a) for a in actions)
        gap = np.linalg.norm(actions[0][:n] - actions[1][:n], axis=1)
        first.append(float(gap[0]))
        over = np.nonzero(gap > 0.1)[0]
        diverge.append(int(over[0]) if over.size else n)
    for env in envs:
        env.close()
    return PairStats(
        pair=(pair[0], pair[1]),
        first_action_l2=float(np.mean(first)),
        diverge_step_median=float(np.median(diverge)),
    )


def to_markdown(tasks: list[TaskStats], pairs: list[PairStats]) -> str:
    lines = [
        "| task | expert success | steps to success mean / median / max | do-nothing success "
        "| min object travel | s / episode |",
        "|---|---|---|---|---|---|",
    ]
    for s in tasks:
        travel = "-" if s.min_travel is None else f"{s.min_travel:.3f}"
        lines.append(
            f"| {s.task} | {100 * s.success_rate:.0f} % ({s.episodes}) | {s.steps_mean:.1f} / "
            f"{s.steps_median:.0f} / {s.steps_max} | {100 * s.noop_success_rate:.0f} % | {travel} "
            f"| {s.seconds_per_episode:.3f} |"
        )
    lines += ["", "| pair | first-action L2 (xyz) | experts diverge at step (median) |", "|---|---|---|"]
    for p in pairs:
        lines.append(f"| {' / '.join(p.pair)} | {p.first_action_l2:.3f} | {p.diverge_step_median:.0f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS), help="comma-separated v3 task names")
    parser.add_argument("--episodes", type=int, default=100, help="seeded expert episodes per task")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--pair-seeds", type=int, default=20, help="seeds for the pair comparison")
    parser.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes} must be >= 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    suite = MetaWorldPairsSuite(args.tasks)
    tasks = [measure_task(suite, t, args.episodes, args.seed) for t in tqdm(suite.task_names(), desc="tasks")]
    seeds = range(args.seed, args.seed + args.pair_seeds)
    pairs = [measure_pair(suite, p, seeds) for p in tqdm(pairs_in(suite.task_names()), desc="pairs")]
    if args.json:
        import json

        print(
            json.dumps({"tasks": [asdict(s) for s in tasks], "pairs": [asdict(p) for p in pairs]}, indent=1)
        )
    else:
        print(to_markdown(tasks, pairs))


if __name__ == "__main__":
    main()
