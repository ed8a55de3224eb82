"""A user's mistakes in ``lerobot-anchors-generate`` and ``lerobot-anchors-buffer``: refused cleanly.

Every case asserts the exit code (2: usage / config, 1: the work failed), one ``<prog>: ...`` line that
names the flag or file and the allowed values or the fix, no traceback, and that nothing was written.
The cases call the wrapped ``main(argv)`` in-process (fast); one subprocess test per exit-code contract
checks the installed console scripts end to end. The train CLI's cases live with the trainer tests.
"""

from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_clean_error, cli_env, make_lowdim_dataset, run_cli, tree_listing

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

UNWRITABLE = "/sys/lerobot_anchors_test/out"  # /sys refuses new entries, even for root


@pytest.fixture()
def workdir(tmp_path, monkeypatch):
    """A fresh cwd holding a file, an existing folder and a corrupt JSON file, for the bad inputs."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file.txt").write_text("not a folder")
    (tmp_path / "existing").mkdir()
    (tmp_path / "broken.json").write_text('{"indices": [1, 2')
    return tmp_path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A continual run dir with a valid manifest at task 1 and a train config naming a real (small) dataset."""
    from lerobot_anchors.samplers.budget import Budget
    from lerobot_anchors.samplers.manifest import BufferManifest

    repo_id, root = "local/tiny_bad", tmp_path_factory.mktemp("bad_src") / "ds"
    make_lowdim_dataset(root, repo_id, episodes_per_task=1, length=20)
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
        ["me/never_downloaded_buffer", "offline", "local export folder"],
    ),
}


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
    assert "Traceback" in err and "CLIError" in err and "lerobot-anchors-buffer: error: --action" in err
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


# ---- the exit-code contracts, through the installed console scripts (one subprocess each) -------------


def test_usage_error_exit_code_2_subprocess(tmp_path):
    res = run_cli("lerobot-anchors-generate", "--suite=fetch_goal", f"--root={tmp_path / 'x'}", timeout=120)
    assert_clean_error(res.returncode, res.stderr, EXIT_USAGE, "--suite", "allowed: fetch_goals")
    assert tree_listing(tmp_path) == []


def test_runtime_error_exit_code_1_subprocess(tmp_path):
    res = run_cli(
        "lerobot-anchors-buffer",
        "--action=inspect",
        "--source=me/never_downloaded_buffer",
        env=cli_env(HF_HOME=str(tmp_path / "hf"), HF_LEROBOT_HOME=str(tmp_path / "lerobot")),
        timeout=120,
    )
    assert_clean_error(res.returncode, res.stderr, EXIT_FAILURE, "offline", "me/never_downloaded_buffer")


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
