"""The trainer on real parts: a real DiffusionPolicy, a real LeRobotDataset from the fetch_goals experts, the
real MuJoCo env. Tiny sizes: this checks wiring and bookkeeping, not learning.

* integration (in-process, ``support.continual_run``): the three-task AnchorER run through ``lerobot-train
  --continual.*`` (shared with tests/test_buffer_reuse.py: trained once per session) and every artifact it
  writes; its checkpoints loaded by ``lerobot-eval``; FixedER across boundaries; a task sequence from
  several datasets.
* e2e (real processes): the two-process DDP run under ``torchrun``. The one ``lerobot-train --continual.*``
  process of the suite is tests/test_registry.py's third-party strategy run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from support import (
    FETCH_SHORT,
    FETCH_TASKS,
    TINY_POLICY,
    cli_env,
    continual_run,
    fetch_anchor_run,
    fetch_run_flags,
    generated_dataset,
    lowdim_dataset,
    read_json,
    run_main,
    task_dirs,
)

from lerobot_anchors.eval.metrics import all_metrics
from lerobot_anchors.samplers import BufferManifest

SHORT, TASKS = FETCH_SHORT, FETCH_TASKS


@pytest.fixture
def anchor_run(fetch_dataset, session_cache) -> Path:
    """The three-task AnchorER run with evaluation, through ``lerobot-train`` in-process (read only)."""
    return fetch_anchor_run(session_cache, fetch_dataset)


def _matrix(path: Path) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in read_json(path)["matrix"]], dtype=float)


@pytest.mark.integration
def test_lerobot_train_continual_anchor_run_writes_every_artifact(anchor_run):
    out = anchor_run
    cdir = out / "continual"
    cfg = read_json(cdir / "config.json")
    assert cfg["continual"]["sampler"] == "anchor"

    sm = read_json(cdir / "success_matrix.json")
    assert sm["tasks"] == TASKS
    c = _matrix(cdir / "success_matrix.json")
    assert c.shape == (3, 3)
    for j in range(3):  # after task j every seen task i <= j was evaluated, the rest not
        assert not np.isnan(c[: j + 1, j]).any() and np.isnan(c[j + 1 :, j]).all()
    assert ((c[~np.isnan(c)] >= 0) & (c[~np.isnan(c)] <= 1)).all()
    loss = _matrix(cdir / "loss_matrix.json")
    assert loss.shape == (3, 3) and np.isfinite(np.diag(loss)).all()

    metrics = read_json(cdir / "metrics.json")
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
        report = read_json(d / "mining_report.json")
        assert report["n_new"] > 0 and report["top_anchors"]
        assert {"mu", "sigma", "threshold"} <= set(report["thresholds"])
        assert all(a["task"] in TASKS[:n] for a in report["top_anchors"])
        assert (d / "latent_pca.png").stat().st_size > 0
        past_sizes.append(report["n_old"])
    assert past_sizes[2] > past_sizes[1]  # the past grows with the tasks
    for png in ("success_matrix.png", "task_curves.png", "delta_histogram.png"):
        assert (cdir / "plots" / png).stat().st_size > 0

    # every task's checkpoint has a stable name (the next test loads it with lerobot-eval)
    named = sorted(p.name for p in (out / "checkpoints").glob("task_*"))
    assert named == ["task_00_push_the_block_to_the_left", "task_01_push_the_block_to_the_right",
                     "task_02_push_the_block_away_from_the_robot"]
    assert (out / "checkpoints" / named[1]).resolve() == (out / "checkpoints" / "000012").resolve()


@pytest.mark.integration
def test_a_task_checkpoint_is_a_normal_lerobot_checkpoint_that_lerobot_eval_loads(anchor_run, tmp_path):
    (last,) = (anchor_run / "checkpoints").glob("task_02_*")
    ev = run_main(
        "lerobot-eval",
        f"--policy.path={last / 'pretrained_model'}",
        "--env.type=fetch_goals",
        f"--env.task={','.join(SHORT)}",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        f"--output_dir={tmp_path / 'eval'}",
        "--policy.device=cpu",
    )
    assert ev.returncode == 0, ev.stderr[-3000:]


# Kill-and-resume at every fault point (before the first checkpoint, mid-task with save_freq, mining, buffer
# push, SIGTERM, evaluation) is tests/test_reliability.py::test_kill_at_every_point_then_resume_equals_the_
# uninterrupted_run: one faulted run resumed point by point against one uninterrupted run.


@pytest.mark.e2e
def test_two_process_ddp_run_has_rank_identical_manifests(fetch_dataset, tmp_path):
    import subprocess

    out = tmp_path / "ddp"
    bin_dir = Path(sys.executable).parent
    cmd = [
        str(bin_dir / "torchrun"),
        "--standalone",
        "--nproc_per_node=2",
        str(bin_dir / "lerobot-continual-train"),
        *fetch_run_flags(fetch_dataset, n_tasks=2, steps=4),
        f"--output_dir={out}",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(), timeout=900)
    assert res.returncode == 0, res.stderr[-5000:]
    for d in task_dirs(out):
        digests = [read_json(p) for p in sorted((d / "ranks").glob("rank*.json"))]
        assert [x["rank"] for x in digests] == [0, 1]
        assert digests[0]["sha256"] == digests[1]["sha256"] and digests[0]["n"] == digests[1]["n"]
    assert read_json(out / "continual" / "metrics.json")["complete"] is True


@pytest.mark.integration
def test_fixed_er_keeps_earlier_episodes_across_boundaries(fetch_dataset, session_cache):
    out, _ = continual_run(
        session_cache,
        fetch_run_flags(
            fetch_dataset,
            sampler="fixed",
            steps=2,
            extra=["--continual.eval.enable=false", "--continual.buffer.unit=frames", "--continual.buffer.budget=20"],
        ),
    )
    m1, m2 = (BufferManifest.load(d / "buffer_manifest.json") for d in task_dirs(out)[1:])
    assert set(m1.task_ids.tolist()) == {0} and set(m2.task_ids.tolist()) == {0, 1}
    assert set(m1.indices.tolist()) <= set(m2.indices.tolist())  # never resampled
    assert set(m1.reasons.tolist()) == {"episode"}


@pytest.mark.integration
def test_task_sequence_from_several_datasets(session_cache, tmp_path):
    """One task per local dataset (same features); a mismatching dataset is refused up front."""
    roots = {
        task: generated_dataset(session_cache, "fetch_goals", [task], vocabulary=SHORT, episodes_per_task=3,
                                repo_id=f"local/{task}")[0]
        for task in SHORT[:2]
    }  # fmt: skip
    out, _ = continual_run(
        session_cache,
        [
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
        ],
    )
    assert read_json(out / "continual" / "success_matrix.json")["tasks"] == TASKS[:2]  # all tasks, dataset order
    m = BufferManifest.load(task_dirs(out)[1] / "buffer_manifest.json")
    n_first = sum(1 for _ in (roots[SHORT[0]] / "data").rglob("*.parquet"))
    assert n_first >= 1 and len(m) > 0 and set(m.task_ids.tolist()) == {0}

    _, other = lowdim_dataset(session_cache, "local/other")  # other features (and fps): refused before training
    bad = run_main(
        "lerobot-continual-train",
        f"--dataset.repo_id=local/{SHORT[0]}",
        f"--dataset.root={roots[SHORT[0]]}",
        f"--continual.datasets=[local/other@{other}]",
        *TINY_POLICY,
        "--continual.sampler=random",
        "--continual.eval.enable=false",
        f"--output_dir={tmp_path / 'bad'}",
    )
    assert bad.returncode == 2
    assert "local/other" in bad.stderr and "--continual.datasets" in bad.stderr and "fps" in bad.stderr
