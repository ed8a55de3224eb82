"""Measure the ``fetch_goals`` experts: the numbers in ``docs/suites.md``.

::

    python benchmarks/measure_fetch_goals.py --episodes=50 [--seed=0] [--tasks=push_left,lift_center]

Runs full ``episode_length`` episodes with the seeds the dataset generator would use
(:func:`lerobot_anchors.data.generate.episode_seed`) and prints a markdown table: success at any step
(what LeRobot's eval counts), success at the last step (the expert held the block), steps to the first
success, and the wall time per env step (sim + expert).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from lerobot_anchors.data.generate import episode_seed
from lerobot_anchors.envs.fetch_goals import TASK_NAMES, FetchGoalsSuite


def measure(tasks: list[str], episodes: int, seed: int = 0) -> list[dict]:
    suite = FetchGoalsSuite()
    rows = []
    for task in tqdm(tasks, desc="tasks"):
        env = suite.make_env(task)
        env.reset(seed=0)  # builds the simulator (deferred to first use) outside the timed loop
        ever, final, first, steps, t0 = 0, 0, [], 0, time.perf_counter()
        for ep in range(episodes):
            obs, _ = env.reset(seed=episode_seed(seed, task, ep))
            expert = suite.make_expert(env)
            hit = None
            for t in range(suite.episode_length):
                obs, _, _, _, info = env.step(expert(env, obs))
                steps += 1
                if info["is_success"] and hit is None:
                    hit = t + 1
            ever += hit is not None
            final += bool(info["is_success"])
            if hit is not None:
                first.append(hit)
        env.close()
        rows.append(
            {
                "task": task,
                "ever": ever / episodes,
                "final": final / episodes,
                "steps_mean": float(np.mean(first)) if first else float("nan"),
                "steps_max": max(first) if first else -1,
                "ms_per_step": 1000 * (time.perf_counter() - t0) / steps,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", default=",".join(TASK_NAMES))
    args = parser.parse_args()
    rows = measure([t for t in args.tasks.split(",") if t], args.episodes, args.seed)
    print("| task | success (any step) | success (last step) | steps to success (mean / max) | ms/step |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| `{r['task']}` | {100 * r['ever']:.0f} % | {100 * r['final']:.0f} % | "
            f"{r['steps_mean']:.1f} / {r['steps_max']} | {r['ms_per_step']:.2f} |"
        )


if __name__ == "__main__":
    main()
