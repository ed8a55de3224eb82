"""A user's mistakes in ``lerobot-continual-train``, ``lerobot-anchors-generate`` and
``lerobot-anchors-buffer``: refused cleanly, before any work.

Every case asserts the exit code (2: usage / config, 1: the work failed), one ``<prog>: ...`` line that
names the flag or file and the allowed values or the fix, no traceback, that nothing was written, and that
no training step began: the module's autouse harness sets ``LEROBOT_ANCHORS_CRASH_AT=step:1`` (the fault
hook at the end of a run's first training step) and turns that hook's ``os._exit`` into a recorded failure
in-process, and into exit code 17 in a subprocess, so a bad input that would train fails its test
visibly (``test_the_harness_catches_a_run_that_trains`` shows it does). The cases call the wrapped
``main`` in-process (fast: ``generate``/``buffer`` cases are unit tests, ``lerobot-continual-train`` cases
integration, through ``support.run_main``); one real process per console script (e2e) checks the
installed script's exit code.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest
from support import (
    TINY_POLICY,
    TINY_TASKS,
    assert_clean_error,
    cli_env,
    draccus_help_cached,
    logging_disabled,
    lowdim_dataset,
    run_cli,
    run_main,
    tree_listing,
)

from lerobot_anchors.cli import buffer as buffer_cli
from lerobot_anchors.cli import generate as generate_cli
from lerobot_anchors.cli.errors import (
    EXIT_FAILURE,
    EXIT_USAGE,
    CLIUsageError,
    check_output_dir,
    cli_main,
    describe,
    redact,
)
from lerobot_anchors.train.state import CRASH_ENV

UNWRITABLE = "/sys/lerobot_anchors_test/out"  # /sys refuses new entries, even for root
FIRST_STEP = "step:1"  # the fault hook at the end of a run's first training step (train/steps.py)
CRASH_RC = 17  # what that hook exits with in a subprocess


class TrainingStepBegan(BaseException):
    """Raised in-process by the harness where a run's first training step ends (never caught as an error)."""


@pytest.fixture(autouse=True)
def kill_if_training_starts(monkeypatch):
    """Every test of this module: a run that reaches its first training step is stopped and the test fails.

    Subprocesses inherit ``LEROBOT_ANCHORS_CRASH_AT=step:1`` and exit 17 there; in-process, the hook's
    ``os._exit`` is replaced by one that records the step and raises :class:`TrainingStepBegan`.
    """
    began: list[int] = []
    real_exit, pid = os._exit, os.getpid()

    def _exit(code: int) -> None:
        if os.getpid() != pid or os.environ.get(CRASH_ENV) != FIRST_STEP:  # e.g. a forked worker ending
            real_exit(code)
        began.append(code)
        raise TrainingStepBegan(f"{CRASH_ENV}={FIRST_STEP}: the run's first training step began")

    monkeypatch.setenv(CRASH_ENV, FIRST_STEP)
    monkeypatch.setattr(os, "_exit", _exit)
    yield began
    if began:
        pytest.fail("a bad input was not refused: the run's first training step began")


@pytest.fixture()
def workdir(tmp_path, monkeypatch):
    """A fresh cwd holding a file, an existing folder and a corrupt JSON file, for the bad inputs."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file.txt").write_text("not a folder")
    (tmp_path / "existing").mkdir()
    (tmp_path / "broken.json").write_text('{"indices": [1, 2')
    return tmp_path


@pytest.fixture(scope="module", autouse=True)
def _fast_parses():
    """draccus re-reads every config class's source per parse; memoised here (support.draccus_help_cached)."""
    with draccus_help_cached():
        yield


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, session_cache):
    """A continual run dir with a valid manifest at task 1 and a train config naming a real (small) dataset."""
    from lerobot_anchors.samplers.budget import Budget
    from lerobot_anchors.samplers.manifest import BufferManifest

    repo_id, root = lowdim_dataset(session_cache, "local/tiny_bad", episodes_per_task=1, length=20)
    run = tmp_path_factory.mktemp("bad_run")
    (run / "continual/tasks/00_reach_the_left_target").mkdir(parents=True)
    task1 = run / "continual/tasks/01_reach_the_right_target"
    BufferManifest(
        indices=[3, 40],
        reasons=["anchor", "random"],
        scores=[0.5, np.nan],
        episode_ids=[0, 1],
        task_ids=[0, 0],
        sampler="anchor",
        seed=0,
        task_index=1,
        budget=Budget(2, "frames"),
    ).save(task1 / "buffer_manifest.json")
    pretrained = run / "checkpoints/000010/pretrained_model"
    pretrained.mkdir(parents=True)
    train_cfg = {"dataset": {"repo_id": repo_id, "root": str(root)}, "continual": {"sampler": "anchor"}}
    (pretrained / "train_config.json").write_text(json.dumps(train_cfg))
    return run


