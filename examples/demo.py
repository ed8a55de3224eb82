"""The main job: the problem (forgetting) and its fix (replay), on one task sequence trained three ways.

    ./scripts/demo.sh                  # the demo (docs/demo.md: what it runs, how long, what it printed)
    python examples/demo.py --quick    # a smoke version of the same code path (tiny policy, a few steps)

1. Generates a fetch_goals dataset from the scripted MuJoCo experts (once): push_far, then push_right.
2. Trains the first task **once**, for all three runs: before the second task no buffer exists, so sequential
   fine-tuning, RandER and AnchorER train the same task 0 on the same data from the same seed. That run
   (``runs/task0_shared``, 2 torch threads: the other core is idle then) is stopped after task 0 and its
   evaluation, and each of the three runs starts from a copy of it (``benchmarks/jobs.py``
   ``clone_first_task``: task 0's checkpoint plus ``continual/state.json`` trimmed to task 0, then
   ``--resume=true``; the trainer's resume reproduces an uninterrupted run).
3. Trains the second task three ways side by side, one torch thread each: ``--continual.sampler=none``
   (sequential fine-tuning, no replay), ``random`` (RandER) and ``anchor`` (AnchorER, 20 % of the buffer
   mined anchors), the two buffers the same small size.
4. Prints one line per finished task per run while it runs, then the three success matrices and their
   metrics side by side and a two-line reading; writes ``demo_results.json`` and ``demo.png`` (the three
   matrices in one image) to ``--out``.

Rerunning the same command resumes whatever is unfinished (and only reprints a finished demo).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# The job helpers are shared with the studies (benchmarks/jobs.py: the competent CPU policy, the clone of a
# finished first task, the tracker flag, reading a finished run).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from jobs import STUDY_CPU_POLICY, clone_first_task, load_run, tracking_off  # noqa: E402

# The studies' step 2 (benchmarks/study.py DISAGREEMENT_STEPS / DISAGREEMENT_RULE,
# docs/results/step2_fetch_goals_carry.md): compare 4 chunk steps from the current frame, keep the top 10 %.
ANCHOR_MINER_FLAGS = ["--continual.miner.disagreement_steps=4", "--continual.miner.disagreement_threshold=top_share"]
# A DiffusionPolicy small enough for a smoke run (~30k parameters; the tests' TINY_POLICY).
TINY_POLICY = [
    "--policy.type=diffusion",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.horizon=8",
    "--policy.n_action_steps=4",
    "--policy.drop_n_last_frames=3",
    "--policy.down_dims=[16,32]",
    "--policy.diffusion_step_embed_dim=16",
    "--policy.num_inference_steps=4",
    "--policy.noise_scheduler_type=DDIM",
]
# Per size, every default the flags below can override. ``full`` is the demo (docs/demo.md says why these
# numbers): the competent configuration of docs/results/competence_fetch_goals.md at the longest training
# that fits 15 minutes on a 2-core machine. ``tiny`` exercises the same code path in well under a minute.
SIZES: dict[str, dict] = {
    "full": {
        "tasks": "push_far,push_right",
        "episodes": 50,
        "steps": 2500,
        "batch_size": 64,
        "budget": 50,
        "eval_episodes": 50,
        "eval_batch_size": 10,
        "heldout_episodes": 2,
        "log_freq": 250,
        "task0_threads": 2,
        "policy": STUDY_CPU_POLICY,
        "miner": [],
    },
    "tiny": {
        "tasks": "push_far,push_right",
        "episodes": 4,
        "steps": 4,
        "batch_size": 8,
        "budget": 10,
        "eval_episodes": 2,
        "eval_batch_size": 2,
        "heldout_episodes": 1,
        "log_freq": 2,
        "task0_threads": 1,
        "policy": TINY_POLICY,
        "miner": ["--continual.miner.k=3"],
    },
}
# The three runs: (name, folder under runs/, sampler flags). The shared first task's run is TASK0.
RUNS: list[tuple[str, str, list[str]]] = [
    ("sequential", "sequential", ["--continual.sampler=none"]),
    ("RandER", "rander", ["--continual.sampler=random"]),
    ("AnchorER", "anchorer", ["--continual.sampler=anchor"]),
]
TASK0 = "task0_shared"
COMPETENT = 0.7  # success of every task right after its own training (issue 23)
FORGETS = 0.5  # sequential fine-tuning's NBT that counts as visible forgetting
POLL_S = 1.0
# Costs on an idle core of the 2-core Xeon this demo is sized for (docs/demo.md), for the start-up estimate.
STEP_S = 0.115  # one training step of the full policy at batch 64, one torch thread
EPISODE_S = 0.33  # one evaluation episode, batched by 10
TWO_THREAD_SPEEDUP = 1.4  # assumed, not measured: task 0 with 2 torch threads


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder (default: %(default)s)")
    p.add_argument(
        "--size",
        choices=list(SIZES),
        default="full",
        help="full: the demo (about 13 minutes on 2 idle cores); tiny: a smoke run of the same code path",
    )
    p.add_argument("--quick", action="store_true", help="the same as --size=tiny")
    p.add_argument("--tasks", help="fetch_goals task names in training order, comma-separated (push_far,push_right)")
    p.add_argument("--episodes", type=int, help="expert demos per task (50)")
    p.add_argument("--steps", type=int, help="training steps per task, the same for every task (2500)")
    p.add_argument("--batch_size", type=int, help="batch size (64)")
    p.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (default: %(default)s)")
    p.add_argument("--budget", type=float, help="replay buffer size, in --budget_unit (50 frames)")
    p.add_argument(
        "--budget_unit",
        choices=["frames", "episodes", "fraction"],
        default="frames",
        help="unit of --budget: frames, episodes or fraction of the past training frames (default: %(default)s)",
    )
    p.add_argument("--replay_share", type=float, default=0.5, help="share of each batch replayed (default: %(default)s)")
    p.add_argument(
        "--anchor_share", type=float, default=0.2, help="AnchorER: share of the buffer that is mined anchors (%(default)s)"
    )
    p.add_argument("--eval_episodes", type=int, help="evaluation episodes per matrix entry (50: binomial SE <= 0.07)")
    p.add_argument("--seed", type=int, default=1000, help="training seed of all runs (default: %(default)s)")
    p.add_argument(
        "--task0_threads",
        type=int,
        help="torch threads of the shared first task, which trains alone (2 on a 2-core machine; 1 in --size=tiny)",
    )
    p.add_argument(
        "--launch",
        choices=["process", "fork"],
        default="process",
        help="process: each run is a lerobot-continual-train process (what a user runs); fork: a forked child "
        "of this process, which has imported the trainer once (the tests; no interpreter start per run)",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.size = "tiny"
    for key, value in SIZES[args.size].items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    args.tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if len(args.tasks) < 2:
        p.error(f"--tasks={','.join(args.tasks)} names {len(args.tasks)} task(s); the demo needs at least 2")
    for name in ("episodes", "steps", "batch_size", "eval_episodes", "task0_threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name}={getattr(args, name)} must be >= 1")
    if not args.budget > 0:
        p.error(f"--budget={args.budget} must be > 0: the two replay runs need a buffer")
    return args


# --------------------------------------------------------------------------------------------------------
# launching runs: a lerobot-continual-train process, or a forked child of this process
# --------------------------------------------------------------------------------------------------------
def run_env(threads: int) -> dict[str, str]:
    """The environment of one run: ``threads`` torch threads, no hub, no tracker, headless MuJoCo."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "HF_HUB_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "TQDM_DISABLE": "1",
    }
    env.setdefault("MUJOCO_GL", "egl")
    return env


