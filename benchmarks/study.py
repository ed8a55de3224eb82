"""The paper's studies at the scale this machine allows: resumable, paired, with both SEMs and plots.

    python benchmarks/study.py --study baselines --suite fetch_goals
    python benchmarks/study.py --study removal --suite fetch_goals
    python benchmarks/study.py --study ablation --suite fetch_goals
    python benchmarks/study.py --study buffer_sweep --suite fetch_goals

Design (issues 16, 22):

* Every (condition, task order, training seed) is one ``lerobot-continual-train`` run under
  ``--runs``/<suite>/<run tag>/<condition>/order<k>_seed<s> (the run tag names the settings that change
  what a run trains). Default: all 6 orders of the 3-task sequence (``--orders=all``), ``--seeds=3``,
  ``--eval_episodes=100`` per matrix entry, the competent CPU policy (docs/results/competence_fetch_goals.md).
* **A queue that outlives the machine.** As each run finishes, its small files are copied (machine paths
  rewritten) to ``--commit_dir``/<suite>/<run tag>/<condition>/order<k>_seed<s>/ (default
  docs/results/runs; see ``jobs.export_run``), to be committed. A committed run is done everywhere: it is
  never retrained, and the pages are built from the committed copies only, so ``--summarize_only`` works
  on a fresh clone (no run folder, no dataset). ``--export_only`` copies every finished run of the study
  that is not committed yet, then summarises.
* **Task-conflict pairs by cross-fitting** (no reference runs): the top ``--n_pairs`` (default 2)
  ``(old, new)`` pairs that score the runs of seed ``s`` are chosen on the baseline condition's runs
  (RandER at the budget) of the other seeds (``--cross_fit=seed``; ``run`` leaves out only the scored
  run, for single-seed studies). The page says k and each fold's pairs.
* **The joint reference row** (``--continual.sampler=joint``: one policy trained on all tasks at once
  with the same total steps) is added when the installed plugin has that strategy (``--joint=auto``).
* **Statistics**: per condition, each metric's mean with the per-task SEM (the paper's error bars:
  per-task values over all runs) and the per-run SEM; each condition against its baseline (RandER at
  the same budget, else sequential fine-tuning) as a paired comparison over (order, seed) with the exact
  sign-flip permutation test and its 95 % interval by test inversion (``--pair_method=permutation``,
  the default; the percentile bootstrap is too narrow at these n), read as "effect" only when the
  interval excludes zero. Matrix entries carry Wilson intervals. The forgetting forecast is validated on
  distinct forecasts only (runs sharing the policy a forecast was made from share the forecast).
* **Resumable, two side by side**: finished runs are never rerun, interrupted ones resume; the summary
  and page are rewritten after every finished run; a lock file per run lets two invocations (e.g. two
  studies, ``--parallel=1`` each) share a run directory without training a run twice.

Outputs (``--results``/<study>_<suite>/): ``summary.json``, ``README.md`` (the hand-written
``reading.md`` is embedded), ``comparison.png`` (bars = mean, error bars = per-task SEM with n, dots =
runs), ``paired.png`` (paired differences with intervals), ``final_success.png`` (per-run final success
with Wilson intervals), and for the sweep ``sweep_nbt.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from lerobot_anchors.eval.metrics import auc_per_task, fwt_per_task, nbt_per_task, pairwise_delta
from lerobot_anchors.eval.stats import (
    CROSS_FIT,
    ForecastRecord,
    RunRecord,
    boundary_forgetting,
    conflict_fold,
    cross_fit_conflict_pairs,
    distinct_forecast_points,
    paired_difference,
    per_run_sem,
    per_task_sem,
    reading,
    spearman_interval,
    spearman_permutation_p,
    wilson_interval,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/ is a folder of scripts, not a package
from jobs import (  # noqa: E402
    GPU_CAMERA_ENV_FLAGS,
    GPU_CAMERA_SUITE_OPTIONS,
    GPU_DATA_FLAGS,
    GPU_POLICY,
    RUN_RECORD,
    STUDY_CPU_POLICY,
    Job,
    absolute_paths,
    clone_first_task,  # shared with examples/demo.py
    export_run,
    is_committed,
    load_run,
    path_placeholders,
    run_jobs,
    scrub_paths,
    tracking_off,
)

SUITES = {
    # short name -> training tasks (also the env.task vocabulary)
    "fetch_goals": ["push_left", "push_right", "push_far"],
    "fetch_goals_carry": ["place_left_high", "place_right_high", "lift_center"],
    "metaworld_pairs": ["drawer-open-v3", "drawer-close-v3", "window-open-v3"],
}
SUITE_ENV = {"fetch_goals_carry": "fetch_goals"}  # suites that are a task selection of another env
SCALES = {
    # The competent configuration (docs/results/competence_fetch_goals.md): sequential fine-tuning with
    # 3000 steps per task and 50 demos reaches FWT 0.91 (0.78 / 0.98 / 0.98, 100 episodes each).
    "cpu": {"policy": STUDY_CPU_POLICY, "steps": 3000, "episodes": 50, "eval_episodes": 100, "batch_size": 64},
    # Camera observations, the paper's ResNet-18 diffusion policy (benchmarks/jobs.py, docs/gpu.md); "camera"
    # and "env_flags" are per env type, "video": the dataset stores the camera as MP4. Not run on a GPU yet.
    "gpu": {
        "policy": [*GPU_POLICY, *GPU_DATA_FLAGS],
        "steps": 5000,
        "episodes": 100,
        "eval_episodes": 100,
        "batch_size": 64,
        "video": True,
        "camera": GPU_CAMERA_SUITE_OPTIONS,
        "env_flags": GPU_CAMERA_ENV_FLAGS,
    },
}
# Step 2 of the studies (docs/results/step2_fetch_goals_carry.md): compare 4 chunk steps from the current
# frame (--continual.miner.disagreement_steps) and keep the top 10 % of the overlap set
# (--continual.miner.disagreement_threshold=top_share). On the carry tasks with language conditioning this
# is the setting whose disagreement set and anchors lie in the goal-dependent frames; with the whole chunk,
# or with mu + 2 sigma at any window, step 2 passes (nearly) the whole overlap set and the anchors are
# episode-start frames. 0 / "heldout" is the paper's diffusion setting.
DISAGREEMENT_STEPS = 4
DISAGREEMENT_RULE = "top_share"
FRAMES = 50  # the "fixed frame count" budget (the paper's 1000 memories, scaled to ~700-frame tasks)
SEED0 = 1000  # runs: seeds 1000, 1001, ... (the folder says order<k>_seed<seed - SEED0>)
N_PAIRS = 2  # task-conflict pairs per fold: the few most conflicting of a 3-task suite's 6
METRICS = ("fwt", "nbt", "auc", "final", "conflict_nbt")
LOWER_IS_BETTER = {"nbt", "conflict_nbt"}


def all_conditions() -> dict[str, list[str]]:
    """Every condition of every study, by name; the same name is the same run directory in all studies."""
    frames = ["--continual.buffer.unit=frames", f"--continual.buffer.budget={FRAMES}"]
    out = {"none": ["--continual.sampler=none"], "joint": ["--continual.sampler=joint"]}
    budgets = {f"{FRAMES}fr": frames}
    for b in (0.005, 0.01, 0.02, 0.05, 0.1, 0.2):
        budgets[f"{b:g}"] = ["--continual.buffer.unit=fraction", f"--continual.buffer.budget={b}"]
    for label, budget in budgets.items():
        out[f"fixed@{label}"] = ["--continual.sampler=fixed", *budget]
        out[f"random@{label}"] = ["--continual.sampler=random", *budget]
        out[f"mir@{label}"] = ["--continual.sampler=mir", *budget]
        out[f"gss@{label}"] = ["--continual.sampler=gss", *budget]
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
SWEEP = (0.005, 0.01, 0.02, 0.05, 0.1)
STUDIES: dict[str, list[str]] = {
    # Study 1 (issue 16): every baseline at 1 % of past data, and the joint reference row.
    "baselines": [
        "none",
        "fixed@0.01",
        "random@0.01",
        "mir@0.01",
        "gss@0.01",
        "anchor10@0.01",
        "anchor20@0.01",
        "anchor_no_dis20@0.01",
        "joint",
    ],
    # Study 2: removal of the top 1 / 5 / 10 % anchors from RandER's draw.
    "removal": ["random@0.01", "minus1pct@0.01", "minus5pct@0.01", "minus10pct@0.01"],
    "ablation": ["random@0.01", "anchor20@0.01", "anchor_no_dis20@0.01"],
    # Study 3: AnchorER vs RandER over budgets.
    "buffer_sweep": [f"{m}@{b:g}" for b in SWEEP for m in ("random", "anchor20")],
    # The first studies' settings (50-frame budget), kept so their run folders stay addressable.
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
    "removal_50fr": [f"random{fr}", f"minus1pct{fr}", f"minus5pct{fr}", f"minus10pct{fr}"],
    "ablation_50fr": [f"random{fr}", f"anchor20{fr}", f"anchor_no_dis20{fr}"],
    # Only sequential fine-tuning: the competence check of a configuration.
    "competence": ["none"],
}


def budget_of(name: str) -> str:
    """``random@0.01`` -> ``0.01``; conditions without a buffer (none, joint) -> ``none``."""
    return name.split("@", 1)[1] if "@" in name else "none"


def sampler_of(cargs: list[str]) -> str:
    return next(a.split("=", 1)[1] for a in cargs if a.startswith("--continual.sampler="))


def installed_strategies() -> set[str]:
    from lerobot_anchors.samplers.registry import strategy_names

    return set(strategy_names())


def miner_fields() -> set[str]:
    from lerobot_anchors.config import MinerConfig

    return {f.name for f in dataclasses.fields(MinerConfig)}


def conditions(study: str, joint: str = "auto") -> tuple[dict[str, list[str]], list[str]]:
    """The study's conditions (name -> flags) and notes on what was left out and why."""
    if study not in STUDIES:
        raise SystemExit(f"--study={study!r} is unknown; choose from {', '.join(STUDIES)}")
    table = all_conditions()
    names = list(STUDIES[study])
    notes: list[str] = []
    have = installed_strategies()
    for name in list(names):
        sampler = sampler_of(table[name])
        if name == "joint" and joint == "off":
            names.remove(name)
            notes.append("joint reference row left out (--joint=off)")
        elif sampler not in have:
            if name == "joint" and joint == "on":
                raise SystemExit(
                    "--joint=on but the installed lerobot_anchors has no `joint` strategy; update the plugin "
                    "or pass --joint=auto"
                )
            names.remove(name)
            notes.append(f"{name} left out: the installed plugin has no `{sampler}` strategy")
    return {n: table[n] for n in names}, notes