def _generate(workdir: Path, *args: str) -> list[str]:
    return ["--tasks=[push_left]", "--episodes_per_task=1", f"--root={workdir / 'out'}", *args]


# (argv builder, exit code, needles in the error line). ``W`` is the work dir, ``R`` the run dir.
GENERATE_CASES = {
    "unknown_suite": (
        lambda W, R: _generate(W, "--suite=fetch_goal"),
        2,
        ["--suite", "allowed: fetch_goals"],
    ),
    "unknown_task": (lambda W, R: _generate(W, "--tasks=[push_up]"), 2, ["--tasks", "allowed:", "push_left"]),
    "unknown_conditioning": (
        lambda W, R: _generate(W, "--conditioning=words"),
        2,
        ["--conditioning", "allowed: onehot"],
    ),
    "zero_episodes": (lambda W, R: _generate(W, "--episodes_per_task=0"), 2, ["--episodes_per_task", ">= 1"]),
    "episodes_not_int": (
        lambda W, R: _generate(W, "--episodes_per_task=abc"),
        2,
        ["--episodes_per_task", "int"],
    ),
    "nan_attempts": (
        lambda W, R: _generate(W, "--max_attempts_factor=nan"),
        2,
        ["--max_attempts_factor", "finite"],
    ),
    "hold_steps_negative": (lambda W, R: _generate(W, "--hold_steps=-5"), 2, ["--hold_steps", ">= 0"]),
    "repo_id_no_namespace": (lambda W, R: _generate(W, "--repo_id=fetch"), 2, ["--repo_id", "<user>/<name>"]),
    "root_exists": (
        lambda W, R: [*_generate(W), f"--root={W / 'existing'}"],
        2,
        ["--root", "already exists"],
    ),
    "root_under_file": (
        lambda W, R: [*_generate(W), f"--root={W / 'a_file.txt' / 'ds'}"],
        2,
        ["--root", "is a file"],
    ),
    "root_unwritable": (lambda W, R: [*_generate(W), f"--root={UNWRITABLE}"], 2, ["--root", "not writable"]),
    "reserved_suite_option": (
        lambda W, R: _generate(W, '--suite_options={"tasks": ["push_left"]}'),
        2,
        ["--suite_options", "--tasks"],
    ),
    "unknown_suite_option": (
        lambda W, R: _generate(W, '--suite_options={"bogus_option": 1}'),
        2,
        ["--suite_options", "bogus_option"],
    ),
    "unknown_flag": (
        lambda W, R: _generate(W, "--episodes=3"),
        2,
        ["unrecognized arguments: --episodes=3", "--help"],
    ),
    "missing_config_file": (
        lambda W, R: _generate(W, f"--config_path={W / 'nope.yaml'}"),
        2,
        ["--config_path", "nope.yaml"],
    ),
}