class Handle:
    """A started run: ``poll()`` (its exit code, None while it runs) and ``stop()`` (SIGTERM: the trainer
    stops at its next safe point, here after the current task's evaluation)."""

    def poll(self) -> int | None:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError


class ProcessHandle(Handle):
    def __init__(self, args: list[str], log: Path, threads: int) -> None:
        exe = Path(sys.executable).parent / "lerobot-continual-train"
        if not exe.exists():
            raise SystemExit(
                f"{exe} is missing: install the plugin into this environment (./scripts/setup_env.sh) or pass "
                "--launch=fork"
            )
        self._log = open(log, "a")  # noqa: SIM115 - closed when the process has ended
        self._log.write(f"\n$ lerobot-continual-train {' '.join(args)}\n")
        self._log.flush()
        self._proc = subprocess.Popen(
            [str(exe), *args], stdout=self._log, stderr=subprocess.STDOUT, env=run_env(threads)
        )

    def poll(self) -> int | None:
        code = self._proc.poll()
        if code is not None and not self._log.closed:
            self._log.close()
        return code

    def stop(self) -> None:
        self._proc.send_signal(signal.SIGTERM)


def preimport_trainer() -> None:
    """Import what ``lerobot-continual-train`` imports when it runs, so that forked runs inherit it instead of
    each importing LeRobot's training stack again (seconds of CPU per run)."""
    import importlib

    for name in (
        "lerobot.envs",
        "lerobot.policies",
        "lerobot.rewards",
        "lerobot.scripts.lerobot_train",
        "lerobot.policies.diffusion.modeling_diffusion",
        "lerobot_anchors.cli.train",
        "lerobot_anchors.train.entry",
        "lerobot_anchors.train.loop",
        "lerobot_anchors.eval.rollout",
        "lerobot_anchors.eval.plots",
        "lerobot_anchors.anchors.miner",
    ):
        try:
            importlib.import_module(name)
        except ImportError:  # a module this LeRobot release does not have: the run imports what it needs
            pass