def concentration_flags(sampler: str) -> list[str]:
    """Flags that make a buffer run report its anchor concentration, independently mined where possible."""
    fields = miner_fields()
    out = []
    if sampler not in ("none", "joint", "anchor", "anchor_no_disagreement") and "measure_concentration" in fields:
        out.append("--continual.miner.measure_concentration=true")
    if sampler not in ("none", "joint") and "independent_concentration" in fields:
        out.append("--continual.miner.independent_concentration=true")
    return out


def task_orders(tasks: list[str], n: int | str) -> list[list[str]]:
    """``"all"``: every permutation (6 for 3 tasks). An int: that many, cyclic rotations first (every task
    first once), then the reversed rotations (each pair seen in both directions), then the rest."""
    perms = [list(p) for p in itertools.permutations(tasks)]
    if n == "all":
        return perms
    n = int(n)
    if n < 1:
        raise SystemExit(f"--orders={n} must be >= 1 or 'all'")
    k = len(tasks)
    rot = [tasks[i:] + tasks[:i] for i in range(k)]
    rev = [list(reversed(r)) for r in rot]
    out: list[list[str]] = []
    for o in rot + rev + perms:
        if o not in out:
            out.append(o)
    return out[: min(n, len(out))]


def ensure_dataset(
    suite_name: str, tasks: list[str], episodes: int, root: Path, conditioning: str, generate: bool = True
) -> list[str]:
    """The study's dataset (generated once, seed 0) and the task descriptions the runs are ordered by."""
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite(SUITE_ENV.get(suite_name, suite_name), tasks=tasks, conditioning=conditioning)
    if generate and not (root / "meta" / "info.json").exists():
        generate_dataset(
            suite, tasks, episodes_per_task=episodes, repo_id=f"local/{suite_name}_study", root=root, seed=0
        )
    return [suite.task_description(t) for t in tasks]


