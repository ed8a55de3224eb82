"""The main job: RandER vs AnchorER on a homogeneous fetch_goals sequence, side by side.

1. Generates a multi-task LeRobot dataset from the scripted MuJoCo experts (once).
2. Runs the continual trainer twice at the same buffer budget — ``random`` (RandER) and ``anchor``
   (AnchorER) — as two single-threaded processes side by side (one per core).
3. Prints both success matrices, FWT / NBT / AUC, and the forgetting on the most conflicting pairs.

Rerunning resumes whatever is unfinished. ``--quick`` is a smoke version (tiny steps) for CI-like checks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from lerobot_anchors.eval.metrics import pairwise_delta

# The resumable job runner is shared with the studies (benchmarks/jobs.py).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from jobs import CPU_POLICY, Job, format_matrix, load_run, run_jobs, tracking_off  # noqa: E402

DEFAULT_TASKS = ["push_left", "push_right", "push_far"]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/demo"))
    p.add_argument(
        "--tasks", default=",".join(DEFAULT_TASKS), help="fetch_goals task names, in training order"
    )
    p.add_argument("--episodes", type=int, default=50, help="expert demos per task")
    p.add_argument("--steps", type=int, default=600, help="training steps per task")
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--budget", type=float, default=0.05, help="buffer size, fraction of past training frames")
    p.add_argument("--replay_share", type=float, default=0.5)
    p.add_argument("--anchor_share", type=float, default=0.2)
    p.add_argument("--eval_episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--quick", action="store_true", help="smoke run: 2 tasks, few steps, tiny eval")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.quick:
        args.tasks, args.episodes, args.steps, args.eval_episodes = "push_left,push_right", 6, 20, 2
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    out = args.out.resolve()
    data_root = out / "data" / "fetch_goals"
    t_start = time.time()

    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite("fetch_goals", tasks=tasks)
    if not (data_root / "meta" / "info.json").exists():
        print(f"[demo] generating {args.episodes} expert demos per task for {tasks} ...", flush=True)
        generate_dataset(
            suite,
            tasks,
            episodes_per_task=args.episodes,
            repo_id="local/fetch_goals_demo",
            root=data_root,
            seed=0,
        )
    descriptions = [suite.task_description(t) for t in tasks]

    common = [
        "--dataset.repo_id=local/fetch_goals_demo",
        f"--dataset.root={data_root}",
        *CPU_POLICY,
        f"--policy.optimizer_lr={args.lr}",
        "--env.type=fetch_goals",
        f"--env.task={','.join(tasks)}",
        f"--continual.tasks=[{','.join(descriptions)}]",
        f"--continual.steps_per_task={args.steps}",
        f"--batch_size={args.batch_size}",
        f"--continual.buffer.budget={args.budget}",
        "--continual.buffer.unit=fraction",
        f"--continual.replay_share={args.replay_share}",
        f"--continual.anchor.anchor_share={args.anchor_share}",
        f"--continual.eval.n_episodes={args.eval_episodes}",
        "--continual.eval.batch_size=10",
        "--continual.heldout_episodes=2" if not args.quick else "--continual.heldout_episodes=1",
        f"--seed={args.seed}",
        "--log_freq=200",
        *tracking_off(),
    ]
    jobs = [
        Job("RandER", out / "runs" / "random", [*common, "--continual.sampler=random"]),
        Job("AnchorER", out / "runs" / "anchor", [*common, "--continual.sampler=anchor"]),
    ]
    codes = run_jobs(jobs, parallel=2, log_dir=out / "logs")
    if any(codes.values()):
        print(
            f"[demo] a run failed: {codes}; see {out / 'logs'}. Rerun this command to resume.",
            file=sys.stderr,
        )
        return 1

    runs = {j.name: load_run(j.out_dir) for j in jobs}
    print(report(runs, tasks, top_n=min(2, len(tasks) - 1)))
    print(f"\n[demo] total wall time {time.time() - t_start:.0f} s")
    for j in jobs:
        print(
            f"[demo] {j.name}: plots in {j.out_dir / 'continual' / 'plots'}, "
            f"checkpoints in {j.out_dir / 'checkpoints'}"
        )
    summary = {name: r["metrics"] | {"success_matrix": r["c"].tolist()} for name, r in runs.items()}
    (out / "demo_results.json").write_text(json.dumps(summary, indent=2, default=str))
    print(f"[demo] results: {out / 'demo_results.json'}")
    return 0


def report(runs: dict, tasks: list[str], top_n: int = 2) -> str:
    lines = []
    for name, r in runs.items():
        lines.append(f"\n== {name}: success c[i, j] (task i after training task j) ==")
        lines.append(format_matrix(r["c"], tasks))
    ref = runs["RandER"]["c"]
    d = pairwise_delta(ref)
    pairs = sorted(
        ((d[i, j], i, j) for i in range(len(tasks)) for j in range(len(tasks)) if j > i), reverse=True
    )
    pairs = pairs[:top_n]
    lines.append("\n== metrics ==")
    header = f"{'':<28}" + "".join(f"{n:>12}" for n in runs)
    lines.append(header)
    for key, label in (
        ("fwt", "FWT (higher better)"),
        ("nbt", "NBT (lower better)"),
        ("auc", "AUC (higher better)"),
    ):
        lines.append(
            f"{label:<28}" + "".join(f"{r['metrics'].get(key, float('nan')):>12.3f}" for r in runs.values())
        )
    for _, i, j in pairs:
        label = f"Δ {tasks[i]} after {tasks[j]}"
        vals = "".join(f"{pairwise_delta(r['c'])[i, j]:>12.3f}" for r in runs.values())
        lines.append(f"{label[:28]:<28}{vals}")
    if pairs:
        mean = {
            n: float(np.mean([pairwise_delta(r["c"])[i, j] for _, i, j in pairs])) for n, r in runs.items()
        }
        lines.append(f"{'conflict forgetting (mean Δ)':<28}" + "".join(f"{v:>12.3f}" for v in mean.values()))
        lines.append(
            "(Δ = success drop of the old task when the new task is trained; pairs = RandER's worst)"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