BUFFER_CASES = {
    "unknown_action": (lambda W, R: ["--action=exprt"], 2, ["--action", "export|push|inspect"]),
    "export_repo_id_no_namespace": (
        lambda W, R: [
            "--action=export",
            "--repo_id=buffer",
            f"--root={W / 'out'}",
            f"--run_dir={R}",
            "--task=1",
        ],
        2,
        ["--repo_id", "<user_or_org>/<name>"],
    ),
    "export_root_unwritable": (
        lambda W, R: [
            "--action=export",
            "--repo_id=me/b",
            f"--root={UNWRITABLE}",
            f"--run_dir={R}",
            "--task=1",
        ],
        2,
        ["--root", "not writable"],
    ),
    "export_unknown_task": (
        lambda W, R: [
            "--action=export",
            "--repo_id=me/b",
            f"--root={W / 'out'}",
            f"--run_dir={R}",
            "--task=7",
        ],
        2,
        ["--task='7'", "available", "01_reach_the_right_target"],
    ),
    "export_corrupt_manifest": (
        lambda W, R: [
            "--action=export",
            "--repo_id=me/b",
            f"--root={W / 'out'}",
            f"--manifest={W / 'broken.json'}",
        ],
        2,
        ["--manifest", "broken.json", "not a valid buffer manifest"],
    ),
    "export_dataset_root_not_a_dataset": (
        lambda W, R: [
            "--action=export",
            "--repo_id=me/b",
            f"--root={W / 'out'}",
            f"--run_dir={R}",
            "--task=1",
            "--dataset.repo_id=local/tiny",
            f"--dataset.root={W / 'existing'}",
        ],
        2,
        ["--dataset.root", "meta/info.json"],
    ),
    "export_datasets_entry_bad_repo": (
        lambda W, R: [
            "--action=export",
            "--repo_id=me/b",
            f"--root={W / 'out'}",
            f"--run_dir={R}",
            "--task=1",
            "--datasets=[tiny@/data/tiny]",
        ],
        2,
        ["--datasets", "'<user>/<name>'"],
    ),
    "export_one_sided_context": (
        lambda W, R: [
            "--action=export",
            "--repo_id=me/b",
            f"--root={W / 'out'}",
            f"--run_dir={R}",
            "--task=1",
            "--context_before=1",
        ],
        2,
        ["--context_before", "--context_after"],
    ),
    "push_plain_folder": (
        lambda W, R: ["--action=push", f"--root={W / 'existing'}"],
        2,
        ["--root", "meta/info.json"],
    ),
    "push_private_not_bool": (
        lambda W, R: ["--action=push", f"--root={W / 'existing'}", "--private=maybe"],
        2,
        ["--private", "bool"],
    ),
    "inspect_missing_folder": (
        lambda W, R: ["--action=inspect", f"--source={W / 'nope'}"],
        2,
        ["--source", "hub repo id"],
    ),
    # Runtime: the hub is offline (HF_HUB_OFFLINE=1 in the tests) and the repo is not cached.
    "inspect_offline_repo": (
        lambda W, R: ["--action=inspect", "--source=me/never_downloaded_buffer"],
        1,
        ["--source=me/never_downloaded_buffer", "offline", "local export folder"],
    ),
}


# ---- lerobot-continual-train (= lerobot-train --continual.*) ------------------------------------------


@pytest.fixture(scope="module")
def train_data(session_cache) -> dict[str, tuple[str, Path]]:
    """Two tiny real datasets: a good one and one with a NaN at episode 2, frame 7 of observation.state."""
    return {
        "ok": lowdim_dataset(session_cache, "local/bad_ok", episodes_per_task=2, length=20),
        "nan": lowdim_dataset(session_cache, "local/bad_nan", episodes_per_task=2, length=20, nan_at=(2, 7)),
    }


def _train(W: Path, D: dict, *extra: str, data: str = "ok") -> list[str]:
    """A valid tiny 2-task run (it would train: see the harness test), then the bad flags (last wins)."""
    repo_id, root = D[data]
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        f"--continual.tasks=[{TINY_TASKS[0]},{TINY_TASKS[1]}]",
        "--continual.eval.enable=false",
        "--continual.sampler=random",
        "--continual.steps_per_task=2",
        "--batch_size=4",
        "--log_freq=0",
        f"--output_dir={W / 'run'}",
        *extra,
    ]