# --------------------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------------------
def parse_args(argv=None) -> argparse.Namespace:
    """The study's options; every one has help text (``%`` in a help string must be written ``%%``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", required=True, choices=list(STUDIES), help="which study (its conditions: STUDIES)")
    p.add_argument("--suite", default="fetch_goals", choices=sorted(SUITES), help="the task suite")
    p.add_argument(
        "--scale", default="cpu", choices=sorted(SCALES), help="cpu: the competent low-dim policy; gpu: cameras"
    )
    p.add_argument("--orders", default="all", help="'all' (every permutation) or a number of task orders")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per order (seeds 1000, 1001, ...)")
    p.add_argument(
        "--n_pairs",
        type=int,
        default=N_PAIRS,
        help="k, the task-conflict pairs that score conflict NBT: the k most conflicting (old, new) pairs, "
        "chosen by cross-fitting (a 3-task suite has only 6, so the paper's 'top 6' would be all of them)",
    )
    p.add_argument(
        "--cross_fit",
        default="seed",
        choices=CROSS_FIT,
        help="how the conflict pairs are kept independent of the runs they score: seed (the pairs for seed s "
        "come from the baseline's runs of the other seeds) or run (leave out only the scored order and seed; "
        "for single-seed studies)",
    )
    p.add_argument(
        "--pair_method",
        default="permutation",
        choices=("permutation", "bootstrap"),
        help="paired comparisons: permutation (exact sign-flip test, interval by test inversion; holds its "
        "level at any n) or bootstrap (percentile; too narrow at small n, for comparison only)",
    )
    p.add_argument("--joint", default="auto", choices=("auto", "on", "off"), help="the joint reference row")
    p.add_argument(
        "--conditioning",
        default="onehot",
        choices=("onehot", "language"),
        help="how the policy is told the task (--env.conditioning)",
    )
    p.add_argument(
        "--disagreement_steps",
        type=int,
        default=DISAGREEMENT_STEPS,
        help="--continual.miner.disagreement_steps of every run: chunk steps step 2 compares from the current "
        "frame's action (0 = the whole chunk; docs/results/step2_fetch_goals_carry.md)",
    )
    p.add_argument(
        "--disagreement_rule",
        default=DISAGREEMENT_RULE,
        choices=("heldout", "top_share"),
        help="--continual.miner.disagreement_threshold of every run: heldout (mu + 2 sigma, the paper's diffusion "
        "rule) or top_share (the top 10 %% of the overlap set, the paper's VLA rule)",
    )
    p.add_argument("--steps", type=int, help="steps per task (default: the scale's)")
    p.add_argument("--episodes", type=int, help="expert demos per task (default: the scale's)")
    p.add_argument("--eval_episodes", type=int, help="evaluation episodes per matrix entry (>= 100 advised)")
    p.add_argument("--batch_size", type=int, help="training batch size (default: the scale's)")
    p.add_argument("--lr", type=float, default=3e-4, help="--policy.optimizer_lr of every run")
    p.add_argument("--parallel", type=int, default=2, help="runs at a time (one torch thread each)")
    p.add_argument("--only", default="", help="comma-separated condition names to run (default: all)")
    p.add_argument(
        "--runs", type=Path, default=Path("outputs/studies"), help="where the runs train (<runs>/<suite>/<tag>/...)"
    )
    p.add_argument(
        "--commit_dir",
        type=Path,
        default=Path("docs/results/runs"),
        help="where each finished run's small files are copied, to be committed (<commit_dir>/<suite>/<tag>/"
        "<condition>/order<k>_seed<s>/); a run there is done and is never retrained; the pages read only these",
    )
    p.add_argument("--results", type=Path, default=Path("docs/results"), help="where the study pages go")
    p.add_argument(
        "--summarize_only",
        action="store_true",
        help="build the pages from the committed runs only; start nothing, read no run folder or dataset",
    )
    p.add_argument(
        "--export_only",
        action="store_true",
        help="copy every finished run of the study that is not committed yet to --commit_dir, then "
        "summarise; start nothing, generate no dataset",
    )
    p.add_argument("--produced_by", default="", help="for the results page: the commands that trained the runs")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error("--seeds must be >= 1")
    if args.n_pairs < 1:
        p.error("--n_pairs must be >= 1 (e.g. 2: the two most conflicting pairs)")
    if args.summarize_only and args.export_only:
        p.error("--summarize_only and --export_only: pass one (--export_only summarises too)")
    if args.eval_episodes is not None and args.eval_episodes < 1:
        p.error("--eval_episodes must be >= 1")
    if args.disagreement_steps < 0:
        p.error("--disagreement_steps must be >= 0 (0 = the whole chunk)")
    if args.disagreement_steps and "disagreement_steps" not in miner_fields():
        p.error("--disagreement_steps: the installed lerobot_anchors has no --continual.miner.disagreement_steps")
    return args


def regenerate_command(args) -> str:
    """The command that rebuilds this study's page from the committed runs on a fresh clone: every option
    that names the runs (their tag, conditions, orders, seeds) or the analysis, then --summarize_only."""
    defaults = vars(parse_args(["--study", args.study]))
    skip = {"summarize_only", "export_only", "parallel", "produced_by", "runs"}
    parts = ["python", "benchmarks/study.py"]
    for key, value in vars(args).items():
        if key in skip or (key != "study" and value == defaults.get(key)) or value is None:
            continue
        parts.append(f"--{key}={value}")
    return " ".join([*parts, "--summarize_only"])


def run_subdir(tag: str, name: str, k: int, seed: int) -> Path:
    """``<tag>/<condition>/order<k>_seed<s>``: the same under ``--runs/<suite>`` (live, unchanged from the
    first studies) and under ``--commit_dir/<suite>`` (committed)."""
    return Path(tag) / name.replace("@", "_at_") / f"order{k}_seed{seed - SEED0}"


def build_jobs(args, scale, tasks, desc_of, conds, runs_root, tag, commit_root=None) -> dict[tuple[str, int, int], dict]:
    """Every run of the study (the conditions over orders x seeds, the joint row once per seed), keyed by
    ``(condition, order index, training seed)``; ``commit`` is where its committed copy lives."""
    common = [
        f"--dataset.repo_id=local/{args.suite}_study",
        f"--dataset.root={runs_root / data_dir_name(scale, args.conditioning)}",
        *scale["policy"],
        f"--policy.optimizer_lr={args.lr}",
        f"--env.type={SUITE_ENV.get(args.suite, args.suite)}",
        f"--env.task={','.join(tasks)}",
        *([f"--env.conditioning={args.conditioning}"] if args.conditioning != "onehot" else []),
        *([f"--continual.miner.disagreement_steps={args.disagreement_steps}"] if args.disagreement_steps else []),
        f"--continual.miner.disagreement_threshold={args.disagreement_rule}",
        f"--continual.steps_per_task={scale['steps']}",
        f"--batch_size={scale['batch_size']}",
        "--continual.replay_share=0.5",
        f"--continual.eval.n_episodes={scale['eval_episodes']}",
        "--continual.eval.batch_size=10",
        "--continual.heldout_episodes=2",
        "--log_freq=200",
        *tracking_off(),
    ]
    orders = task_orders(tasks, args.orders)
    commit_root = Path(commit_root) if commit_root is not None else Path(args.commit_dir) / args.suite
    jobs: dict[tuple[str, int, int], dict] = {}

    def add(name, cargs, k, order, seed):
        order_flag = f"--continual.tasks=[{','.join(desc_of[t] for t in order)}]"
        sub = run_subdir(tag, name, k, seed)
        sampler = sampler_of(cargs)
        job = Job(
            f"{name}-o{k}-s{seed - SEED0}",
            runs_root / sub,
            [*common, *cargs, *concentration_flags(sampler), order_flag, f"--seed={seed}"],
        )
        jobs[(name, k, seed)] = {
            "job": job,
            "condition": name,
            "sampler": sampler,
            "budget": budget_of(name),
            "order": k,
            "order_tasks": list(order),
            "seed": seed,
            "commit": commit_root / sub,
        }

    for k, order in enumerate(orders):
        for s in range(args.seeds):
            for name, cargs in conds.items():
                if sampler_of(cargs) != "joint":
                    add(name, cargs, k, order, SEED0 + s)
    for name, cargs in conds.items():  # the joint row does not depend on the order: one per seed
        if sampler_of(cargs) == "joint":
            for s in range(args.seeds):
                add(name, cargs, 0, orders[0], SEED0 + s)
    return jobs


def run_tag(args, scale: dict) -> str:
    """The runs' folder under ``--runs/<suite>``: one per setting that changes what a run trains."""
    tag = f"s{scale['steps']}_b{scale['batch_size']}_e{scale['episodes']}_ev{scale['eval_episodes']}"
    if args.scale != "cpu" or args.conditioning != "onehot":
        tag += f"_{args.scale}_{args.conditioning}"
    if args.disagreement_steps:  # step 2 over a window of the chunk: other mining, other runs
        tag += f"_ds{args.disagreement_steps}"
    if args.disagreement_rule != "heldout":
        tag += f"_{args.disagreement_rule}"
    return tag


def data_dir_name(scale: dict, conditioning: str) -> str:
    return f"data_{scale['episodes']}ep" + ("" if conditioning == "onehot" else f"_{conditioning}")


def export_finished(jobs: dict, args, tag: str, log_dir: Path, *, only: Job | None = None) -> list[str]:
    """Copy every finished live run that has no committed copy yet (or just ``only``) to its commit folder.

    Returns the names exported. A run already committed is left alone (its copy is the record), so
    exporting twice changes nothing.
    """
    placeholders = path_placeholders(runs=Path(args.runs).resolve())
    done = []
    for meta in jobs.values():
        job = meta["job"]
        if (only is not None and job is not only) or is_committed(meta["commit"]) or not job.is_complete():
            continue
        record = {
            "study_runner": "benchmarks/study.py",
            "suite": args.suite,
            "tag": tag,
            "condition": meta["condition"],
            "sampler": meta["sampler"],
            "budget": meta["budget"],
            "order": meta["order"],
            "order_tasks": meta["order_tasks"],
            "seed": meta["seed"],
            "job": job.name,
            "run_dir": str(job.out_dir),
        }
        command = ["lerobot-continual-train", *job.args, f"--output_dir={job.out_dir}"]
        info = export_run(
            job.out_dir, meta["commit"], command=command, placeholders=placeholders, record=record,
            log=log_dir / f"{job.name}.log",
        )  # fmt: skip
        print(f"[study] {job.name}: committed copy written ({info['total_bytes'] / 1e3:.0f} kB)", flush=True)
        done.append(job.name)
    return done


