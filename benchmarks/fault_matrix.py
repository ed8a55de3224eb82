"""Fault injection in a run long enough to succeed (issue 14): kill a run at every fault point, resume it
each time, and compare it with the same run never interrupted.

The schedule is that of ``tests/test_reliability.py::test_kill_at_every_point_then_resume_equals_the_
uninterrupted_run`` (``tests/reliability_helpers.py``: before the first checkpoint, mid-task past a
``save_freq`` checkpoint, during mining, between a buffer's export and its upload, with the hub down, a
real SIGTERM mid-task 1, during an evaluation), on a configuration whose success matrix is not all zeros:
the studies' fetch_goals push dataset (50 demos per task), the [32,64,128] diffusion U-Net, DDIM 10 steps,
``--continual.sampler=anchor`` with a 1 % buffer pushed to the loopback hub of tests/hub_support.py, 20
evaluation episodes per entry. Compared: the sha256 of every numbered checkpoint's weights both runs wrote
(every task-end and ``save_freq`` checkpoint), the final weights, loss matrix, success matrix and every
boundary's buffer manifest; also that no pushed file names a local path or the user, and that the hub token
is in no log.

Resumable-ish: the uninterrupted run is reused once complete, and the faulted run goes on from the stage
after the last one finished (``<work>/progress.json``; the in-memory hub of an interrupted benchmark is
lost, so its pushed-file check then covers only what the restarted benchmark saw).

Usage (one thread, one process: the machine is shared; the dataset first, once)::

    lerobot-anchors-generate --suite=fetch_goals --tasks=[push_left,push_right,push_far] \
        --episodes_per_task=50 --repo_id=local/fetch_goals_push --root=outputs/fault_matrix/data_fetch_goals_push_50ep
    OMP_NUM_THREADS=1 python benchmarks/fault_matrix.py --steps 600 --json docs/results/reliability_faults.json

Every training run is a process (``reliability_helpers.run_train``: the console script with huggingface_hub
routed to the loopback hub), started under ``nice -n <--nice>``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests"))  # the shared harness and the loopback hub live with the tests

from hub_support import FakeHub, machine_markers  # noqa: E402
from reliability_helpers import HUB_TOKEN, fault_env, fault_schedule, has_traceback, outcome, run_train  # noqa: E402

logger = logging.getLogger("fault_matrix")

WORK = Path("outputs/fault_matrix")  # relative to the working directory, as the other benchmarks' outputs
DATA = WORK / "data_fetch_goals_push_50ep"
REPO_ID = "local/fetch_goals_push"
TASKS = ["push the block to the left", "push the block to the right"]


def run_args(a: argparse.Namespace, out: Path, push: bool) -> list[str]:
    """The studies' configuration (competence_chain.sh) on 2 of the dataset's 3 tasks, anchor sampler."""
    args = [
        f"--dataset.repo_id={a.repo_id}", f"--dataset.root={a.data}",
        "--policy.type=diffusion", "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.n_obs_steps=2",
        "--policy.horizon=16", "--policy.n_action_steps=8", "--policy.drop_n_last_frames=7",
        "--policy.down_dims=[32,64,128]", "--policy.diffusion_step_embed_dim=64",
        "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10", "--policy.optimizer_lr=0.0003",
        "--env.type=fetch_goals", "--env.task=push_left,push_right,push_far",
        f"--continual.tasks=[{','.join(TASKS)}]",
        "--continual.sampler=anchor", "--continual.buffer.unit=fraction", f"--continual.buffer.budget={a.budget}",
        "--continual.replay_share=0.5", "--continual.heldout_episodes=2",
        f"--continual.steps_per_task={a.steps}", f"--continual.save_freq={a.save_freq}",
        f"--continual.eval.n_episodes={a.episodes}", f"--continual.eval.batch_size={min(10, a.episodes)}",
        "--batch_size=64", "--seed=1000", "--log_freq=100", "--trackio.enable=false",
        f"--output_dir={out}",
    ]  # fmt: skip
    if push:
        args += ["--continual.buffer.push_to_hub=true", "--continual.buffer.push_repo_prefix=me/faults"]
    return args


def _progress(work: Path) -> dict:
    path = work / "progress.json"
    return json.loads(path.read_text()) if path.exists() else {"stages": []}


def _save_progress(work: Path, progress: dict) -> None:
    tmp = work / "progress.json.tmp"
    tmp.write_text(json.dumps(progress, indent=2))
    os.replace(tmp, work / "progress.json")


def _log(work: Path, name: str, res) -> Path:
    path = work / "logs" / f"{name}.log"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"rc={res.returncode}\n--- stdout\n{res.stdout}\n--- stderr\n{res.stderr}")
    return path


def uninterrupted(a: argparse.Namespace, work: Path, progress: dict) -> dict:
    out = work / "uninterrupted"
    if "uninterrupted" in progress and (out / "continual" / "metrics.json").exists():
        logger.info("uninterrupted run: reused (%s)", out)
        return progress["uninterrupted"]
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.monotonic()
    res = run_train(work, run_args(a, out, push=False), fault_env(work), timeout=6 * 3600, prefix=a.prefix)
    _log(work, "uninterrupted", res)
    if res.returncode != 0:
        raise SystemExit(f"the uninterrupted run failed (exit {res.returncode}): {work / 'logs'}")
    progress["uninterrupted"] = {"wall_s": round(time.monotonic() - t0, 1)}
    _save_progress(work, progress)
    logger.info("uninterrupted run: %.0f s", progress["uninterrupted"]["wall_s"])
    return progress["uninterrupted"]


def faulted(a: argparse.Namespace, work: Path, progress: dict) -> list[dict]:
    out = work / "faulted"
    if not progress["stages"]:
        shutil.rmtree(out, ignore_errors=True)
    args = run_args(a, out, push=True)
    schedule = fault_schedule(a.steps, a.save_freq)
    leaks: list[str] = []
    ran = False
    with FakeHub() as hub:
        for i, fault in enumerate(schedule):
            if i < len(progress["stages"]):
                continue
            ran = True
            cmd = args if i == 0 else [*args, "--resume=true"]
            if fault.hub_fails:
                hub.fail["commit"] = 500
            t0 = time.monotonic()
            res = run_train(
                work, cmd, fault_env(work, hub, **fault.points()), timeout=6 * 3600, prefix=a.prefix
            )
            hub.fail.clear()
            log = _log(work, f"faulted_{i}", res)
            text = res.stdout + res.stderr
            stage = {
                "stage": i, "fault": fault.name, "point": fault.crash or fault.signal, "expected_rc": fault.rc,
                "rc": res.returncode, "traceback": has_traceback(text), "token_in_log": HUB_TOKEN in text,
                "wall_s": round(time.monotonic() - t0, 1), "log": str(log.relative_to(work)),
            }  # fmt: skip
            logger.info("stage %d (%s): exit %d (expected %d), %.0f s", i, fault.name, res.returncode, fault.rc,
                        stage["wall_s"])  # fmt: skip
            if res.returncode != fault.rc or stage["traceback"]:
                raise SystemExit(f"stage {i} ({fault.name}) ended with exit {res.returncode}: {log}")
            progress["stages"].append(stage)
            _save_progress(work, progress)
        if not ran:  # every stage was done by an earlier invocation: its hub is gone, keep its findings
            return progress["stages"]
        markers = machine_markers(work.resolve(), Path(a.data).resolve(), REPO_ROOT)
        for rel, data in hub.files.items():
            text = data.decode("utf-8", errors="replace")
            leaks += [f"{rel}: {m}" for m in markers if m in text]
            if HUB_TOKEN in data.decode("latin-1"):
                leaks.append(f"{rel}: the hub token")
        progress["pushed_files"] = sorted(hub.files)
        progress["pushed_leaks"] = leaks
        _save_progress(work, progress)
    return progress["stages"]


def _nan_to_none(matrix: np.ndarray) -> list:
    """JSON has no NaN: an entry not measured (a task after a later one) is ``null``."""
    return [[None if np.isnan(v) else float(v) for v in row] for row in matrix]


def compare(work: Path) -> dict:
    ref, got = outcome(work / "uninterrupted"), outcome(work / "faulted")
    common = sorted(set(ref["checkpoints"]) & set(got["checkpoints"]))
    ckpt_same = {name: ref["checkpoints"][name] == got["checkpoints"][name] for name in common}
    manifests = [a.equals(b) for a, b in zip(ref["manifests"], got["manifests"])]
    loss_same = ref["loss"].shape == got["loss"].shape and bool(
        np.allclose(ref["loss"], got["loss"], rtol=1e-5, equal_nan=True)
    )
    return {
        "checkpoints_compared": common,
        "checkpoints_only_uninterrupted": sorted(set(ref["checkpoints"]) - set(got["checkpoints"])),
        "checkpoints_only_faulted": sorted(set(got["checkpoints"]) - set(ref["checkpoints"])),
        "identical": {
            "checkpoint_weights": all(ckpt_same.values()) and bool(common),
            "final_weights": ref["weights"] == got["weights"],
            "loss_matrix": loss_same,
            "loss_matrix_bitwise": ref["loss"].shape == got["loss"].shape
            and bool(np.array_equal(ref["loss"], got["loss"], equal_nan=True)),
            "success_matrix": ref["success"] == got["success"],
            "manifests": len(ref["manifests"]) == len(got["manifests"]) and all(manifests),
        },
        "checkpoint_weights": {n: {"same": s, "sha256": ref["checkpoints"][n]} for n, s in ckpt_same.items()},
        "success_uninterrupted": ref["success"],
        "success_faulted": got["success"],
        "loss_uninterrupted": _nan_to_none(ref["loss"]),
        "loss_faulted": _nan_to_none(got["loss"]),
        "manifest_sizes": [len(m) for m in ref["manifests"]],
        "manifest_reasons": [sorted(set(m.reasons.tolist())) for m in ref["manifests"]],
        "metrics_complete": [ref["metrics_complete"], got["metrics_complete"]],
    }


def render_md(r: dict) -> str:
    """The result as docs/results/reliability_faults.md (a table per artifact, one row per stage)."""
    yes = {True: "**yes**", False: "**NO**"}
    st = r["settings"]
    lines = [
        "# Fault injection at length: killed at every point and resumed = the uninterrupted run (issue 14)",
        "",
        f"Command: `{r['command']}` (`benchmarks/fault_matrix.py`; JSON: `reliability_faults.json`).",
        "",
        f"Machine: {r['machine']['processor']}, {r['machine']['cpus']} CPUs shared with other agents, one torch "
        f"thread, `nice -n 5`, LeRobot {r['machine']['lerobot']}, Python {r['machine']['python']}.",
        "",
        f"Settings: tasks {st['tasks']} of `{st['dataset']}` (fetch_goals, 50 demos per task), "
        f"`--continual.sampler={st['sampler']}`, buffer {st['budget_fraction']:.0%} of the past, "
        f"**{st['steps_per_task']} steps per task**, `--continual.save_freq={st['save_freq']}`, "
        f"{st['eval_episodes']} evaluation episodes per (task, entry), the [32,64,128] diffusion U-Net "
        "(DDIM 10 steps, lr 3e-4, batch 64, horizon 16, 2 obs / 8 action steps); the faulted run pushes each "
        "buffer to the loopback hub of tests/hub_support.py.",
        "",
        "| artifact | identical |",
        "|---|---|",
    ]
    ident = r["identical"]
    lines += [
        f"| weights of every checkpoint both runs wrote ({', '.join(r['checkpoints_compared'])}) | "
        f"{yes[ident['checkpoint_weights']]} |",
        f"| final weights (`checkpoints/last`) | {yes[ident['final_weights']]} |",
        f"| held-out loss matrix | {yes[ident['loss_matrix']]} (bitwise: {ident['loss_matrix_bitwise']}) |",
        f"| success matrix | {yes[ident['success_matrix']]} |",
        f"| buffer manifests (sizes {r['manifest_sizes']}) | {yes[ident['manifests']]} |",
        "",
        "Success (row: task, column: after task; uninterrupted / faulted):",
        "",
        "| task | " + " | ".join(f"after {j}" for j in range(len(r["success_uninterrupted"]))) + " |",
        "|---|" + "---|" * len(r["success_uninterrupted"]),
    ]
    for i, (a, b) in enumerate(zip(r["success_uninterrupted"], r["success_faulted"])):
        cells = [f"{x} / {y}" if x is not None else "—" for x, y in zip(a, b)]
        lines.append(f"| {st['tasks'][i]} | " + " | ".join(cells) + " |")
    lines += ["", "Stages of the faulted run (each resumes the previous one):", "",
              "| # | fault | point | exit (expected) | wall s |", "|---|---|---|---|---|"]  # fmt: skip
    for s_ in r["stages"]:
        lines.append(
            f"| {s_['stage']} | {s_['fault']} | {s_['point'] or ''} | {s_['rc']} ({s_['expected_rc']}) | {s_['wall_s']} |"
        )
    lines += [
        "",
        f"Wall time: uninterrupted {r['uninterrupted_wall_s']:.0f} s, faulted (all stages) "
        f"{r['faulted_wall_s']:.0f} s. Pushed files checked for local paths / user name / token: "
        f"{len(r['pushed_files'])}, findings: {r['pushed_leaks'] or 'none'}. Checkpoints only in the faulted run: "
        f"{r['checkpoints_only_faulted'] or 'none'} (the SIGTERM's step-exact one).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--work", type=Path, default=WORK, help="where both runs, their logs and progress.json are written"
    )
    p.add_argument(
        "--data",
        type=Path,
        default=DATA,
        help="the fetch_goals push dataset, 50 demos per task (lerobot-anchors-generate --suite=fetch_goals "
        "--tasks=[push_left,push_right,push_far] --episodes_per_task=50 --root=<this>)",
    )
    p.add_argument("--repo_id", default=REPO_ID, help="the dataset's repo id (as generated)")
    p.add_argument("--steps", type=int, default=600, help="steps per task")
    p.add_argument("--save_freq", type=int, default=250, help="a mid-task checkpoint every this many steps")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per (task, entry)")
    p.add_argument("--budget", type=float, default=0.01, help="buffer budget (fraction of the past data)")
    p.add_argument("--nice", type=int, default=5, help="niceness of every training process")
    p.add_argument("--json", type=Path, default=None, help="write the result here (also printed)")
    a = p.parse_args()
    if not (a.data / "meta" / "info.json").is_file():
        p.error(
            f"--data={a.data} holds no LeRobot dataset (no meta/info.json); generate it with "
            f"`lerobot-anchors-generate --suite=fetch_goals --tasks=[push_left,push_right,push_far] "
            f"--episodes_per_task=50 --repo_id={a.repo_id} "
            f"--root={a.data}` or pass --data=<its folder>"
        )
    a.prefix = ["nice", "-n", str(a.nice)] if a.nice else []
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    a.work.mkdir(parents=True, exist_ok=True)
    progress = _progress(a.work)
    t0 = time.monotonic()
    ref = uninterrupted(a, a.work, progress)
    stages = faulted(a, a.work, progress)
    result = {
        "command": " ".join(
            [f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '?')}", "python", *sys.argv]
        ),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "lerobot": __import__("lerobot").__version__,
        },  # fmt: skip
        "settings": {
            "steps_per_task": a.steps,
            "save_freq": a.save_freq,
            "eval_episodes": a.episodes,
            "budget_fraction": a.budget,
            "tasks": TASKS,
            "dataset": a.repo_id,
            "sampler": "anchor",
            "args": [x.replace(str(a.data), "<data>") for x in run_args(a, Path("<out>"), push=True)],
        },  # fmt: skip
        "uninterrupted_wall_s": ref["wall_s"],
        "faulted_wall_s": round(sum(s["wall_s"] for s in stages), 1),
        "benchmark_wall_s_this_invocation": round(time.monotonic() - t0, 1),
        "stages": stages,
        "pushed_files": progress.get("pushed_files", []),
        "pushed_leaks": progress.get("pushed_leaks", []),
        **compare(a.work),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(text + "\n")
        a.json.with_suffix(".md").write_text(render_md(result))


if __name__ == "__main__":
    main()