class ForkHandle(Handle):
    """``lerobot-continual-train``'s ``main()`` in a forked child: the same run without a new interpreter
    (the trainer's imports are inherited), for the tests. Exit status as ``subprocess`` reports it."""

    def __init__(self, args: list[str], log: Path, threads: int) -> None:
        import logging

        from lerobot_anchors.cli import train as cli_train

        with open(log, "a") as f:
            f.write(f"\n$ lerobot-continual-train {' '.join(args)}\n")
        sys.stdout.flush()
        sys.stderr.flush()
        with warnings.catch_warnings():
            # Python warns that forking a process with threads may deadlock; the children only run the
            # trainer (the tests' support.run_forked does the same). --launch=process is the default.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # the child: never returns
            code = 1
            try:
                fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
                sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
                root = logging.getLogger()
                for h in list(root.handlers):  # the parent's handlers write to the parent's streams
                    root.removeHandler(h)
                for s in (signal.SIGTERM, signal.SIGINT):
                    signal.signal(s, signal.SIG_DFL)
                os.environ.clear()
                os.environ.update(run_env(threads))
                import torch

                torch.set_num_threads(threads)
                sys.argv = ["lerobot-continual-train", *args]
                try:
                    result = cli_train.main()
                    code = result if isinstance(result, int) else 0
                except SystemExit as exc:
                    code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:  # noqa: BLE001 - a traceback in the log, as a process would print
                import traceback

                traceback.print_exc()
                code = 1
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        self._pid, self._code = pid, None

    def poll(self) -> int | None:
        if self._code is None:
            done, status = os.waitpid(self._pid, os.WNOHANG)
            if done:
                self._code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        return self._code

    def stop(self) -> None:
        if self._code is None:
            os.kill(self._pid, signal.SIGTERM)


@dataclass
class Run:
    """One continual run of the demo and what has been said about it."""

    name: str
    out_dir: Path
    args: list[str]
    threads: int = 1
    handle: Handle | None = None
    started: float = 0.0
    wall_s: float | None = None
    reported: set[int] = field(default_factory=set)

    def state(self) -> dict | None:
        try:
            return json.loads((self.out_dir / "continual" / "state.json").read_text())
        except (OSError, ValueError):  # not written yet (or being replaced)
            return None

    def command(self) -> list[str]:
        args = [*self.args, f"--output_dir={self.out_dir}"]
        return [*args, "--resume=true"] if self.out_dir.exists() else args

    def start(self, launch: str, log_dir: Path) -> None:
        log_dir.mkdir(parents=True, exist_ok=True)
        cls = ProcessHandle if launch == "process" else ForkHandle
        self.started = time.time()
        self.handle = cls(self.command(), log_dir / f"{self.name}.log", self.threads)


def fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def report_progress(run: Run, tasks: list[str], steps: int, label: str | None = None) -> None:
    """One line per task the run has evaluated since the last call: run, task, steps, seconds, success."""
    state = run.state()
    if state is None:
        return
    for k, done in enumerate(state["evaluated"]):
        if not done or k in run.reported:
            continue
        run.reported.add(k)
        own = state["success"][k][k]
        old = ", ".join(f"{tasks[i]} {fmt(state['success'][i][k])}" for i in range(k))
        secs = time.time() - run.started
        print(
            f"[demo] {label or run.name:<12} task {k} {tasks[k]:<11} {steps} steps  {secs:5.0f} s  "
            f"success {fmt(own)}" + (f"  (old: {old})" if old else ""),
            flush=True,
        )