def make_prepare(jobs: dict, steps: int, log_dir: Path | None = None, desc_of: dict[str, str] | None = None):
    """``prepare(job)`` for :func:`jobs.run_jobs`, and the set it records failed runs in.

    A run whose first task another run of the same (order, seed) has trained starts from a copy of it
    (:func:`clone_first_task`): from the designated base (sequential fine-tuning where the study has it)
    or any other run of that (order, seed) whose live folder holds the finished task-0 checkpoint. While
    the base is still to be trained here, the run waits. Where the base exists only as a committed copy
    (trained on another machine: no checkpoint here), or failed, the clone is impossible and the run
    trains task 0 itself; that is said in the study's output and in the run's log.

    With ``desc_of`` (task name -> task string), a run may also start from a live run of *another order
    with the same first task* and the same seed (:func:`clone_first_task` with ``tasks``): the sequential
    base of such an order trains only tasks 1 and 2 when another order's finished task 0 is here (it never
    waits for one).
    """
    peers: dict[tuple[int, int], list[dict]] = {}
    for key in sorted(jobs, key=lambda k: (k[0] != "none",)):  # sequential fine-tuning first: the base
        meta = jobs[key]
        if meta["sampler"] != "joint":
            peers.setdefault((meta["order"], meta["seed"]), []).append(meta)
    group_of = {
        meta["job"].name: peers[(meta["order"], meta["seed"])] for meta in jobs.values() if meta["sampler"] != "joint"
    }
    failed: set[str] = set()

    def say(job: Job, text: str) -> None:
        print(f"[study] {job.name}: {text}", flush=True)
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            with open(log_dir / f"{job.name}.log", "a") as f:
                f.write(f"[study] {text}\n")

    meta_of = {meta["job"].name: meta for meta in jobs.values()}

    def from_other_order(job: Job) -> bool:
        """Clone task 0 from a live run of another order with the same first task and seed."""
        if desc_of is None:
            return False
        me = meta_of[job.name]
        tasks = [desc_of[t] for t in me["order_tasks"]]
        for meta in jobs.values():
            if (
                meta["sampler"] != "joint"
                and meta["seed"] == me["seed"]
                and meta["order"] != me["order"]
                and meta["order_tasks"][0] == me["order_tasks"][0]
                and clone_first_task(meta["job"].out_dir, job.out_dir, steps, tasks=tasks)
            ):
                say(job, f"starts from {meta['job'].name}'s task 0 (order {meta['order']}, same first task)")
                return True
        return False

    def prepare(job: Job) -> bool:
        group = group_of.get(job.name)
        if not group or job.out_dir.exists():
            return True
        base = group[0]
        if base["job"] is job:
            from_other_order(job)  # or train task 0 itself: a base never waits
            return True
        for meta in group:
            if meta["job"] is not job and clone_first_task(meta["job"].out_dir, job.out_dir, steps):
                say(job, f"starts from {meta['job'].name}'s task 0")
                return True
        if from_other_order(job):
            return True
        bjob = base["job"]
        if bjob.name in failed:
            say(job, f"trains task 0 itself: {bjob.name}, whose task 0 it would copy, failed")
            return True
        if is_committed(base["commit"]) and not bjob.out_dir.exists():
            say(
                job,
                f"trains task 0 itself: {bjob.name} is committed but its run folder (with the task-0 checkpoint) is "
                "not on this machine, so its task 0 cannot be copied",
            )
            return True
        if bjob.is_complete():
            say(job, f"trains task 0 itself: {bjob.name} is finished but has no task-0 checkpoint to copy")
            return True
        return False  # the base trains task 0 here first

    return prepare, failed


def main(argv=None) -> int:
    args = parse_args(argv)
    scale = dict(SCALES[args.scale])
    for key in ("steps", "episodes", "eval_episodes", "batch_size"):
        if getattr(args, key) is not None:
            scale[key] = getattr(args, key)
    conds, notes = conditions(args.study, args.joint)
    if args.only:
        conds = {k: v for k, v in conds.items() if k in args.only.split(",")}
    tasks = SUITES[args.suite]
    runs_root = (args.runs / args.suite).resolve()
    data_root = runs_root / data_dir_name(scale, args.conditioning)
    if args.summarize_only or args.export_only:
        # nothing is trained: the runs' flags are not used, so no dataset (nor its task descriptions)
        desc_of = {t: t for t in tasks}
    else:
        desc_of = dict(zip(tasks, ensure_dataset(args.suite, tasks, scale["episodes"], data_root, args.conditioning)))
    tag = run_tag(args, scale)
    jobs = build_jobs(args, scale, tasks, desc_of, conds, runs_root, tag)
    log_dir = runs_root / tag / "logs"
    argv_list = list(argv if argv is not None else sys.argv[1:])
    t0 = time.time()

    def summarize() -> dict:
        return write_summary(args, scale, conds, notes, jobs, argv_list, time.time() - t0)

    if args.export_only:
        names = export_finished(jobs, args, tag, log_dir)
        print(f"[study] exported {len(names)} finished runs to {args.commit_dir}", flush=True)
    elif not args.summarize_only:
        export_finished(jobs, args, tag, log_dir)  # runs finished before a restart: committed first
        # task 0 shared across orders: measured identical with language conditioning (task-0 weights of
        # orders 0 and 1 trained independently had one sha256); not checked for the one-hot vocabulary
        share = desc_of if args.conditioning == "language" else None
        prepare, failed = make_prepare(jobs, scale["steps"], log_dir, desc_of=share)
        meta_of = {m["job"].name: m for m in jobs.values()}

        def on_finish(job: Job, code: int) -> None:
            if code:
                failed.add(job.name)
            elif job.is_complete():
                export_finished(jobs, args, tag, log_dir, only=job)
            summarize()

        committed = [m["job"].name for m in jobs.values() if is_committed(m["commit"])]
        if committed:
            print(f"[study] {len(committed)} of {len(jobs)} runs are committed: done, not retrained", flush=True)
        queue = sorted(
            (m for m in jobs.values() if m["job"].name not in committed), key=lambda m: (m["order"], m["seed"])
        )
        print(f"[study] queue: {len(queue)} runs left", flush=True)
        codes = run_jobs(
            [m["job"] for m in queue], parallel=args.parallel, log_dir=log_dir, prepare=prepare, on_finish=on_finish
        )
        bad = {k: v for k, v in codes.items() if v}
        if bad:
            print(f"[study] failed runs: {bad}", file=sys.stderr)
        left = [n for n in meta_of if not is_committed(meta_of[n]["commit"])]
        print(f"[study] {len(jobs) - len(left)} of {len(jobs)} runs committed; {len(left)} left", flush=True)
    summary = summarize()
    print(format_summary(summary))
    return 0


# --------------------------------------------------------------------------------------------------------
# summary
# --------------------------------------------------------------------------------------------------------
def _finite_mean(x) -> float:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def run_values(r: dict) -> tuple[dict[str, float], dict[str, list[float]]]:
    """One run's scalar metrics and per-task values (joint runs: only ``final``); conflict NBT is added by
    :func:`conflict_values`, because its pairs depend on the fold the run is scored in."""
    final = list(r["final"])
    if r["joint"]:
        return {"final": _finite_mean(final)}, {"final": final}
    c = r["c"]
    per = {
        "fwt": fwt_per_task(c).tolist(),
        "nbt": nbt_per_task(c).tolist(),
        "auc": auc_per_task(c).tolist(),
        "final": final,
    }
    scal = {k: _finite_mean(v) for k, v in per.items()}
    for key in ("anchor_concentration", "anchor_concentration_independent"):
        v = r["metrics"].get(key)
        if v is not None:
            scal[key] = float(v)
            per[key] = [x for x in r["metrics"].get(f"{key}_per_task", [v]) if x is not None]
    return scal, per


def conflict_values(r: dict, pairs: list[tuple[str, str]] | None) -> list[float]:
    """The run's Delta on each conflict pair that occurs in its order (old task trained before new)."""
    if r["joint"] or not pairs:
        return []
    delta = pairwise_delta(r["c"])
    pos = {t: i for i, t in enumerate(r["tasks"])}
    return [float(delta[pos[a], pos[b]]) for a, b in pairs if a in pos and b in pos and pos[a] < pos[b]]


