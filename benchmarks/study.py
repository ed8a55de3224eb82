"""The paper's studies at the scale this machine allows, resumable, each writing JSON + plots.

    python benchmarks/study.py --study sampler_comparison --suite fetch_goals
    python benchmarks/study.py --study removal --suite fetch_goals
    python benchmarks/study.py --study ablation --suite fetch_goals
    python benchmarks/study.py --study buffer_sweep --suite fetch_goals

Every (condition, task order) is one ``lerobot-continual-train`` run under ``--runs``; two run side by
side (one core each). Rerunning skips finished runs and resumes interrupted ones, so a study can be
spread over several sessions. ``--scale gpu`` swaps in a GPU-sized policy, more steps and more demos
unchanged otherwise; ``--steps`` / ``--episodes`` / ``--eval_episodes`` override either scale.

Outputs (``--results``/<study>_<suite>/): ``summary.json`` (per condition: mean ± SEM over orders of FWT,
NBT, AUC, task-conflict NBT over RandER's top pairs, per-order matrices), ``comparison.png``, the
exact command, machine and wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from lerobot_anchors.eval.metrics import auc, fwt, mean_sem, nbt, task_conflict_nbt, top_conflict_pairs
from lerobot_anchors.eval.plots import plot_comparison, plot_sweep

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/ is a folder of scripts, not a package
from jobs import CPU_POLICY, GPU_POLICY, Job, load_run, run_jobs, tracking_off  # noqa: E402

SUITES = {
    # short name -> (env.task vocabulary, training tasks)
    "fetch_goals": ["push_left", "push_right", "push_far"],
    "metaworld_pairs": ["drawer-open-v3", "drawer-close-v3", "window-open-v3"],
}
SCALES = {
    "cpu": {"policy": CPU_POLICY, "steps": 600, "episodes": 50, "eval_episodes": 20, "batch_size": 64},
    "gpu": {"policy": GPU_POLICY, "steps": 5000, "episodes": 100, "eval_episodes": 50, "batch_size": 64},
}
FRAMES = 50  # the "fixed frame count" budget (the paper's 1000 memories, scaled to ~700-frame tasks)


def all_conditions() -> dict[str, list[str]]:
    """Every condition of every study, by name; the same name is the same run directory in all studies."""
    frames = ["--continual.buffer.unit=frames", f"--continual.buffer.budget={FRAMES}"]
    out = {"none": ["--continual.sampler=none"]}
    budgets = {f"{FRAMES}fr": frames}
    for b in (0.005, 0.01, 0.05, 0.2):
        budgets[f"{b:g}"] = ["--continual.buffer.unit=fraction", f"--continual.buffer.budget={b}"]
    for label, budget in budgets.items():
        out[f"fixed@{label}"] = ["--continual.sampler=fixed", *budget]
        out[f"random@{label}"] = ["--continual.sampler=random", *budget]
        for share in (0.1, 0.2):
            out[f"anchor{int(share * 100)}@{label}"] = [
                "--continual.sampler=anchor",
                f"--continual.anchor.anchor_share={share}",
                *budget,
            ]
        out[f"anchor_no_dis20@{label}"] = [
            "--continual.sampler=anchor_no_disagreement",
            "--continual.anchor_no_disagreement.anchor_share=0.2",
            *budget,
        ]
        for x in (0.01, 0.05, 0.10):
            out[f"minus{int(x * 100)}pct@{label}"] = [
                "--continual.sampler=random_minus_anchors",
                f"--continual.random_minus_anchors.removal_share={x}",
                *budget,
            ]
    return out


fr = f"@{FRAMES}fr"
STUDIES: dict[str, list[str]] = {
    "sampler_comparison": [
        "none",
        f"fixed{fr}",
        f"random{fr}",
        f"anchor10{fr}",
        f"anchor20{fr}",
        "fixed@0.01",
        "random@0.01",
        "anchor10@0.01",
        "anchor20@0.01",
    ],
    "removal": [f"random{fr}", f"minus1pct{fr}", f"minus5pct{fr}", f"minus10pct{fr}"],
    "ablation": [f"random{fr}", f"anchor20{fr}", f"anchor_no_dis20{fr}"],
    "buffer_sweep": [f"{m}@{b:g}" for b in (0.005, 0.01, 0.05, 0.2) for m in ("random", "anchor20")],
    # Studies 1 (at the frame budget) and 2 in one queue, most informative runs first.
    "core": [
        f"random{fr}",
        f"anchor20{fr}",
        f"minus10pct{fr}",
        "none",
        f"fixed{fr}",
        f"anchor10{fr}",
        f"minus5pct{fr}",
        f"minus1pct{fr}",
    ],
}


def conditions(study: str) -> dict[str, list[str]]:
    if study not in STUDIES:
        raise SystemExit(f"--study={study!r} is unknown; choose from {', '.join(STUDIES)}")
    table = all_conditions()
    return {name: table[name] for name in STUDIES[study]}


def clone_first_task(base: Path, out: Path, steps: int) -> bool:
    """Start ``out`` from ``base``'s finished first task, as a crashed-and-resumed run would.

    Exact, not an approximation: task 0 never replays (its buffer is empty whatever the sampler), every
    task starts from an RNG reseeded with (seed, task), and the trainer's resume is tested to reproduce
    an uninterrupted run. It saves a third of the training of every condition after the first.
    """
    import shutil

    ckpt = base / "checkpoints" / f"{steps:06d}"
    state_path = base / "continual" / "state.json"
    if out.exists() or not ckpt.exists() or not state_path.exists():
        return False
    state = json.loads(state_path.read_text())
    if not (state["trained"][0] and state["evaluated"][0]):
        return False
    n = len(state["tasks"])
    state.update(
        trained=[True] + [False] * (n - 1),
        evaluated=[True] + [False] * (n - 1),
        success=[[row[0]] + [None] * (n - 1) for row in state["success"]],
        loss=[[row[0]] + [None] * (n - 1) for row in state["loss"]],
        global_step=steps,
    )
    tmp = out.with_name(out.name + ".cloning")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(ckpt, tmp / "checkpoints" / ckpt.name, symlinks=True)
    (tmp / "checkpoints" / "last").symlink_to(ckpt.name)
    task0 = next((base / "continual" / "tasks").glob("00_*"))
    shutil.copytree(task0, tmp / "continual" / "tasks" / task0.name)
    (tmp / "continual" / "state.json").write_text(json.dumps(state, indent=2))
    tmp.rename(out)
    return True


def task_orders(tasks: list[str], n: int) -> list[list[str]]:
    """Cyclic rotations: every task is first once, and each pair is seen in both directions."""
    return [tasks[k % len(tasks) :] + tasks[: k % len(tasks)] for k in range(n)]


def ensure_dataset(suite_name: str, tasks: list[str], episodes: int, root: Path) -> list[str]:
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite(suite_name, tasks=tasks)
    if not (root / "meta" / "info.json").exists():
        generate_dataset(
            suite, tasks, episodes_per_task=episodes, repo_id=f"local/{suite_name}_study", root=root, seed=0
        )
    return [suite.task_description(t) for t in tasks]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", required=True)
    p.add_argument("--suite", default="fetch_goals", choices=sorted(SUITES))
    p.add_argument("--scale", default="cpu", choices=sorted(SCALES))
    p.add_argument("--orders", type=int, default=3)
    p.add_argument("--seeds", type=int, default=1, help="training seeds per order")
    p.add_argument("--steps", type=int)
    p.add_argument("--episodes", type=int)
    p.add_argument("--eval_episodes", type=int)
    p.add_argument("--batch_size", type=int)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--only", default="", help="comma-separated condition names to run (default: all)")
    p.add_argument("--runs", type=Path, default=Path("outputs/studies"))
    p.add_argument("--results", type=Path, default=Path("docs/results"))
    p.add_argument("--summarize_only", action="store_true", help="collect finished runs, start nothing")
    p.add_argument(
        "--produced_by", default="", help="for the results page: the commands that trained the runs"
    )
    args = p.parse_args(argv)
    scale = dict(SCALES[args.scale])
    for key in ("steps", "episodes", "eval_episodes", "batch_size"):
        if getattr(args, key) is not None:
            scale[key] = getattr(args, key)

    tasks = SUITES[args.suite]
    runs_root = (args.runs / args.suite).resolve()
    data_root = runs_root / f"data_{scale['episodes']}ep"
    descriptions = ensure_dataset(args.suite, tasks, scale["episodes"], data_root)
    desc_of = dict(zip(tasks, descriptions))
    conds = conditions(args.study)
    if args.only:
        conds = {k: v for k, v in conds.items() if k in args.only.split(",")}
    tag = f"s{scale['steps']}_b{scale['batch_size']}_e{scale['episodes']}"
    common = [
        f"--dataset.repo_id=local/{args.suite}_study",
        f"--dataset.root={data_root}",
        *scale["policy"],
        f"--policy.optimizer_lr={args.lr}",
        f"--env.type={args.suite}",
        f"--env.task={','.join(tasks)}",
        f"--continual.steps_per_task={scale['steps']}",
        f"--batch_size={scale['batch_size']}",
        "--continual.replay_share=0.5",
        f"--continual.eval.n_episodes={scale['eval_episodes']}",
        "--continual.eval.batch_size=10",
        "--continual.heldout_episodes=2",
        "--log_freq=200",
        *tracking_off(),
    ]
    jobs: dict[tuple[str, int, int], Job] = {}
    for name, cargs in conds.items():
        for k, order in enumerate(task_orders(tasks, args.orders)):
            for s in range(args.seeds):
                order_flag = f"--continual.tasks=[{','.join(desc_of[t] for t in order)}]"
                out = runs_root / tag / name.replace("@", "_at_") / f"order{k}_seed{s}"
                jobs[(name, k, s)] = Job(
                    f"{name}-o{k}-s{s}", out, [*common, *cargs, order_flag, f"--seed={1000 + s}"]
                )

    t0 = time.time()
    if not args.summarize_only:
        # Phase 1: one base run per (order, seed) trains task 0 (and, as the "none" condition, the rest).
        base_name = "none" if "none" in conds else next(iter(conds))
        bases = {(k, s): j for (n, k, s), j in jobs.items() if n == base_name}
        codes = run_jobs(list(bases.values()), parallel=args.parallel, log_dir=runs_root / tag / "logs")
        # Phase 2: every other condition starts from its base run's first task.
        for (name, k, s), job in jobs.items():
            if name != base_name and clone_first_task(bases[(k, s)].out_dir, job.out_dir, scale["steps"]):
                print(f"[study] {job.name}: starts from {bases[(k, s)].name}'s task 0", flush=True)
        others = [j for (n, _, _), j in jobs.items() if n != base_name]
        codes.update(run_jobs(others, parallel=args.parallel, log_dir=runs_root / tag / "logs"))
        failed = {k: v for k, v in codes.items() if v}
        if failed:
            print(f"[study] failed runs: {failed}", file=sys.stderr)
    wall = time.time() - t0

    results = {}
    for key, job in jobs.items():
        r = load_run(job.out_dir)
        if r is not None:
            results[key] = r
    job_logs = {key: runs_root / tag / "logs" / f"{job.name}.log" for key, job in jobs.items()}
    ref_name = next((n for n in conds if n.startswith("random")), None)
    ref = [(r["c"], r["tasks"]) for (n, _, _), r in results.items() if n == ref_name]
    pairs = top_conflict_pairs(ref, n=min(3, len(tasks) * (len(tasks) - 1) // 2)) if ref else []
    summary: dict = {
        "study": args.study,
        "suite": args.suite,
        "scale": args.scale,
        "settings": scale | {"policy": None},
        "policy_flags": scale["policy"],
        "conflict_pairs": pairs,
        "conditions": {},
    }
    for name in conds:
        rs = [r for (n, _, _), r in sorted(results.items()) if n == name]
        per = {
            "fwt": [fwt(r["c"]) for r in rs],
            "nbt": [nbt(r["c"]) for r in rs],
            "auc": [auc(r["c"]) for r in rs],
            "conflict_nbt": [task_conflict_nbt(r["c"], r["tasks"], pairs) for r in rs] if pairs else [],
            "anchor_concentration": [
                r["metrics"]["anchor_concentration"]
                for r in rs
                if r["metrics"].get("anchor_concentration") is not None
            ],
        }
        summary["conditions"][name] = {
            "n_runs": len(rs),
            **{k: dict(zip(("mean", "sem"), mean_sem(v))) for k, v in per.items() if v},
            "per_run": [
                {
                    "tasks": r["tasks"],
                    "success_matrix": r["c"].tolist(),
                    "wall_s": _run_wall(job_logs.get(key)),
                }
                for key, r in sorted(results.items())
                if key[0] == name
            ],
        }
    out_dir = args.results / f"{args.study}_{args.suite}"
    out_dir.mkdir(parents=True, exist_ok=True)
    summary["command"] = " ".join(
        ["python", "benchmarks/study.py"]
        + [a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("--produced_by")]
    )
    summary["produced_by"] = args.produced_by
    summary["machine"] = (
        f"{_cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}, no GPU"
    )
    summary["wall_s_this_invocation"] = wall
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=_nan_none))
    done = {n: s for n, s in summary["conditions"].items() if s["n_runs"]}
    if done:
        plot_comparison(
            {
                n: {k: (s[k]["mean"], s[k]["sem"]) for k in ("nbt", "auc", "fwt") if k in s}
                for n, s in done.items()
            },
            out_dir / "comparison.png",
            title=f"{args.study} ({args.suite})",
        )
        if args.study == "buffer_sweep":
            xs = sorted({float(n.split("@")[1]) for n in done})
            series = {}
            for method in ("random", "anchor20"):
                m = [done.get(f"{method}@{x}", {}).get("nbt", {"mean": np.nan, "sem": np.nan}) for x in xs]
                series[method] = ([v["mean"] for v in m], [v["sem"] for v in m])
            plot_sweep(
                xs, series, out_dir / "sweep_nbt.png", xlabel="buffer (fraction of past data)", ylabel="NBT"
            )
    reading = out_dir / "reading.md"  # the hand-written interpretation, kept across re-summaries
    page = format_markdown(summary)
    if reading.exists():
        page = page.replace("(written by hand below, from the numbers above)\n", reading.read_text())
    (out_dir / "README.md").write_text(page)
    print(format_summary(summary))
    return 0


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _run_wall(log: Path | None) -> float | None:
    """Seconds between the first and last LeRobot log line of a run's (last) invocation."""
    import datetime as dt
    import re

    if log is None or not log.exists():
        return None
    text = log.read_text(errors="replace").split("\n$ ")[-1]
    stamps = re.findall(r"^INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d)", text, flags=re.M)
    if len(stamps) < 2:
        return None
    t = [dt.datetime.strptime(x, "%Y-%m-%d %H:%M:%S") for x in (stamps[0], stamps[-1])]
    return (t[1] - t[0]).total_seconds()