def wait_for(runs: list[Run], tasks: list[str], steps: int, stop_after_task0: bool = False) -> dict[str, int]:
    """Poll the started runs until they end, printing progress; ``stop_after_task0``: ask each to stop as
    soon as its task 0 is trained (it stops after that task's evaluation). Returns the exit codes."""
    codes: dict[str, int] = {}
    asked: set[str] = set()
    while len(codes) < len(runs):
        time.sleep(POLL_S)
        for run in runs:
            if run.name in codes:
                continue
            state = run.state()
            if stop_after_task0 and run.name not in asked and state is not None and state["trained"][0]:
                run.handle.stop()
                asked.add(run.name)
            code = run.handle.poll()
            report_progress(run, tasks, steps, label="shared" if stop_after_task0 else None)
            if code is not None:
                codes[run.name] = code
                run.wall_s = time.time() - run.started
    return codes


# --------------------------------------------------------------------------------------------------------
# the demo
# --------------------------------------------------------------------------------------------------------
def settings(args: argparse.Namespace) -> dict:
    """What makes two demos the same demo (an --out that holds another one is refused)."""
    keys = ("size", "tasks", "episodes", "steps", "batch_size", "lr", "budget", "budget_unit", "replay_share",
            "anchor_share", "eval_episodes", "seed")  # fmt: skip
    return {k: getattr(args, k) for k in keys}


def budget_label(args: argparse.Namespace) -> str:
    if args.budget_unit == "fraction":
        return f"{args.budget:.0%} of past frames"
    return f"{args.budget:g} {args.budget_unit}"


def make_dataset(args: argparse.Namespace, root: Path) -> list[str]:
    """The demo's dataset (generated once) and its task descriptions, in training order."""
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite("fetch_goals", tasks=args.tasks)
    if not (root / "meta" / "info.json").exists():
        t0 = time.time()
        report = generate_dataset(
            suite, args.tasks, episodes_per_task=args.episodes, repo_id="local/fetch_goals_demo", root=root,
            seed=0, progress=False,
        )  # fmt: skip
        if not getattr(report, "complete", True):
            raise SystemExit(f"[demo] the experts made fewer than {args.episodes} demos of a task: {report}")
        print(f"[demo] data: {args.episodes} expert demos of each of {args.tasks} in {time.time() - t0:.0f} s", flush=True)
    return [suite.task_description(t) for t in args.tasks]


def run_flags(args: argparse.Namespace, data_root: Path, descriptions: list[str]) -> list[str]:
    """The flags every run shares (the sampler and its options are added per run)."""
    return [
        "--dataset.repo_id=local/fetch_goals_demo",
        f"--dataset.root={data_root}",
        *args.policy,
        f"--policy.optimizer_lr={args.lr}",
        "--env.type=fetch_goals",
        f"--env.task={','.join(args.tasks)}",
        f"--continual.tasks=[{','.join(descriptions)}]",
        f"--continual.steps_per_task={args.steps}",
        f"--batch_size={args.batch_size}",
        f"--continual.replay_share={args.replay_share}",
        f"--continual.heldout_episodes={args.heldout_episodes}",
        f"--continual.eval.n_episodes={args.eval_episodes}",
        f"--continual.eval.batch_size={min(args.eval_batch_size, args.eval_episodes)}",
        f"--seed={args.seed}",
        f"--log_freq={args.log_freq}",
        *tracking_off(),
    ]


def buffer_flags(args: argparse.Namespace, sampler_flags: list[str]) -> list[str]:
    sampler = sampler_flags[0].split("=", 1)[1]
    if sampler == "none":
        return []
    flags = [f"--continual.buffer.budget={args.budget:g}", f"--continual.buffer.unit={args.budget_unit}"]
    if sampler == "anchor":
        flags += [f"--continual.anchor.anchor_share={args.anchor_share}", *ANCHOR_MINER_FLAGS, *args.miner]
    return flags