def forecast_records(run_dir: Path, meta: dict, c: np.ndarray, tasks: list[str]) -> list[ForecastRecord]:
    """The forecast of every boundary of one run that has one in its mining report, with the forgetting
    measured there (Delta_{i,n} = c[i, n-1] - c[i, n], the paper's task-task interaction)."""
    out = []
    for n in range(1, len(tasks)):
        found = sorted((run_dir / "continual" / "tasks").glob(f"{n:02d}_*/mining_report.json"))
        if not found:
            continue
        try:
            fc = json.loads(found[0].read_text()).get("forecast") or {}
        except (OSError, ValueError):
            continue
        measured = boundary_forgetting(c, n)
        forecast = {
            int(item["task_index"]): float(item["forecast"])
            for item in fc.get("per_task", [])
            if item.get("task_index") is not None and item.get("forecast") is not None
        }
        if forecast:
            out.append(ForecastRecord(meta["condition"], meta["order"], meta["seed"], n, list(tasks), forecast, measured))
    return out


def baseline_of(name: str, conds: dict) -> str | None:
    """The condition ``name`` is compared with: RandER at its budget, else sequential fine-tuning."""
    b = budget_of(name)
    if name.startswith("joint"):
        return None
    if b != "none" and not name.startswith("random@") and f"random@{b}" in conds:
        return f"random@{b}"
    if name != "none" and "none" in conds:
        return "none"
    return None


def conflict_selection(name: str, conds: dict) -> str | None:
    """The condition whose runs choose the conflict pairs that score ``name``: RandER at its budget (the
    paper's base ER); for sequential fine-tuning, the study's only RandER condition, else itself."""
    if name.startswith("joint"):
        return None
    b = budget_of(name)
    if b != "none":
        if f"random@{b}" in conds:
            return f"random@{b}"
        return "none" if "none" in conds else None
    rander = [n for n in conds if n.startswith("random@")]
    return rander[0] if len(rander) == 1 else name


def extra_comparisons(study: str, conds: dict) -> list[tuple[str, str]]:
    out = []
    for name in conds:
        if name.startswith("anchor_no_dis20@") and f"anchor20@{budget_of(name)}" in conds:
            out.append((name, f"anchor20@{budget_of(name)}"))
    if study == "buffer_sweep":  # does AnchorER at a small budget match RandER at a larger one?
        for small, large in itertools.combinations(SWEEP, 2):
            a, b = f"anchor20@{small:g}", f"random@{large:g}"
            if a in conds and b in conds:
                out.append((a, b))
    return out


def _origin_counts(task_ids, order_tasks: list[str]) -> dict[str, int]:
    """How many frames came from each task (``task_ids``: positions in the run's training order)."""
    out: dict[str, int] = {}
    for t in task_ids:
        name = order_tasks[int(t)] if 0 <= int(t) < len(order_tasks) else f"task {int(t)}"
        out[name] = out.get(name, 0) + 1
    return out


def buffer_composition(manifest: dict, order_tasks: list[str], rander: dict | None = None) -> dict:
    """What one boundary's buffer held: its size, the anchors by the task they came from (with their mean
    score), and the RandER frames they displaced by task (``meta.displaced_rander_indices``, looked up in
    RandER's manifest of the same run key when given). Pure: two manifest dicts in, counts out."""
    reasons = list(manifest.get("reasons", []))
    task_ids = list(manifest.get("task_ids", []))
    scores = list(manifest.get("scores", []))
    anchor_pos = [i for i, r in enumerate(reasons) if r == "anchor"]
    anchor_scores = [float(scores[i]) for i in anchor_pos if i < len(scores) and scores[i] is not None]
    out = {
        "buffer_frames": len(manifest.get("indices", [])),
        "anchors": _origin_counts([task_ids[i] for i in anchor_pos if i < len(task_ids)], order_tasks),
        "anchor_score_mean": (sum(anchor_scores) / len(anchor_scores)) if anchor_scores else None,
    }
    displaced = list((manifest.get("meta") or {}).get("displaced_rander_indices") or [])
    out["displaced"] = len(displaced)
    if rander is not None and displaced:
        task_of = dict(zip(rander.get("indices", []), rander.get("task_ids", [])))
        out["displaced_from"] = _origin_counts([task_of[g] for g in displaced if g in task_of], order_tasks)
    return out


def buffer_why(results: dict, jobs: dict, conds: dict) -> list[dict]:
    """For every committed AnchorER-family run and its RandER baseline of the same (order, seed): per
    boundary, which frames were anchors, what they displaced from RandER's buffer, and each old task's
    forgetting Δ(i, n) = c[i, n-1] - c[i, n] under both (the per-pair evidence the averages hide)."""
    rows = []
    for key in sorted(results):
        name, k, seed = key
        if jobs[key]["sampler"] not in ("anchor", "anchor_no_disagreement"):
            continue
        base = baseline_of(name, conds)
        bkey = (base, k, seed)
        if not base or bkey not in results or jobs[bkey]["sampler"] != "random":
            continue
        ra, rb = results[key], results[bkey]
        order_tasks = list(ra["tasks"])
        for n in range(1, len(order_tasks)):
            found = sorted((jobs[key]["commit"] / "continual" / "tasks").glob(f"{n:02d}_*/buffer_manifest.json"))
            found_b = sorted((jobs[bkey]["commit"] / "continual" / "tasks").glob(f"{n:02d}_*/buffer_manifest.json"))
            if not found:
                continue
            try:
                man = json.loads(found[0].read_text())
                man_b = json.loads(found_b[0].read_text()) if found_b else None
            except (OSError, ValueError):
                continue
            comp = buffer_composition(man, order_tasks, man_b)
            pairs = []
            for i in range(n):
                da = float(ra["c"][i][n - 1] - ra["c"][i][n])
                db = float(rb["c"][i][n - 1] - rb["c"][i][n])
                if da == da and db == db:
                    pairs.append({"old": order_tasks[i], "delta": da, "delta_baseline": db, "a_minus_b": da - db})
            rows.append(
                {"condition": name, "baseline": base, "order": k, "seed": seed, "boundary": n,
                 "new_task": order_tasks[n], **comp, "pairs": pairs}
            )
    return rows


def load_committed(jobs: dict) -> dict[tuple[str, int, int], dict]:
    """Every run of the study that has a committed copy, read from that copy only (never the live run)."""
    results = {}
    for key, meta in jobs.items():
        r = load_run(meta["commit"]) if (meta["commit"] / RUN_RECORD).is_file() else None
        if r is not None:
            try:
                r["record"] = json.loads((meta["commit"] / RUN_RECORD).read_text())
            except (OSError, ValueError):
                r["record"] = {}
            results[key] = r
    return results