def format_markdown(summary: dict) -> str:
    """The results page: table, per-run matrices, command, machine. The reading is written by hand."""

    def cell(s, k):
        v = s.get(k)
        return "–" if not v or v.get("mean") is None else f"{v['mean']:.3f} ± {v['sem']:.3f}"

    lines = [
        f"# {summary['study']} on {summary['suite']} ({summary['scale']} scale)",
        "",
        f"Command: `{summary['command']}`  ",
        *([f"Runs trained by: {summary['produced_by']}  "] if summary.get("produced_by") else []),
        f"Machine: {summary['machine']}; one torch thread per run, two runs side by side.  ",
        f"Settings: {json.dumps({k: v for k, v in summary['settings'].items() if k != 'policy'})}; "
        f"policy flags `{' '.join(summary['policy_flags'])}`.  ",
        f"Task-conflict pairs (RandER's largest mean Δ over the orders): {summary['conflict_pairs']}",
        "",
        "Mean ± SEM over task orders. NBT: forgetting (lower is better); AUC, FWT: higher is better; conflict "
        "NBT: mean Δ over the conflict pairs; anchor conc.: share of pi^{n-1}'s top-10 % anchors in the buffer.",
        "",
        "| condition | runs | FWT | NBT | AUC | conflict NBT | anchor conc. |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in summary["conditions"].items():
        lines.append(
            f"| {name} | {s['n_runs']} | {cell(s, 'fwt')} | {cell(s, 'nbt')} | {cell(s, 'auc')} | "
            f"{cell(s, 'conflict_nbt')} | {cell(s, 'anchor_concentration')} |"
        )
    lines += [
        "",
        "![comparison](comparison.png)",
        "",
        "## Success matrices (c[i][j]: task i after task j)",
        "",
    ]
    for name, s in summary["conditions"].items():
        for r in s["per_run"]:
            wall = f", {r['wall_s']:.0f} s wall" if r.get("wall_s") else ""
            rows = "; ".join(
                "[" + ", ".join("–" if v is None or v != v else f"{v:.2f}" for v in row) + "]"
                for row in r["success_matrix"]
            )
            lines.append(
                f"* **{name}**, order {[t.split(' the block ')[-1] for t in r['tasks']]}{wall}: {rows}"
            )
    lines += ["", "## Reading", "", "(written by hand below, from the numbers above)", ""]
    return "\n".join(lines)


def _nan_none(x):
    return None if isinstance(x, float) and np.isnan(x) else str(x)


def format_summary(summary: dict) -> str:
    lines = [
        f"{summary['study']} on {summary['suite']} ({summary['scale']}); conflict pairs: {summary['conflict_pairs']}",
        f"{'condition':<24}{'runs':>5}{'FWT':>14}{'NBT':>14}{'AUC':>14}{'conflict NBT':>16}",
    ]
    for name, s in summary["conditions"].items():

        def cell(k, w=14, s=s):
            v = s.get(k)
            return f"{'-':>{w}}" if not v else f"{v['mean']:>{w - 7}.3f}±{v['sem']:.3f}"

        lines.append(
            f"{name:<24}{s['n_runs']:>5}{cell('fwt')}{cell('nbt')}{cell('auc')}{cell('conflict_nbt', 16)}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