def predicted_minutes(args: argparse.Namespace) -> float:
    """A rough wall-clock estimate on an idle 2-core machine (docs/demo.md has the measured one)."""
    n = len(args.tasks)
    task0 = args.steps * STEP_S / min(TWO_THREAD_SPEEDUP, args.task0_threads) + args.eval_episodes * EPISODE_S
    later = 3 * (n - 1) * args.steps * STEP_S + 3 * sum(k + 1 for k in range(1, n)) * args.eval_episodes * EPISODE_S
    overhead = 20 + 20 + (3 * 15 + 20) / 2  # data, the first run's start; the three runs' starts, mining, plots
    return (task0 + later / 2 + overhead) / 60


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    cfg_path = out / "demo_config.json"
    if cfg_path.exists() and json.loads(cfg_path.read_text()) != settings(args):
        raise SystemExit(
            f"[demo] --out={args.out} holds a demo with other settings ({cfg_path.name}: "
            f"{json.loads(cfg_path.read_text())}); pass another --out or delete that folder"
        )
    cfg_path.write_text(json.dumps(settings(args), indent=2))
    if args.launch == "fork":
        preimport_trainer()

    tag = f"{'_'.join(args.tasks)}_{args.episodes}ep"
    data_root = out / "data" / tag
    descriptions = make_dataset(args, data_root)
    common = run_flags(args, data_root, descriptions)
    runs = [Run(name, out / "runs" / folder, [*common, *flags, *buffer_flags(args, flags)]) for name, folder, flags in RUNS]
    base = Run(TASK0, out / "runs" / TASK0, [*common, "--continual.sampler=none"], threads=args.task0_threads)
    log_dir = out / "logs"
    print(
        f"[demo] {len(args.tasks)} tasks {args.tasks}, {args.steps} steps each, three runs: sequential fine-tuning "
        f"(no replay), RandER and AnchorER with a buffer of {budget_label(args)}; {args.eval_episodes} evaluation "
        f"episodes per entry. Expected ~{predicted_minutes(args):.0f} min on 2 idle cores (size {args.size}); "
        f"logs in {log_dir}",
        flush=True,
    )

    # 1. the first task, once for all three runs
    t_task0 = time.time()
    task0_s = None
    missing = [r for r in runs if not r.out_dir.exists()]
    if missing:
        state = base.state()
        if not (state and state["trained"][0] and state["evaluated"][0]):
            print(
                f"[demo] task 0 ({args.tasks[0]}) is trained once and shared by the three runs (no buffer exists "
                f"before task 1); {args.task0_threads} torch thread(s)",
                flush=True,
            )
            base.start(args.launch, log_dir)
            codes = wait_for([base], args.tasks, args.steps, stop_after_task0=True)
            state = base.state()
            if not (state and state["trained"][0] and state["evaluated"][0]):
                print(
                    f"[demo] the shared task-0 run failed (exit {codes[base.name]}); see {log_dir / (TASK0 + '.log')}. "
                    "Rerun this command to resume.",
                    file=sys.stderr,
                )
                return 1
            task0_s = time.time() - t_task0
        for run in missing:
            if not clone_first_task(base.out_dir, run.out_dir, args.steps):
                print(f"[demo] could not copy task 0 of {base.out_dir} into {run.out_dir}", file=sys.stderr)
                return 1
            run.reported.add(0)
        print(f"[demo] task 0 copied into {', '.join(r.name for r in missing)}", flush=True)

    # 2. the later tasks, the three runs side by side (one torch thread each)
    pending = [r for r in runs if load_run(r.out_dir) is None]
    t_rest = time.time()
    if pending:
        later = ", ".join(args.tasks[1:])
        print(f"[demo] task(s) {later}: {', '.join(r.name for r in pending)} side by side", flush=True)
        for run in pending:
            state = run.state() or {"evaluated": []}
            run.reported.update(k for k, done in enumerate(state["evaluated"]) if done)
            run.start(args.launch, log_dir)
        codes = wait_for(pending, args.tasks, args.steps)
        failed = {n: c for n, c in codes.items() if c != 0}
        if failed:
            print(
                f"[demo] run(s) failed: {failed}; see {log_dir}. Rerun this command to resume.", file=sys.stderr
            )
            return 1
    rest_s = time.time() - t_rest if pending else None

    # 3. the result
    loaded = {r.name: load_run(r.out_dir) for r in runs}
    if any(v is None for v in loaded.values()):
        print(f"[demo] a run has no finished results: {[n for n, v in loaded.items() if v is None]}", file=sys.stderr)
        return 1
    labels = {"sequential": "sequential (no replay)", "RandER": "RandER", "AnchorER": "AnchorER"}
    print("\n" + side_by_side(loaded, args.tasks, labels, budget_label(args), args.eval_episodes))
    print("\n" + metrics_table(loaded))
    checks = targets(loaded)
    lines = reading(loaded, args, checks)
    print("\n" + "\n".join(lines))
    low = min(v for d in checks["success_after_own_training"].values() for v in d)
    print(
        f"[demo] targets: every task >= {COMPETENT} right after its training: {'yes' if checks['competent'] else 'no'} "
        f"(lowest {fmt(low)}); sequential NBT >= {FORGETS}: {'yes' if checks['sequential_forgets'] else 'no'} "
        f"({fmt(checks['sequential_nbt'])})"
    )
    figure = out / "demo.png"
    plot_matrices(loaded, args.tasks, run_titles(loaded, labels, budget_label(args)), figure, args.eval_episodes)
    wall = time.time() - t_start
    results = {
        "tasks": args.tasks,
        "settings": settings(args),
        "runs": {
            r.name: {
                "sampler": next(a.split("=", 1)[1] for a in r.args if a.startswith("--continual.sampler=")),
                "dir": str(r.out_dir.relative_to(out)),
                "success_matrix": [[None if np.isnan(v) else float(v) for v in row] for row in loaded[r.name]["c"]],
                "metrics": {k: loaded[r.name]["metrics"].get(k) for k in ("fwt", "nbt", "auc", "fwt_per_task", "nbt_per_task")},
                "final_mean_success": float(np.nanmean(loaded[r.name]["final"])),
                "wall_s": r.wall_s,
                "command": ["lerobot-continual-train", *r.args, f"--output_dir={r.out_dir}"],
            }
            for r in runs
        },
        "shared_task0": {
            "dir": str(base.out_dir.relative_to(out)),
            "steps": args.steps,
            "threads": args.task0_threads,
            "success": loaded["sequential"]["c"][0, 0].item(),
            "wall_s": task0_s,
            "copied_into": [r.name for r in runs],
        },
        "targets": checks,
        "reading": lines,
        "figure": figure.name,
        "timings_s": {"task0": task0_s, "later_tasks": rest_s, "total_this_invocation": wall},
    }
    (out / "demo_results.json").write_text(json.dumps(results, indent=2))
    print(f"\n[demo] wall time {wall:.0f} s (this invocation); results {out / 'demo_results.json'}, figure {figure}")
    print(f"[demo] runs (checkpoints, plots, buffers) under {out / 'runs'}; logs under {log_dir}")
    return 0


