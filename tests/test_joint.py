"""``--continual.sampler=joint``: one policy on every task's data, the same total steps, evaluated on every
task, a one-row success matrix and metrics that say it is the joint reference; killed mid-run it resumes.

The kill is a real one (``os._exit`` from the fault hook) of a forked child of this process
(``support.run_forked``: integration tier, no interpreter start); the resume runs in-process.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import TINY_POLICY, cli_env, run_forked, run_main

from lerobot_anchors.samplers.registry import get_strategy, strategy_names
from lerobot_anchors.train.state import CRASH_ENV

SHORT = ["push_left", "push_right", "push_far"]  # the env must know every task of the dataset (its conditioning)
TASKS = ["push the block to the left", "push the block to the right"]


def test_joint_is_a_registered_strategy_without_a_buffer():
    assert "joint" in strategy_names()
    cls = get_strategy("joint")
    assert cls.trains_jointly and not cls.replays and not cls.needs_mining
    assert not get_strategy("random").trains_jointly


def joint_args(dataset, out: Path, *extra: str) -> list[str]:
    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        "--env.type=fetch_goals",
        f"--env.task={','.join(SHORT)}",
        "--continual.sampler=joint",
        f"--continual.tasks=[{','.join(TASKS)}]",
        "--continual.steps_per_task=3",
        "--continual.save_freq=2",
        "--continual.eval.n_episodes=1",
        "--continual.eval.batch_size=1",
        "--batch_size=8",
        "--log_freq=0",
        "--seed=3",
        f"--output_dir={out}",
        *extra,
    ]


def _read(path: Path):
    return json.loads(path.read_text())


@pytest.mark.integration
def test_joint_run_writes_one_row_and_resumes_after_a_kill(fetch_dataset, tmp_path):
    import lerobot_anchors.train.loop  # noqa: F401 - imported before the fork: the child and the resume share it

    out = tmp_path / "joint"
    args = joint_args(fetch_dataset, out)
    # killed after global step 4 of 6 (its checkpoint written) ...
    r1 = run_forked("lerobot-continual-train", *args, env=cli_env(**{CRASH_ENV: "step:4"}))
    assert r1.returncode == 17, r1.stderr[-3000:]
    assert _read(out / "continual" / "state.json")["trained"] == [False, False]
    # ... and resumed to the end.
    r2 = run_main("lerobot-continual-train", *args, "--resume=true", env=cli_env(**{CRASH_ENV: None}))
    assert r2.returncode == 0, r2.stderr[-4000:]
    assert "Resumed weights" in r2.stderr
    cdir = out / "continual"
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir() if p.name.isdigit())
    assert ckpts == ["000002", "000004", "000006"]  # one schedule of steps_per_task x tasks = 6 steps
    assert (out / "checkpoints" / "task_00_joint_all_tasks").resolve().name == "000006"
    assert _read(out / "checkpoints" / "last" / "training_state" / "continual_state.json")["step_in_task"] == 6

    sm = _read(cdir / "success_matrix.json")
    assert sm["tasks"] == TASKS and sm["rows"] == ["joint (final)"] and sm["joint_reference"] is True
    row = np.array(sm["matrix"], dtype=float)
    assert row.shape == (1, 2) and np.isfinite(row).all() and ((row >= 0) & (row <= 1)).all()
    metrics = _read(cdir / "metrics.json")
    assert metrics["joint_reference"] is True and metrics["complete"] is True and metrics["total_steps"] == 6
    assert metrics["success_per_task"] == pytest.approx(row[0].tolist())
    assert metrics["average_success"] == pytest.approx(row.mean())
    assert {"nbt", "fwt", "auc"} <= set(metrics["not_defined"]["metrics"])
    assert not {"nbt", "fwt", "auc", "delta_pairs"} & set(metrics)  # not faked, not even as null
    assert len(metrics["heldout_loss_per_task"]) == 2
    ev = _read(cdir / "tasks" / "00_joint_all_tasks" / "eval.json")
    assert set(ev["success"]) == set(TASKS)  # every task evaluated with the one final policy
    state = _read(cdir / "state.json")
    assert state["trained"] == [True, True] and state["evaluated"] == [True, True]
