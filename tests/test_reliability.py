"""Nothing wrong goes through silently (trainer side): resume checks its config, a lost ``last`` link is
recovered (never fresh weights once a task is trained), NaN data and NaN losses stop with their place,
every boundary's budget is checked before training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import TINY_POLICY, TINY_TASKS, make_lowdim_dataset

from lerobot_anchors.errors import ContinualConfigError, DataError, NonFiniteError, RunStateError
from lerobot_anchors.train.state import (
    CKPT_STATE_FILE,
    RunState,
    check_resume_config,
    config_differences,
    recover_last_checkpoint,
    relink_last,
)


def parse(args):
    from test_registry import parse as _parse

    return _parse(args)


def args_for(dataset, out: Path, *extra: str) -> list[str]:
    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        f"--continual.tasks=[{TINY_TASKS[0]},{TINY_TASKS[1]}]",
        "--continual.eval.enable=false",
        "--continual.sampler=random",
        "--continual.steps_per_task=4",
        f"--output_dir={out}",
        *extra,
    ]


# ---- resume compares the config -------------------------------------------------------------------


def test_config_differences_ignore_safe_fields_and_list_the_rest():
    saved = {"seed": 1, "log_freq": 10, "continual": {"sampler": "anchor", "steps_per_task": 20, "eval": {"batch_size": 4}}}
    new = {"seed": 1, "log_freq": 99, "continual": {"sampler": "random", "steps_per_task": 5, "eval": {"batch_size": 8}}}
    diffs = config_differences(saved, new)
    assert [d[0] for d in diffs] == ["continual.sampler", "continual.steps_per_task"]
    assert diffs[0][1:] == ("anchor", "random")


def _write_run(out: Path, cfg) -> None:
    from lerobot_anchors.utils import atomic_write_json

    (out / "continual").mkdir(parents=True)
    atomic_write_json(out / "continual" / "config.json", cfg.to_dict())
    RunState.fresh(["a", "b"]).save(out / "continual" / "state.json")


def test_resume_with_a_changed_result_field_is_refused_and_a_safe_one_allowed(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    _write_run(out, parse(args_for(tiny_dataset, out, "--continual.buffer.budget=0.1")))
    changed = parse(
        args_for(tiny_dataset, out, "--continual.buffer.budget=0.2", "--continual.steps_per_task=5", "--resume=true")
    )
    with pytest.raises(ContinualConfigError) as err:
        check_resume_config(out, changed.to_dict())
    msg = str(err.value)
    assert "continual.buffer.budget: 0.1 -> 0.2" in msg and "continual.steps_per_task: 4 -> 5" in msg
    safe = parse(args_for(tiny_dataset, out, "--continual.buffer.budget=0.1", "--log_freq=3", "--resume=true"))
    check_resume_config(out, safe.to_dict())  # logging is safe to change


def test_resume_of_a_directory_without_a_run_is_an_error(tiny_dataset, tmp_path):
    from lerobot_anchors.train.entry import prepare_config

    cfg = parse(args_for(tiny_dataset, tmp_path / "nothing_here", "--resume=true"))
    with pytest.raises(ContinualConfigError, match="holds no continual run to resume"):
        prepare_config(cfg)


# ---- checkpoints/last ------------------------------------------------------------------------------


def _fake_checkpoint(out: Path, step: int, task: int, complete: bool = True) -> Path:
    ckpt = out / "checkpoints" / f"{step:06d}"
    (ckpt / "pretrained_model").mkdir(parents=True)
    (ckpt / "training_state").mkdir(parents=True)
    (ckpt / "pretrained_model" / "model.safetensors").write_bytes(b"x")
    if complete:
        state = {"task_index": task, "step_in_task": 4, "replay_counts": []}
        (ckpt / "training_state" / CKPT_STATE_FILE).write_text(json.dumps(state))
    return ckpt


def test_missing_or_broken_last_falls_back_to_the_newest_complete_checkpoint(tmp_path):
    out = tmp_path / "run"
    _fake_checkpoint(out, 4, 0)
    good = _fake_checkpoint(out, 8, 1)
    _fake_checkpoint(out, 10, 2, complete=False)  # killed mid-write
    assert recover_last_checkpoint(out) == good
    assert (out / "checkpoints" / "last").resolve() == good.resolve()
    relink_last(out / "checkpoints" / "000010")  # a `last` pointing at the incomplete one
    assert recover_last_checkpoint(out) == good


def test_a_trained_run_without_any_checkpoint_stops_instead_of_retraining(tmp_path):
    out = tmp_path / "run"
    (out / "continual").mkdir(parents=True)
    state = RunState.fresh(["a", "b"])
    state.trained[0] = True
    state.save(out / "continual" / "state.json")
    with pytest.raises(RunStateError, match="no complete checkpoint"):
        recover_last_checkpoint(out)


def test_corrupted_state_is_a_one_line_error_naming_the_file(tmp_path):
    path = tmp_path / "state.json"
    path.write_text('{"tasks": ["a"], "trained": [tr')
    with pytest.raises(RunStateError, match=str(path)):
        RunState.load(path)


# ---- finite data and finite training ---------------------------------------------------------------


def test_nan_in_a_feature_is_refused_with_its_episode_and_frame(tmp_path):
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.data.finite import check_finite

    root = tmp_path / "nan"
    make_lowdim_dataset(root, repo_id="local/nan", episodes_per_task=1, length=10, nan_at=(2, 7))
    ds = LeRobotDataset("local/nan", root=root)
    with pytest.raises(DataError, match="'observation.state' holds NaN at episode 2, frame 7"):
        check_finite(ds, "local/nan")


def test_a_non_finite_loss_stops_the_step_with_its_place():
    from lerobot.utils.logging_utils import AverageMeter

    from lerobot_anchors.train.steps import check_finite_step

    class Tracker:
        loss = AverageMeter("loss")
        grad_norm = AverageMeter("grdn")

    t = Tracker()
    t.loss.update(0.5)
    t.grad_norm.update(1.0)
    check_finite_step(t, 1, 3, 7, [1, 2])
    t.loss.update(float("nan"))
    with pytest.raises(NonFiniteError, match="task 1, step 3 \\(batch 7\\)"):
        check_finite_step(t, 1, 3, 7, [1, 2])


# ---- everything checked before training -------------------------------------------------------------


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--continual.buffer.unit=frames", "--continual.buffer.budget=100000"], "boundary before task 1"),
        (["--continual.sampler=none", "--continual.buffer.source=/nonexistent"], "has no effect with --continual.sampler=none"),
        (["--continual.buffer.budget=0"], "replays nothing"),
        (["--continual.heldout_episodes=4"], "would leave no training episode"),
        (["--continual.order_seed=-1"], "order_seed=-1"),
    ],
)
def test_run_level_problems_are_refused_before_any_weight(tiny_dataset, tmp_path, extra, needle):
    from lerobot_anchors.train.context import build_context
    from lerobot_anchors.train.entry import prepare_config

    cfg = parse([*args_for(tiny_dataset, tmp_path / "run"), *extra])  # later flags override earlier ones
    with pytest.raises(ContinualConfigError) as err:
        prepare_config(cfg)
        build_context(cfg)
    assert needle in str(err.value)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_mining_memory_limit_is_checked_before_training(tiny_dataset, tmp_path):
    from lerobot_anchors.anchors.memory import MiningMemoryError
    from lerobot_anchors.train.context import build_context
    from lerobot_anchors.train.entry import exit_code_and_message, prepare_config

    cfg = parse(
        [*args_for(tiny_dataset, tmp_path / "run"), "--continual.sampler=anchor", "--continual.miner.memory_limit_gb=1e-6"]
    )
    prepare_config(cfg)
    with pytest.raises(MiningMemoryError) as err:
        build_context(cfg)
    code, message = exit_code_and_message(err.value)
    assert code == 2 and "--continual.miner.memory_limit_gb" in message
    assert not (tmp_path / "run" / "checkpoints").exists()