def run_titles(loaded: dict, labels: dict[str, str], budget: str) -> list[str]:
    """Each run's name, with its buffer size where it has one."""
    return [labels[name] + ("" if name == "sequential" else f", {budget}") for name in loaded]


def side_by_side(loaded: dict, tasks: list[str], labels: dict[str, str], budget: str, episodes: int) -> str:
    """The three success matrices next to each other."""
    n, cell, gap = len(tasks), 9, 4
    first = max(len(f"{i} {t}") for i, t in enumerate(tasks)) + 2
    titles = run_titles(loaded, labels, budget)
    widths = [max(n * cell, len(t)) for t in titles]
    lines = [f"Success c[i][j] = task i after training task j ({episodes} episodes per entry; - = not trained yet)"]
    lines.append(" " * first + (" " * gap).join(f"{t:>{w}}" for t, w in zip(titles, widths)))
    lines.append(
        " " * first + (" " * gap).join("".join(f"{'after ' + str(j):>{cell}}" for j in range(n)).rjust(w) for w in widths)
    )
    for i, t in enumerate(tasks):
        cells = ("".join(f"{fmt(v):>{cell}}" for v in r["c"][i]).rjust(w) for r, w in zip(loaded.values(), widths))
        lines.append(f"{str(i) + ' ' + t:<{first}}" + (" " * gap).join(cells))
    return "\n".join(lines)