# (argv builder, exit code, needles in the error line). ``W`` is the work dir, ``D`` the datasets.
TRAIN_CASES = {
    "unknown_sampler": (
        lambda W, D: _train(W, D, "--continual.sampler=bogus"),
        2,
        ["--continual.sampler='bogus'", "anchor"],
    ),
    "nan_share": (lambda W, D: _train(W, D, "--continual.replay_share=nan"), 2, ["replay_share", "not a number"]),
    "negative_budget": (
        lambda W, D: _train(W, D, "--continual.buffer.budget=-3"),
        2,
        ["--continual.buffer.budget=-3", ">= 0"],
    ),
    "unknown_task": (
        lambda W, D: _train(W, D, f"--continual.tasks=[{TINY_TASKS[0]},fly to the moon]"),
        2,
        ["fly to the moon", TINY_TASKS[1]],
    ),
    "other_strategys_option": (
        lambda W, D: _train(W, D, "--continual.sampler=anchor", "--continual.mir.candidates=7"),
        2,
        ["--continual.mir.candidates set"],
    ),
    "sampler_needs_an_adapter": (
        lambda W, D: [
            *[a for a in _train(W, D, "--continual.sampler=anchor") if not a.startswith("--policy.")],
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
        ],
        2,
        ["--continual.sampler=anchor", "supported policy types", "diffusion"],
    ),
    "budget_larger_than_the_past": (
        lambda W, D: _train(W, D, "--continual.buffer.unit=frames", "--continual.buffer.budget=100000"),
        2,
        ["boundary before task 1"],
    ),
    "source_without_effect": (
        lambda W, D: _train(W, D, "--continual.sampler=none", f"--continual.buffer.source={W / 'existing'}"),
        2,
        ["--continual.buffer.source", "has no effect with --continual.sampler=none"],
    ),
    "zero_budget_replay": (lambda W, D: _train(W, D, "--continual.buffer.budget=0"), 2, ["replays nothing"]),
    "all_episodes_held_out": (
        lambda W, D: _train(W, D, "--continual.heldout_episodes=2"),
        2,
        ["--continual.heldout_episodes", "would leave no training episode"],
    ),
    "negative_order_seed": (lambda W, D: _train(W, D, "--continual.order_seed=-1"), 2, ["order_seed=-1"]),
    "eval_without_env": (
        lambda W, D: _train(W, D, "--continual.eval.enable=true"),
        2,
        ["--continual.eval.enable", "--env.type"],
    ),
    "resume_of_nothing": (
        lambda W, D: [*_train(W, D, "--resume=true"), f"--output_dir={W / 'nothing_here'}"],
        2,
        ["holds no continual run to resume"],
    ),
    "nan_in_the_data": (
        lambda W, D: _train(W, D, data="nan"),
        2,
        ["local/bad_nan", "'observation.state' holds NaN at episode 2, frame 7"],
    ),
    "nan_budget": (
        lambda W, D: _train(W, D, "--continual.buffer.budget=nan"),
        2,
        ["--continual.buffer.budget", "not a number"],
    ),
    "source_missing": (
        lambda W, D: _train(W, D, f"--continual.buffer.source={W / 'no_such_export'}"),
        2,
        ["--continual.buffer.source", "no_such_export"],
    ),
    # Runtime: the hub is offline (HF_HUB_OFFLINE=1 in the tests) and the repo is not on this machine.
    "source_offline_repo": (
        lambda W, D: _train(W, D, "--continual.buffer.source=no/such_buffer"),
        1,
        ["--continual.buffer.source=no/such_buffer", "is not on this machine", "offline"],
    ),
    "source_not_an_export": (
        lambda W, D: _train(W, D, f"--continual.buffer.source={W / 'existing'}"),
        2,
        ["--continual.buffer.source", "existing"],
    ),
    "env_lacks_a_task": (
        lambda W, D: _train(W, D, "--continual.eval.enable=true", "--env.type=fetch_goals"),
        2,
        [TINY_TASKS[0]],
    ),
    "mining_memory_limit": (
        lambda W, D: _train(W, D, "--continual.sampler=anchor", "--continual.miner.memory_limit_gb=1e-6"),
        2,
        ["--continual.miner.memory_limit_gb"],
    ),
}


