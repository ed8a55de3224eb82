"""The plugin as users meet it: the install contract through installed entry points in real processes
(e2e: discovered by a fresh LeRobot, ``lerobot-train --help`` lists ``--continual.*``, stock
``lerobot-train`` untouched), the routing and the checks in-process."""

from __future__ import annotations

import json

import pytest
from support import TINY_POLICY, draccus_help_cached, parse_continual_config, run_cli, run_main, run_python


@pytest.mark.e2e
def test_plugin_is_discovered_by_lerobot():
    code = (
        "import sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "register_third_party_plugins()\n"
        "print('lerobot_policy_anchors' in sys.modules, 'lerobot_anchors' in sys.modules)\n"
        "print(sorted(EnvConfig.get_known_choices()))\n"
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr
    first, choices = out.stdout.strip().splitlines()[-2:]
    assert first == "True True"
    assert "fetch_goals" in choices and "metaworld_pairs" in choices


@pytest.mark.e2e
def test_lerobot_train_help_lists_continual_flags():
    out = run_cli("lerobot-train", "--help")
    assert out.returncode == 0, out.stderr[-2000:]
    for flag in (
        "--continual.sampler",
        "--continual.tasks",
        "--continual.buffer.budget",
        "--continual.buffer.unit",
        "--continual.replay_share",
        "--continual.anchor.anchor_share",
        "--continual.mir.candidates",
        "--continual.eval.n_episodes",
        "--continual.steps_per_task",
    ):
        assert flag in out.stdout, flag


@pytest.mark.e2e
def test_stock_lerobot_train_is_untouched(tiny_dataset, tmp_path):
    repo_id, root = tiny_dataset
    out_dir = tmp_path / "stock"
    out = run_cli(
        "lerobot-train",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        "--steps=2",
        "--batch_size=4",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        f"--output_dir={out_dir}",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    cfg_file = out_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    cfg = json.loads(cfg_file.read_text())
    assert "continual" not in cfg
    # ... and stock LeRobot's own config class can load it back (i.e. resume it). In this process: the
    # plugin leaves TrainPipelineConfig alone (it swaps only lerobot_train.train, for --continual.* argv).
    import lerobot.policies  # noqa: F401 - registers --policy.type choices
    from lerobot.configs.train import TrainPipelineConfig

    back = TrainPipelineConfig.from_pretrained(str(cfg_file))
    assert (type(back).__name__, back.steps) == ("TrainPipelineConfig", 2)


BAD = [
    (["--continual.sampler=bogus"], "--continual.sampler='bogus'", "anchor"),
    (
        ["--continual.sampler=anchor", "--continual.replay_share=1.5"],
        "--continual.replay_share=1.5",
        "(0, 1]",
    ),
    (["--continual.sampler=anchor", "--continual.replay_share=0"], "--continual.replay_share=0", "(0, 1]"),
    (["--continual.sampler=random", "--continual.buffer.budget=-3"], "--continual.buffer.budget=-3", ">= 0"),
    (["--continual.sampler=random", "--continual.tasks=[]"], "--continual.tasks is empty", "task strings"),
    (
        ["--continual.sampler=random", "--continual.tasks=[reach the left target,fly to the moon]"],
        "fly to the moon",
        "reach the right target",
    ),
]


@pytest.mark.parametrize("flags,needle,allowed", BAD, ids=[b[1][:30] for b in BAD])
def test_bad_continual_values_are_refused(tiny_dataset, tmp_path, flags, needle, allowed):
    """In-process: parse the flags as the CLI does, then the checks that run before any data or weight."""
    from lerobot_anchors.errors import ContinualConfigError
    from lerobot_anchors.train.context import build_context
    from lerobot_anchors.train.entry import prepare_config

    repo_id, root = tiny_dataset
    base_tasks = (
        []
        if any(f.startswith("--continual.tasks") for f in flags)
        else ["--continual.tasks=[reach the left target,reach the right target]"]
    )
    with draccus_help_cached():
        cfg = parse_continual_config(
            [
                f"--dataset.repo_id={repo_id}",
                f"--dataset.root={root}",
                *TINY_POLICY,
                *flags,
                *base_tasks,
                "--continual.eval.enable=false",
                f"--output_dir={tmp_path / 'bad'}",
            ]
        )
    with pytest.raises(ContinualConfigError) as err:
        prepare_config(cfg)
        build_context(cfg)
    assert needle in str(err.value) and allowed in str(err.value), str(err.value)
    assert not (tmp_path / "bad").exists()  # refused before anything was written


@pytest.mark.integration
def test_lerobot_train_routes_continual_flags(tiny_dataset, tmp_path):
    """``lerobot-train --continual.sampler=...`` reaches the continual trainer (here: its validation), and
    the exit-code contract holds through ``lerobot-train``'s ``main``: 2, one line, no traceback (the
    installed script's exit code is the e2e smoke run's)."""
    repo_id, root = tiny_dataset
    with draccus_help_cached():
        out = run_main(
            "lerobot-train",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            *TINY_POLICY,
            "--continual.sampler=nonsense",
            "--continual.tasks=[reach the left target]",
            f"--output_dir={tmp_path / 'x'}",
        )
    assert out.returncode == 2, out.stderr[-3000:]
    assert "--continual.sampler='nonsense'" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "x").exists()
