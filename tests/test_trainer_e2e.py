"""End to end: a real DiffusionPolicy, a real LeRobotDataset from the fetch_goals experts, the real MuJoCo
env, launched as users launch it. Tiny sizes: this checks wiring and bookkeeping, not learning."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_POLICY, make_lowdim_dataset

from lerobot_anchors.eval.metrics import all_metrics
from lerobot_anchors.samplers import BufferManifest

pytestmark = pytest.mark.slow  # real policies, envs and subprocesses: minutes on a CPU

BIN = Path(sys.executable).parent
ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    "HF_HUB_OFFLINE": "1",
    "WANDB_MODE": "disabled",
    "MUJOCO_GL": "egl",
}
SHORT = ["push_left", "push_right", "push_far"]
TASKS = ["push the block to the left", "push the block to the right", "push the block away from the robot"]


def continual_args(dataset, out: Path, sampler="anchor", n_tasks=3, steps=6, extra=()):
    repo_id, root = dataset
    tasks = ",".join(TASKS[:n_tasks])
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        "--env.type=fetch_goals",
        f"--env.task={','.join(SHORT)}",
        f"--continual.sampler={sampler}",
        f"--continual.tasks=[{tasks}]",
        f"--continual.steps_per_task={steps}",
        "--continual.eval.n_episodes=2",
        "--continual.eval.batch_size=2",
        "--continual.buffer.budget=0.3",
        "--continual.miner.k=3",
        "--batch_size=8",
        "--log_freq=0",
        "--seed=7",
        f"--output_dir={out}",
        *extra,
    ]


def run(cmd, timeout=600, env=ENV):
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)


def read(path: Path):
    return json.loads(path.read_text())


def task_dirs(out: Path) -> list[Path]:
    return sorted((out / "continual" / "tasks").iterdir())


def test_lerobot_train_continual_anchor_end_to_end(fetch_dataset, tmp_path):
    out = tmp_path / "run"
    res = run([str(BIN / "lerobot-train"), *continual_args(fetch_dataset, out)])
    assert res.returncode == 0, res.stderr[-4000:]
    cdir = out / "continual"
    cfg = read(cdir / "config.json")
    assert cfg["continual"]["sampler"] == "anchor"

    sm = read(cdir / "success_matrix.json")
    assert sm["tasks"] == TASKS
    c = np.array([[np.nan if v is None else v for v in row] for row in sm["matrix"]], dtype=float)
    assert c.shape == (3, 3)
    for j in range(3):  # after task j every seen task i <= j was evaluated, the rest not
        assert not np.isnan(c[: j + 1, j]).any() and np.isnan(c[j + 1 :, j]).all()
    assert ((c[~np.isnan(c)] >= 0) & (c[~np.isnan(c)] <= 1)).all()
    loss = np.array(
        [[np.nan if v is None else v for v in row] for row in read(cdir / "loss_matrix.json")["matrix"]]
    )
    assert loss.shape == (3, 3) and np.isfinite(np.diag(loss)).all()

    metrics = read(cdir / "metrics.json")
    recomputed = all_metrics(c, TASKS)
    assert metrics["complete"] is True
    for key in ("fwt", "nbt", "auc"):
        assert metrics[key] == pytest.approx(recomputed[key])

    dirs = task_dirs(out)
    assert len(dirs) == 3
    past_sizes = [0]
    for n, d in enumerate(dirs):
        m = BufferManifest.load(d / "buffer_manifest.json")
        assert (d / "eval.json").exists()
        if n == 0:
            assert len(m) == 0
            continue
        assert len(m) > 0 and len(set(m.indices.tolist())) == len(m)
        assert set(m.task_ids.tolist()) <= set(range(n))  # no current-task frames
        assert "anchor" in set(m.reasons.tolist())
        report = read(d / "mining_report.json")
        assert report["n_new"] > 0 and report["top_anchors"]
        assert {"mu", "sigma", "threshold"} <= set(report["thresholds"])
        assert all(a["task"] in TASKS[:n] for a in report["top_anchors"])
        assert (d / "latent_pca.png").stat().st_size > 0
        past_sizes.append(report["n_old"])
    assert past_sizes[2] > past_sizes[1]  # the past grows with the tasks
    for png in ("success_matrix.png", "task_curves.png", "delta_histogram.png"):
        assert (cdir / "plots" / png).stat().st_size > 0

    # every task's checkpoint has a stable name, and is a normal LeRobot checkpoint that lerobot-eval loads
    named = sorted(p.name for p in (out / "checkpoints").glob("task_*"))
    assert named == ["task_00_push_the_block_to_the_left", "task_01_push_the_block_to_the_right",
                     "task_02_push_the_block_away_from_the_robot"]
    assert (out / "checkpoints" / named[1]).resolve() == (out / "checkpoints" / "000012").resolve()
    last = out / "checkpoints" / named[-1] / "pretrained_model"
    ev = run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={last}",
            "--env.type=fetch_goals",
            f"--env.task={','.join(SHORT)}",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={tmp_path / 'eval'}",
            "--policy.device=cpu",
        ]
    )
    assert ev.returncode == 0, ev.stderr[-3000:]


# Kill-and-resume at every fault point (before the first checkpoint, mid-task with save_freq, mining, buffer
# push, SIGTERM, evaluation) is tests/test_reliability.py::test_kill_at_every_point_then_resume_equals_the_
# uninterrupted_run: one faulted run resumed point by point against one uninterrupted run.


def test_two_process_ddp_run_has_rank_identical_manifests(fetch_dataset, tmp_path):
    out = tmp_path / "ddp"
    torchrun = BIN / "torchrun"
    cmd = [
        str(torchrun),
        "--standalone",
        "--nproc_per_node=2",
        str(BIN / "lerobot-continual-train"),
        *continual_args(fetch_dataset, out, n_tasks=2, steps=4),
    ]
    res = run(cmd, timeout=900)
    assert res.returncode == 0, res.stderr[-5000:]
    for d in task_dirs(out):
        digests = [read(p) for p in sorted((d / "ranks").glob("rank*.json"))]
        assert [x["rank"] for x in digests] == [0, 1]
        assert digests[0]["sha256"] == digests[1]["sha256"] and digests[0]["n"] == digests[1]["n"]
    assert read(out / "continual" / "metrics.json")["complete"] is True


def test_fixed_er_keeps_earlier_episodes_across_boundaries(fetch_dataset, tmp_path):
    out = tmp_path / "fixed"
    res = run(
        [
            str(BIN / "lerobot-continual-train"),
            *continual_args(
                fetch_dataset,
                out,
                sampler="fixed",
                steps=2,
                extra=[
                    "--continual.eval.enable=false",
                    "--continual.buffer.unit=frames",
                    "--continual.buffer.budget=20",
                ],
            ),
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    m1, m2 = (BufferManifest.load(d / "buffer_manifest.json") for d in task_dirs(out)[1:])
    assert set(m1.task_ids.tolist()) == {0} and set(m2.task_ids.tolist()) == {0, 1}
    assert set(m1.indices.tolist()) <= set(m2.indices.tolist())  # never resampled
    assert set(m1.reasons.tolist()) == {"episode"}


def test_task_sequence_from_several_datasets(tmp_path):
    """One task per local dataset (same features); a mismatching dataset is refused up front."""
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite("fetch_goals", tasks=SHORT)
    roots = {}
    for task in SHORT[:2]:
        roots[task] = tmp_path / task
        generate_dataset(
            suite,
            [task],
            episodes_per_task=3,
            repo_id=f"local/{task}",
            root=roots[task],
            seed=0,
            progress=False,
        )
    out = tmp_path / "multi"
    res = run(
        [
            str(BIN / "lerobot-continual-train"),
            f"--dataset.repo_id=local/{SHORT[0]}",
            f"--dataset.root={roots[SHORT[0]]}",
            f"--continual.datasets=[local/{SHORT[1]}@{roots[SHORT[1]]}]",
            *TINY_POLICY,
            "--env.type=fetch_goals",
            f"--env.task={','.join(SHORT)}",
            "--continual.sampler=anchor",
            "--continual.steps_per_task=2",
            "--continual.eval.n_episodes=1",
            "--continual.eval.batch_size=1",
            "--continual.buffer.budget=0.3",
            "--continual.miner.k=3",
            "--batch_size=8",
            "--log_freq=0",
            f"--output_dir={out}",
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert read(out / "continual" / "success_matrix.json")["tasks"] == TASKS[:2]  # all tasks, dataset order
    m = BufferManifest.load(task_dirs(out)[1] / "buffer_manifest.json")
    n_first = sum(1 for _ in (roots[SHORT[0]] / "data").rglob("*.parquet"))
    assert n_first >= 1 and len(m) > 0 and set(m.task_ids.tolist()) == {0}

    other = tmp_path / "other"  # a dataset with other features (and fps): refused before any training
    make_lowdim_dataset(other, repo_id="local/other")
    bad = run(
        [
            str(BIN / "lerobot-continual-train"),
            f"--dataset.repo_id=local/{SHORT[0]}",
            f"--dataset.root={roots[SHORT[0]]}",
            f"--continual.datasets=[local/other@{other}]",
            *TINY_POLICY,
            "--continual.sampler=random",
            "--continual.eval.enable=false",
            f"--output_dir={tmp_path / 'bad'}",
        ]
    )
    assert bad.returncode == 2
    assert "local/other" in bad.stderr and "--continual.datasets" in bad.stderr and "fps" in bad.stderr