def train_main(argv: list[str]):
    """``lerobot-continual-train`` in-process (``support.run_main``), INFO and below muted (draccus logs
    every field it parses at DEBUG): the ``CliResult`` (exit code, stdout, stderr)."""
    with logging_disabled():
        return run_main("lerobot-continual-train", *argv)


@pytest.mark.integration
@pytest.mark.parametrize("name", sorted(TRAIN_CASES))
def test_train_cli_refuses(name, workdir, train_data):
    build, code, needles = TRAIN_CASES[name]
    before = tree_listing(workdir)
    res = train_main(build(workdir, train_data))
    assert_clean_error(res.returncode, res.stderr, code, *needles)
    assert tree_listing(workdir) == before, "a refused command wrote something"


@pytest.mark.integration
def test_the_harness_catches_a_run_that_trains(workdir, train_data, kill_if_training_starts):
    """The valid base command of the train cases does reach a training step, and the harness stops it."""
    res = train_main(_train(workdir, train_data))
    assert kill_if_training_starts == [CRASH_RC] and res.returncode != 0, res.stderr[-3000:]
    kill_if_training_starts.clear()  # expected here: do not fail the teardown


def test_total_bad_input_count():
    """The issue asks for at least 30 bad inputs across the three CLIs."""
    counts = {"train": len(TRAIN_CASES), "generate": len(GENERATE_CASES), "buffer": len(BUFFER_CASES)}
    assert sum(counts.values()) >= 30 and min(counts.values()) >= 10, counts


def _check_case(main, case, workdir: Path, run_dir: Path, capsys) -> None:
    build, code, needles = case
    before = tree_listing(workdir)
    run_before = tree_listing(run_dir)
    rc = main(build(workdir, run_dir))
    err = capsys.readouterr().err
    assert_clean_error(rc, err, code, *needles)
    assert tree_listing(workdir) == before, "a refused command wrote something"
    assert tree_listing(run_dir) == run_before


@pytest.mark.parametrize("name", sorted(GENERATE_CASES))
def test_generate_cli_refuses(name, workdir, run_dir, capsys):
    _check_case(generate_cli.main, GENERATE_CASES[name], workdir, run_dir, capsys)


@pytest.mark.parametrize("name", sorted(BUFFER_CASES))
def test_buffer_cli_refuses(name, workdir, run_dir, capsys):
    _check_case(buffer_cli.main, BUFFER_CASES[name], workdir, run_dir, capsys)