def metrics_table(loaded: dict) -> str:
    names = list(loaded)
    rows = [
        ("FWT: success right after training (higher better)", lambda r: r["metrics"].get("fwt")),
        ("NBT: success lost on old tasks (lower better)", lambda r: r["metrics"].get("nbt")),
        ("AUC (higher better)", lambda r: r["metrics"].get("auc")),
        ("final mean success (higher better)", lambda r: float(np.nanmean(r["final"]))),
    ]
    lines = [f"{'':<52}" + "".join(f"{n:>12}" for n in names)]
    for label, get in rows:
        lines.append(f"{label:<52}" + "".join(f"{fmt(get(loaded[n])):>12}" for n in names))
    return "\n".join(lines)


def targets(loaded: dict) -> dict:
    """The demo's two conditions (issue 23): every policy competent, sequential fine-tuning forgetting."""
    diag = {n: [float(v) for v in np.diag(r["c"])] for n, r in loaded.items()}
    nbt = loaded["sequential"]["metrics"].get("nbt")
    return {
        "competent_threshold": COMPETENT,
        "success_after_own_training": diag,
        "competent": all(v >= COMPETENT for d in diag.values() for v in d),
        "sequential_nbt": nbt,
        "forgetting_threshold": FORGETS,
        "sequential_forgets": nbt is not None and nbt >= FORGETS,
    }


def reading(loaded: dict, args: argparse.Namespace, checks: dict) -> list[str]:
    """Two lines: what the numbers say (worded by what they are), and why they are not evidence."""
    nbt = {n: fmt(r["metrics"].get("nbt")) for n, r in loaded.items()}
    buffer = f"a buffer of {budget_label(args)}"

    def kept(name: str) -> str:
        """What a replay run's NBT says, worded by its sign (a negative NBT is old-task success gained)."""
        value = loaded[name]["metrics"].get("nbt")
        if value is None or not math.isfinite(value):
            return f"NBT {nbt[name]} with {name}"
        if value < 0:
            return f"nothing lost with {name} (NBT {nbt[name]}: the old task(s) even gained)"
        if value == 0:
            return f"nothing lost with {name} (NBT {nbt[name]})"
        return f"{nbt[name]} lost with {name}"

    if checks["sequential_forgets"]:
        first = (
            f"Reading: without replay the policy forgets its old task(s) (NBT {nbt['sequential']}: success lost "
            f"once later tasks are trained); with {buffer}: {kept('RandER')}, {kept('AnchorER')}."
        )
    else:
        first = (
            f"Reading: here sequential fine-tuning lost only {nbt['sequential']} of its old-task success (NBT < "
            f"{FORGETS}), so there was little for replay to save; with {buffer}: RandER {nbt['RandER']}, AnchorER "
            f"{nbt['AnchorER']}."
        )
    if not checks["competent"]:
        first += f" Not every policy reached {COMPETENT} right after its own training."
    se = 0.5 / math.sqrt(args.eval_episodes)
    second = (
        f"Caveat: one task order, one seed, {args.eval_episodes} episodes per entry (binomial SE <= {se:.2f}): "
        "a demonstration, not evidence; the multi-order, multi-seed studies are in docs/results/."
    )
    if args.size == "tiny":
        second += " (--size tiny: a smoke run; its numbers mean nothing.)"
    return [first, second]


def plot_matrices(loaded: dict, tasks: list[str], titles: list[str], path: Path, episodes: int) -> None:
    """The three success matrices in one image, each titled with its run, buffer, FWT and NBT."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(tasks)
    fig, axes = plt.subplots(1, len(loaded), figsize=(3.2 * len(loaded) + 0.8, 1.0 * n + 1.9), squeeze=False)
    im = None
    for k, (ax, title, r) in enumerate(zip(axes[0], titles, loaded.values())):
        c = np.ma.masked_invalid(r["c"])
        im = ax.imshow(c, vmin=0, vmax=1, cmap="viridis")
        for i in range(n):
            for j in range(n):
                if not np.isnan(r["c"][i, j]):
                    v = r["c"][i, j]
                    ax.text(j, i, f"{v:.2f}", ha="center", va="center", color="black" if v > 0.6 else "white")
        ax.set_xticks(range(n), [f"after {t}" for t in tasks], fontsize=8)
        ax.set_yticks(range(n), tasks if k == 0 else [], fontsize=8)  # the rows are the same tasks
        m = r["metrics"]
        ax.set_title(f"{title}\nFWT {fmt(m.get('fwt'))}  NBT {fmt(m.get('nbt'))}", fontsize=9)
    fig.suptitle(f"success of task (row) after training task (column); {episodes} episodes each, one order, one seed", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