def write_summary(args, scale, conds, notes, jobs, argv_list, wall) -> dict:
    """summary.json, the plots and README.md of the study, from the committed runs only."""
    results = load_committed(jobs)
    n_pairs, by = args.n_pairs, args.cross_fit

    # conflict pairs: for each selection condition, one set per fold, chosen on the other folds' runs
    selection_of = {name: conflict_selection(name, conds) for name in conds}
    pair_sets: dict[str, dict] = {}
    for sel in sorted({v for v in selection_of.values() if v}):
        sel_runs = [
            RunRecord(m["condition"], m["sampler"], m["budget"], m["order"], m["seed"], results[k]["tasks"], results[k]["c"])
            for k, m in jobs.items()
            if m["condition"] == sel and k in results and not results[k]["joint"]
        ]
        folds = {conflict_fold(m["order"], m["seed"], by) for m in jobs.values() if m["sampler"] != "joint"}
        pair_sets[sel] = cross_fit_conflict_pairs(sel_runs, folds, n=n_pairs, by=by) if sel_runs else {}

    def pairs_for(sel: str | None, order: int, seed: int) -> list[tuple[str, str]] | None:
        if not sel or sel not in pair_sets:
            return None
        cp = pair_sets[sel].get(conflict_fold(order, seed, by))
        return cp.pairs if cp is not None else None

    def conflict_by_key(name: str, sel: str | None) -> dict[tuple[int, int], float]:
        out = {}
        for k, r in results.items():
            if k[0] == name and not r["joint"]:
                ds = conflict_values(r, pairs_for(sel, k[1], k[2]))
                if ds:
                    out[(k[1], k[2])] = _finite_mean(ds)
        return out

    cond_out: dict = {}
    values: dict[str, dict[str, dict]] = {}  # condition -> metric -> {(order, seed): value}
    for name in conds:
        keys = sorted(k for k in results if k[0] == name)
        scal_by, per_by, runs = {}, {}, []
        for k in keys:
            r = results[k]
            scal, per = run_values(r)
            ds = conflict_values(r, pairs_for(selection_of[name], k[1], k[2]))
            if ds:
                per["conflict_nbt"], scal["conflict_nbt"] = ds, _finite_mean(ds)
            pk = (k[1], k[2])
            for m, v in scal.items():
                scal_by.setdefault(m, {})[pk] = v
            for m, v in per.items():
                per_by.setdefault(m, []).append(v)
            n_ep = scale["eval_episodes"]
            mat = [r["final"].tolist()] if r["joint"] else r["c"].tolist()
            runs.append(
                {
                    "order": k[1],
                    "seed": k[2],
                    "tasks": r["tasks"],
                    "committed": str(jobs[k]["commit"]),
                    "success_matrix": [[None if v != v else v for v in row] for row in mat],
                    "wilson_95": [
                        [None if v != v else [round(x, 4) for x in _wilson(v, n_ep)] for v in row] for row in mat
                    ],
                    "joint": r["joint"],
                    "wall_s": r["record"].get("wall_s"),
                    "conflict_pairs": [list(p) for p in (pairs_for(selection_of[name], k[1], k[2]) or [])],
                    **{m: (None if v != v else v) for m, v in scal.items()},
                }
            )
        values[name] = scal_by
        cond_out[name] = {
            "n_runs": len(keys),
            "n_runs_planned": sum(1 for k in jobs if k[0] == name),
            "budget": budget_of(name),
            "conflict_pairs_from": selection_of[name],
            "metrics": {
                m: {
                    "per_run": per_run_sem(list(scal_by[m].values())).as_dict(),
                    "per_task": per_task_sem(per_by[m]).as_dict(),
                }
                for m in scal_by
            },
            "per_run": runs,
        }
    comparisons = []
    pairs_to_do = [(n, baseline_of(n, conds)) for n in conds]
    pairs_to_do = [(a, b) for a, b in pairs_to_do if b] + extra_comparisons(args.study, conds)
    for a, b in pairs_to_do:
        for m in METRICS + ("anchor_concentration_independent",):
            if m == "conflict_nbt":  # both sides scored on the same pairs: those of b's selection
                va, vb = conflict_by_key(a, selection_of[b]), conflict_by_key(b, selection_of[b])
            else:
                va, vb = values.get(a, {}).get(m), values.get(b, {}).get(m)
            if not va or not vb:
                continue
            cmp = paired_difference(va, vb, method=args.pair_method, seed=0)
            if not cmp.keys:
                continue
            comparisons.append({"a": a, "b": b, "metric": m, **cmp.as_dict()})
    # the forgetting forecast against the forgetting measured at the same boundary: one point per
    # distinct forecast (runs that share the policy a forecast was made from share the forecast)
    records = []
    for k, r in results.items():
        if not r["joint"]:
            records += forecast_records(jobs[k]["commit"], jobs[k], r["c"], r["tasks"])
    points = distinct_forecast_points(records)
    forecast = None
    if points:
        xs, ys = [p["forecast"] for p in points], [p["measured"] for p in points]
        iv = spearman_interval(xs, ys, seed=0)
        forecast = {
            "spearman": iv.as_dict(),
            "permutation_p": spearman_permutation_p(xs, ys, seed=0),
            "reading": reading(iv),
            "n_points": len(points),
            "n_run_points": sum(len(r.forecast) for r in records),
            "target": 0.6,
            "points": points,
        }
    placeholders = path_placeholders(runs=Path(args.runs).resolve())
    summary = {
        "study": args.study,
        "suite": args.suite,
        "scale": args.scale,
        "conditioning": args.conditioning,
        "settings": {k: v for k, v in scale.items() if k != "policy"}
        | {
            "orders": [o for o in task_orders(SUITES[args.suite], args.orders)],
            "seeds": [SEED0 + s for s in range(args.seeds)],
            "pair_method": args.pair_method,
            "n_pairs": n_pairs,
            "cross_fit": by,
            "disagreement_steps": args.disagreement_steps,
            "disagreement_rule": args.disagreement_rule,
            "run_tag": run_tag(args, scale),
            "commit_dir": str(Path(args.commit_dir) / args.suite / run_tag(args, scale)),
        },
        "policy_flags": scale["policy"],
        "notes": notes,
        "fwt_reached": cond_out.get("none", {}).get("metrics", {}).get("fwt", {}).get("per_run"),
        "conflict_pairs": {
            sel: {"k": n_pairs, "cross_fit": by, "folds": [cp.as_dict() for cp in sets.values()]}
            for sel, sets in pair_sets.items()
        },
        "runs_committed": len(results),
        "runs_planned": len(jobs),
        "conditions": cond_out,
        "comparisons": comparisons,
        "forecast_validation": forecast,
        "buffer_why": buffer_why(results, jobs, conds),
        # the command that trains (and resumes) the queue, also when this page was rebuilt by --summarize_only
        "command": " ".join(
            ["python", "benchmarks/study.py"]
            + [
                a
                for a in argv_list
                if not a.startswith("--produced_by") and a not in ("--summarize_only", "--export_only")
            ]
        ),
        "regenerate": regenerate_command(args),
        "produced_by": args.produced_by,
        "machine": f"{_cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}, "
        + ("GPU" if args.scale == "gpu" else "no GPU"),
        "wall_s_this_invocation": wall,
    }
    summary = scrub_paths(json.loads(json.dumps(summary, default=str)), placeholders)
    left = absolute_paths(summary)
    if left:  # scrub_paths leaves none; a page must never carry one
        raise RuntimeError(f"summary still names machine paths: {left[:3]}")
    out_dir = args.results / f"{args.study}_{args.suite}"
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".summary.json.{os.getpid()}"
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(out_dir / "summary.json")
    try:
        write_plots(summary, out_dir)
    except Exception as exc:  # noqa: BLE001 - a plot must never lose the summary
        print(f"[study] plotting failed: {exc!r}", file=sys.stderr)
    reading_path = out_dir / "reading.md"  # the hand-written interpretation, kept across re-summaries
    page = format_markdown(summary)
    if reading_path.exists():
        page = page.replace("(written by hand in reading.md, from the numbers above)\n", reading_path.read_text())
    (out_dir / "README.md").write_text(page)
    return summary


def _wilson(rate: float, n: int) -> tuple[float, float]:
    iv = wilson_interval(float(rate), n)
    return iv.low, iv.high


# --------------------------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------------------------
def _grouped_positions(names: list[str]) -> tuple[list[float], list[tuple[str, float]]]:
    """x positions with a gap between budgets, and (budget label, centre) for each group."""
    xs, groups, x, last = [], [], 0.0, None
    start = 0.0
    for n in names:
        b = budget_of(n)
        if last is not None and b != last:
            groups.append((last, (start + x - 1) / 2))
            x += 0.6
            start = x
        if last is None:
            start = x
        xs.append(x)
        x += 1
        last = b
    if names:
        groups.append((last, (start + x - 1) / 2))
    return xs, groups