def test_debug_shows_the_traceback(workdir, run_dir, capsys, monkeypatch):
    assert buffer_cli.main(["--action=exprt", "--debug"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "Traceback" in err and "UsageError" in err and "lerobot-anchors-buffer: error: --action" in err
    monkeypatch.setenv("LEROBOT_ANCHORS_DEBUG", "1")
    assert generate_cli.main(_generate(workdir, "--suite=nope")) == EXIT_USAGE
    assert "Traceback" in capsys.readouterr().err


def test_runtime_errors_are_one_line_and_tokens_masked(tmp_path, monkeypatch, capsys):
    """Disk full (a real ENOSPC from /dev/full), a missing file and an unexpected error: exit 1, one line."""
    try:
        with open("/dev/full", "w") as f:
            f.write("x" * 65536)
            f.flush()
    except OSError as exc:
        full = exc
    else:  # pragma: no cover - every Linux has /dev/full
        pytest.skip("/dev/full did not fail")
    assert full.errno == errno.ENOSPC
    code, message = describe(full)
    assert code == EXIT_FAILURE and "no space left" in message and "choose another output folder" in message

    monkeypatch.setenv("HF_TOKEN", "hf_secretSECRETsecret123")

    @cli_main("lerobot-anchors-test")
    def body(argv):
        if argv == ["missing"]:
            open(tmp_path / "nope.json").close()
        raise RuntimeError("hub said no to token hf_secretSECRETsecret123 and hf_otherTOKEN99")

    assert body(["missing"]) == EXIT_FAILURE
    assert_clean_error(EXIT_FAILURE, capsys.readouterr().err, EXIT_FAILURE, "nope.json", "does not exist")
    assert body([]) == EXIT_FAILURE
    line = assert_clean_error(EXIT_FAILURE, capsys.readouterr().err, EXIT_FAILURE, "RuntimeError", "--debug")
    assert "secret" not in line.lower() and "hf_otherTOKEN99" not in line and "hf_***" in line
    assert redact("token=hf_secretSECRETsecret123") == "token=hf_***"


def test_check_output_dir():
    with pytest.raises(CLIUsageError, match="--out=/sys.*not writable"):
        check_output_dir("--out", UNWRITABLE)
    check_output_dir("--out", "/tmp/lerobot_anchors_check_output_dir_does_not_exist/x")  # fine: creatable
    assert not Path("/tmp/lerobot_anchors_check_output_dir_does_not_exist").exists()


# ---- the exit-code contracts, through the installed console scripts (one real process each: e2e) ------


@pytest.mark.e2e
def test_usage_error_exit_code_2_subprocess(tmp_path):
    res = run_cli("lerobot-anchors-generate", "--suite=fetch_goal", f"--root={tmp_path / 'x'}", timeout=120)
    assert_clean_error(res.returncode, res.stderr, EXIT_USAGE, "--suite", "allowed: fetch_goals")
    assert tree_listing(tmp_path) == []


@pytest.mark.e2e
def test_runtime_error_exit_code_1_subprocess(tmp_path):
    res = run_cli(
        "lerobot-anchors-buffer",
        "--action=inspect",
        "--source=me/never_downloaded_buffer",
        env=cli_env(HF_HOME=str(tmp_path / "hf"), HF_LEROBOT_HOME=str(tmp_path / "lerobot")),
        timeout=120,
    )
    assert_clean_error(res.returncode, res.stderr, EXIT_FAILURE, "offline", "me/never_downloaded_buffer")


@pytest.mark.e2e
def test_train_refusal_exit_code_2_subprocess(tmp_path, train_data):
    """Through the installed console script, with the harness's crash point inherited: the NaN data is
    refused (exit 2) after the metadata is read, the latest pre-training check, and no step begins (17)."""
    res = run_cli("lerobot-continual-train", *_train(tmp_path, train_data, data="nan"), timeout=300)
    assert res.returncode != CRASH_RC, "the run began training"
    assert_clean_error(res.returncode, res.stderr, EXIT_USAGE, "'observation.state' holds NaN at episode 2")
    assert tree_listing(tmp_path) == []


# ---- --help documents every field -------------------------------------------------------------------


def _fields_without_help(cls, prefix: str = "") -> list[str]:
    import dataclasses

    from draccus.wrappers.docstring import get_attribute_docstring, get_preferred_help_text

    missing = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
            missing += _fields_without_help(f.type, f"{prefix}{f.name}.")
        text = get_preferred_help_text(get_attribute_docstring(cls, f.name))
        if not text or not text.strip():
            missing.append(prefix + f.name)
    return missing


@pytest.mark.parametrize(
    ("main", "config"),
    [
        (generate_cli.main, generate_cli.GenerateConfig),
        (buffer_cli.main, buffer_cli.BufferCLIConfig),
        (buffer_cli.main, buffer_cli.SourceDatasetArgs),
    ],
)
def test_help_documents_every_field(main, config, capsys):
    import dataclasses

    assert _fields_without_help(config) == []
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(config):
        if not dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
            assert f"--{f.name}" in out or f".{f.name}" in out, f.name