def write_plots(summary: dict, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = {n: s for n, s in summary["conditions"].items() if s["n_runs"]}
    if not conds:
        return
    names = sorted(conds, key=lambda n: (_budget_key(budget_of(n)), list(summary["conditions"]).index(n)))
    xs, groups = _grouped_positions(names)
    panels = [
        (m, t)
        for m, t in (
            ("nbt", "NBT (lower = less forgetting)"),
            ("conflict_nbt", "conflict NBT (lower better)"),
            ("auc", "AUC (higher better)"),
            ("fwt", "FWT (higher better)"),
            ("final", "final avg success"),
            ("anchor_concentration_independent", "anchor conc. (indep. mining)"),
            ("anchor_concentration", "anchor conc. (building mining)"),
        )
        if any(m in conds[n]["metrics"] for n in names)
    ]
    ncols = min(3, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    width = max(3.2, 0.5 * len(names) + 1.5)
    fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols, 4.8 * nrows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    rng = np.random.default_rng(0)
    for ax, (m, title) in zip(axes.flat, panels):
        ns = []
        for x, n in zip(xs, names):
            e = conds[n]["metrics"].get(m)
            if not e:
                continue
            pt = e["per_task"]
            mean = pt["mean"] if pt["mean"] is not None else e["per_run"]["mean"]
            sem = pt["sem"] if pt["sem"] is not None else 0.0
            ax.bar(x, mean if mean is not None else 0.0, width=0.7, color="#9ecae1", edgecolor="#3182bd")
            ax.errorbar(x, mean, yerr=sem, color="black", capsize=3, lw=1)
            runs = [r.get(m) for r in conds[n]["per_run"] if r.get(m) is not None]
            ax.scatter(x + rng.uniform(-0.18, 0.18, len(runs)), runs, s=12, color="#e6550d", zorder=3)
            ns.append(pt["n"])
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_title(title, fontsize=9)
        ax.set_xticks(xs)
        ax.set_xticklabels([n.split("@")[0] for n in names], rotation=60, ha="right", fontsize=8)
        for label, centre in groups:
            ax.annotate(
                f"budget {label}", (centre, 0), xycoords=("data", "axes fraction"), xytext=(0, -62), textcoords="offset points",
                ha="center", fontsize=7, color="#555",
            )
        ax.set_xlabel(f"error bars: per-task SEM (n = {min(ns) if ns else 0}–{max(ns) if ns else 0} per bar)", fontsize=7)
    fig.suptitle(
        f"{summary['study']} on {summary['suite']}: bars = mean, dots = runs (orders x seeds), "
        f"{summary['settings']['eval_episodes']} eval episodes per entry",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(out_dir / "comparison.png", dpi=120, bbox_inches="tight")
    plt.close(fig)

    comps = [c for c in summary["comparisons"] if c["metric"] in ("nbt", "conflict_nbt", "final")]
    if comps:
        fig, ax = plt.subplots(figsize=(7.5, 0.35 * len(comps) + 1.4))
        for y, c in enumerate(comps):
            lo, hi = _num(c["low"]), _num(c["high"])
            est = c["estimate"]
            color = "#d62728" if c["reading"] == "effect" else "#7f7f7f"
            lo_d, hi_d = (lo if math.isfinite(lo) else est - 1), (hi if math.isfinite(hi) else est + 1)
            ax.plot([lo_d, hi_d], [y, y], color=color, lw=2)
            ax.plot(est, y, "o", color=color)
        ax.axvline(0, color="black", lw=0.7)
        ax.set_yticks(range(len(comps)))
        ax.set_yticklabels([f"{c['metric']}: {c['a']} − {c['b']} (n={c['n']})" for c in comps], fontsize=7)
        ax.set_xlabel(f"mean paired difference, 95 % {summary['settings']['pair_method']} interval (red: excludes 0)")
        fig.tight_layout()
        fig.savefig(out_dir / "paired.png", dpi=120, bbox_inches="tight")
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(max(4.0, 0.6 * len(names) + 1.5), 4.0))
    n_ep = summary["settings"]["eval_episodes"]
    for x, n in zip(xs, names):
        runs = conds[n]["per_run"]
        for j, r in enumerate(runs):
            final = [row[-1] for row in r["success_matrix"]] if not r["joint"] else r["success_matrix"][0]
            for t, v in enumerate(final):
                if v is None:
                    continue
                lo, hi = _wilson(v, n_ep)
                xx = x - 0.3 + 0.6 * (j * len(final) + t + 0.5) / (len(runs) * len(final))
                ax.errorbar(xx, v, yerr=[[v - lo], [hi - v]], fmt="o", ms=2, lw=0.6, color=f"C{t}")
    ax.set_xticks(xs)
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("success after the last task")
    ax.set_title(f"per run and task (colour), Wilson 95 % interval, n = {n_ep} episodes", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "final_success.png", dpi=120, bbox_inches="tight")
    plt.close(fig)

    if summary["study"] == "buffer_sweep":
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for method in ("random", "anchor20"):
            pts = [(float(budget_of(n)), conds[n]["metrics"].get("nbt")) for n in names if n.startswith(method + "@")]
            pts = [(b, e) for b, e in pts if e]
            if pts:
                ax.errorbar(
                    [b for b, _ in pts],
                    [e["per_task"]["mean"] for _, e in pts],
                    yerr=[e["per_task"]["sem"] or 0 for _, e in pts],
                    marker="o",
                    capsize=3,
                    label=f"{method} (per-task SEM)",
                )
        ax.set_xscale("log")
        ax.set_xlabel("buffer (fraction of past data)")
        ax.set_ylabel("NBT")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out_dir / "sweep_nbt.png", dpi=120, bbox_inches="tight")
        plt.close(fig)


def _num(x) -> float:
    if x is None:
        return float("nan")
    if isinstance(x, str):
        return float(x)  # "inf" / "-inf"
    return float(x)


def _budget_key(b: str) -> tuple[int, float]:
    if b == "none":
        return (0, 0.0)
    if b.endswith("fr"):
        return (1, float(b[:-2]))
    return (2, float(b))


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


# --------------------------------------------------------------------------------------------------------
# page
# --------------------------------------------------------------------------------------------------------
def _cell(e: dict | None) -> str:
    if not e or e["per_run"]["mean"] is None:
        return "–"

    def sem(x):
        return "–" if x["sem"] is None else f"{x['sem']:.3f}"

    return (
        f"{e['per_run']['mean']:.3f} ± {sem(e['per_task'])} (task, n={e['per_task']['n']}) "
        f"/ ± {sem(e['per_run'])} (run, n={e['per_run']['n']})"
    )


def _iv(c: dict) -> str:
    def f(x):
        return f"{_num(x):+.3f}" if x is not None else "–"

    return f"{f(c['estimate'])} [{f(c['low'])}, {f(c['high'])}]"


def format_markdown(summary: dict) -> str:
    """The results page: settings, table with both SEMs, paired comparisons with readings, matrices."""
    st = summary["settings"]
    fwt = summary.get("fwt_reached")
    lines = [
        f"# {summary['study']} on {summary['suite']} ({summary['scale']} scale, {summary['conditioning']} conditioning)",
        "",
        f"Command: `{summary['command']}`  ",
        *([f"Rebuild this page from the committed runs (a fresh clone is enough): `{summary['regenerate']}`  "]
          if summary.get("regenerate") else []),
        *([f"Runs trained by: {summary['produced_by']}  "] if summary.get("produced_by") else []),
        f"Machine: {summary['machine']}; one torch thread per run.  ",
        f"Settings: {st['steps']} steps/task, {st['episodes']} demos/task, batch {st['batch_size']}, "
        f"**{st['eval_episodes']} evaluation episodes per matrix entry**, {len(st['orders'])} task orders, "
        f"seeds {st['seeds']}; step 2 over "
        + ("the whole action chunk" if not st.get("disagreement_steps") else f"{st['disagreement_steps']} chunk steps")
        + f" with the {st.get('disagreement_rule', 'heldout')} rule; policy flags "
        f"`{' '.join(summary['policy_flags'])}`.  ",
        "FWT reached by sequential fine-tuning: "
        + (f"{fwt['mean']:.3f} (n={fwt['n']} runs)" if fwt and fwt["mean"] is not None else "not measured here")
        + "  ",
        *(f"Note: {n}  " for n in summary["notes"]),
        "",
        f"Runs: {summary['runs_committed']} of {summary['runs_planned']} committed under "
        f"`{st['commit_dir']}/` (this page reads only those).  ",
        "",
        f"## Task-conflict pairs (k = {st['n_pairs']}, cross-fitted by {st['cross_fit']})",
        "",
        f"Conflict NBT is the mean Δ(i, j) = c[i, j−1] − c[i, j] over the k = {st['n_pairs']} most conflicting "
        "(old ← new) task pairs that occur in a run's order. The pairs that score the runs of "
        + ("seed s are chosen on the baseline's runs of the other seeds"
           if st["cross_fit"] == "seed" else "one (order, seed) are chosen on the baseline's other runs")
        + " (mean Δ over the runs where the pair occurs), so no run is scored on pairs chosen on itself; a "
        "comparison scores both sides on the baseline's pairs.",
        "",
    ]
    if not any(cp["folds"] for cp in summary["conflict_pairs"].values()):
        lines.append("No baseline run is committed yet: no conflict pairs, no conflict NBT.")
    for sel, cp in summary["conflict_pairs"].items():
        for fold in cp["folds"]:
            if not fold["pairs"]:
                lines.append(f"* chosen on {sel}, fold {fold['fold']}: no other run to choose on (no conflict NBT)")
                continue
            pairs = ", ".join(
                f"{a} ← {n} ({_num(d):.2f})" if d is not None else f"{a} ← {n}"
                for (a, n), d in zip(fold["pairs"], fold["selection_mean_delta"])
            )
            lines.append(
                f"* chosen on {sel}, for fold {fold['fold']}: {pairs}; from {len(fold['selection_runs'])} runs "
                f"of {fold['n_available']} possible pairs"
            )
    lines += [
        "",
        "## Results",
        "",
        "Mean over runs; ± per-task SEM (the paper's error bars: per-task values pooled over all runs) and "
        "± per-run SEM (one value per run), each with its n. NBT, conflict NBT: forgetting (lower is better); "
        "AUC, FWT, final (average success after the last task): higher is better. Anchor concentration: "
        "share of the top-10 % anchors of a mining pass in the buffer (the independent pass is the one that "
        "is not true by construction).",
        "",
        "| condition | runs | FWT | NBT | AUC | final | conflict NBT | conc. (indep.) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in summary["conditions"].items():
        m = s["metrics"]
        lines.append(
            f"| {name} | {s['n_runs']} | {_cell(m.get('fwt'))} | {_cell(m.get('nbt'))} | {_cell(m.get('auc'))} | "
            f"{_cell(m.get('final'))} | {_cell(m.get('conflict_nbt'))} | "
            f"{_cell(m.get('anchor_concentration_independent'))} |"
        )
    lines += [
        "",
        "![comparison](comparison.png)",
        "",
        "## Paired comparisons",
        "",
        f"a − b over runs with the same order and seed; 95 % {st['pair_method']} interval on the mean paired "
        "difference"
        + (" (exact sign-flip permutation test over all 2^n sign vectors, or a seeded sample of them above "
           "n = 20, inverted into an interval; p: the test at 0; with n ≤ 5 pairs no p is below 0.05 and the "
           "interval is unbounded)" if st["pair_method"] == "permutation" else "")
        + ". \"effect\" only where the interval excludes zero.",
        "",
        "| metric | a | b | pairs | a − b [95 % interval] | p | reading |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in summary["comparisons"]:
        pv = "–" if c.get("p_value") is None else f"{_num(c['p_value']):.3f}"
        lines.append(f"| {c['metric']} | {c['a']} | {c['b']} | {c['n']} | {_iv(c)} | {pv} | {c['reading']} |")
    if summary["comparisons"]:
        lines += ["", "![paired](paired.png)"]
    fv = summary.get("forecast_validation")
    lines += ["", "## Forgetting forecast", ""]
    if fv:
        sp = fv["spearman"]
        lines.append(
            f"Spearman between the mining reports' forecast and the measured Δ(i, n) = c[i, n−1] − c[i, n], "
            f"over n = {fv['n_points']} distinct forecasts (of {fv['n_run_points']} run points: runs that share "
            "the policy a forecast was made from, e.g. every condition at boundary 1 of one order and seed, "
            "share one forecast, counted once with the mean of their measured Δ): "
            f"ρ = {_num(sp['estimate']):.2f} [{_num(sp['low']):.2f}, {_num(sp['high']):.2f}] (95 % bootstrap), "
            f"permutation p = {_num(fv['permutation_p']):.3f}; aim ≥ {fv['target']}."
        )
    else:
        lines.append("No scored run has a forecast in its mining reports.")
    lines += [
        "",
        "![final success](final_success.png)",
        "",
        "## Success matrices (c[i][j]: task i after task j; each entry ± its Wilson 95 % interval in summary.json)",
        "",
    ]
    for name, s in summary["conditions"].items():
        for r in s["per_run"]:
            wall = f", {r['wall_s']:.0f} s wall" if r.get("wall_s") else ""
            rows = "; ".join(
                "[" + ", ".join("–" if v is None else f"{v:.2f}" for v in row) + "]" for row in r["success_matrix"]
            )
            lines.append(f"* **{name}**, order {r['order']}, seed {r['seed']}{wall}: {rows}")
    lines += format_why(summary.get("buffer_why") or [])
    lines += ["", "## Reading", "", "(written by hand in reading.md, from the numbers above)", ""]
    return "\n".join(lines)


def format_why(rows: list[dict]) -> list[str]:
    """The page's "why" section: per AnchorER run and boundary, what its buffer held against RandER's and
    each old task's forgetting under both (``buffer_why``)."""
    if not rows:
        return []

    def counts(d: dict | None) -> str:
        return ", ".join(f"{t} {c}" for t, c in sorted((d or {}).items())) or "none"

    lines = [
        "",
        "## What the buffers held, and each pair's forgetting",
        "",
        "Per AnchorER run and task boundary n (the new task): the buffer's size, its anchors by the task they "
        "came from (mean anchor score), the frames of RandER's buffer (same run key, common random numbers) "
        "they displaced, by task, and for each old task i its forgetting Δ(i, n) = c[i, n−1] − c[i, n] under "
        "AnchorER and under RandER (lower is better; the last column AnchorER − RandER).",
        "",
        "| run | n: new task | buffer | anchors (mean score) | displaced from RandER's | old task: Δ AnchorER / Δ RandER (diff) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        score = "" if r.get("anchor_score_mean") is None else f" ({r['anchor_score_mean']:.3g})"
        pairs = "; ".join(
            f"{p['old']}: {p['delta']:+.2f} / {p['delta_baseline']:+.2f} ({p['a_minus_b']:+.2f})" for p in r["pairs"]
        )
        lines.append(
            f"| {r['condition']} vs {r['baseline']}, order {r['order']}, seed {r['seed']} | {r['boundary']}: "
            f"{r['new_task']} | {r['buffer_frames']} | {counts(r['anchors'])}{score} | "
            f"{r['displaced']} ({counts(r.get('displaced_from'))}) | {pairs} |"
        )
    return lines


def format_summary(summary: dict) -> str:
    lines = [
        f"{summary['study']} on {summary['suite']} ({summary['scale']}): {summary['runs_committed']} of "
        f"{summary['runs_planned']} runs committed; conflict pairs (k = {summary['settings']['n_pairs']}): "
        + "; ".join(
            f"{sel} fold {f['fold']}: {f['pairs']}" for sel, cp in summary["conflict_pairs"].items() for f in cp["folds"]
        )
    ]
    for name, s in summary["conditions"].items():
        m = s["metrics"]
        cells = " ".join(
            f"{k}={m[k]['per_run']['mean']:.3f}" for k in ("fwt", "nbt", "auc", "final", "conflict_nbt") if k in m
        )
        lines.append(f"{name:<24} runs={s['n_runs']:<3} {cells}")
    for c in summary["comparisons"]:
        lines.append(f"  {c['metric']}: {c['a']} - {c['b']} = {_iv(c)} -> {reading((_num(c['low']), _num(c['high'])))}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
