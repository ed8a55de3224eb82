"""The replay-strategy registry: every strategy in one module, options grouped under its name, the trainer
extended by a third-party package through the entry-point group alone; validation in-process."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
from conftest import TINY_POLICY, TINY_TASKS, TRACKING_OFF, cli_env, run_cli

from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.samplers import strategies
from lerobot_anchors.samplers.strategies.base import NoOptions, ReplayStrategy

FIXTURE = Path(__file__).parent / "fixtures" / "toy_strategy"
BUILTIN = ["none", "fixed", "random", "anchor", "random_minus_anchors", "anchor_no_disagreement", "mir", "gss"]


def parse(args: list[str]):
    """The continual pipeline config as ``lerobot-continual-train`` would parse these flags (no run)."""
    import lerobot.envs  # noqa: F401 - registers --env.type choices
    import lerobot.policies  # noqa: F401 - registers --policy.type choices

    from lerobot_anchors.plugin import register_envs
    from lerobot_anchors.train.pipeline_config import ContinualTrainPipelineConfig

    register_envs()
    return draccus.parse(ContinualTrainPipelineConfig, args=args)


def base_args(dataset, tmp_path, *extra: str) -> list[str]:
    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        f"--continual.tasks=[{TINY_TASKS[0]},{TINY_TASKS[1]}]",
        "--continual.eval.enable=false",
        f"--output_dir={tmp_path / 'run'}",
        *extra,
    ]


def test_every_builtin_strategy_is_registered_with_its_own_module():
    table = strategies()
    assert list(table)[: len(BUILTIN)] == BUILTIN
    modules = set()
    for name, cls in table.items():
        assert issubclass(cls, ReplayStrategy) and cls.name == name and cls.summary
        assert dataclasses.is_dataclass(cls.Options)
        modules.add(cls.__module__)
    assert len(modules) == len(table)  # one module per strategy


def test_strategy_options_are_grouped_under_the_strategy_name(tiny_dataset, tmp_path):
    cfg = parse(base_args(tiny_dataset, tmp_path, "--continual.sampler=mir", "--continual.mir.candidates=7"))
    assert cfg.continual.strategy().options.candidates == 7
    for name, cls in strategies().items():  # a config field per strategy that has options
        assert hasattr(cfg.continual, name) == (cls.Options is not NoOptions)


@pytest.mark.parametrize(
    "flags,needle",
    [
        (["--continual.sampler=anchor", "--continual.mir.candidates=7"], "--continual.mir.candidates set"),
        (["--continual.sampler=random", "--continual.anchor.anchor_share=0.5"], "--continual.sampler=anchor"),
        (["--continual.sampler=anchor", "--continual.anchor.anchor_share=1.5"], "anchor_share=1.5"),
        (["--continual.sampler=mir", "--continual.mir.candidates=0"], "candidates=0 must be an integer >= 1"),
        (["--continual.sampler=gss", "--continual.gss.pool=0"], "--continual.gss.pool=0"),
        (
            ["--continual.sampler=random_minus_anchors", "--continual.random_minus_anchors.removal_share=1"],
            "removal_share=1",
        ),
        (["--continual.sampler=bogus"], "allowed: none, fixed, random, anchor"),
        (["--continual.sampler=random", "--continual.replay_share=1.5"], "(0, 1]"),
        (["--continual.sampler=random", "--continual.replay_share=nan"], "not a number"),
    ],
)
def test_bad_strategy_options_are_refused_in_process(tiny_dataset, tmp_path, flags, needle):
    from lerobot_anchors.train.entry import prepare_config

    cfg = parse(base_args(tiny_dataset, tmp_path, *flags))
    with pytest.raises(ContinualConfigError) as err:
        prepare_config(cfg)
    assert needle in str(err.value)
    assert not (tmp_path / "run").exists()


def test_samplers_that_need_an_adapter_are_refused_for_policies_without_one(tiny_dataset, tmp_path):
    from lerobot_anchors.train.entry import prepare_config

    args = [a for a in base_args(tiny_dataset, tmp_path) if not a.startswith("--policy.")]
    for sampler in ("anchor", "random_minus_anchors", "anchor_no_disagreement", "mir", "gss"):
        cfg = parse([*args, "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false", f"--continual.sampler={sampler}"])
        with pytest.raises(ContinualConfigError, match="supported policy types: .*diffusion"):
            prepare_config(cfg)
    for sampler in ("none", "fixed", "random"):
        cfg = parse([*args, "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false", f"--continual.sampler={sampler}"])
        prepare_config(cfg)  # accepted: these work with any LeRobot policy


@pytest.fixture(scope="module")
def toy_strategy_path(tmp_path_factory) -> Path:
    """The throwaway strategy package, pip-installed into a target folder (outside src/)."""
    target = tmp_path_factory.mktemp("toy_site")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(target),
            str(FIXTURE),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert list(target.glob("toy_strategy-*.dist-info/entry_points.txt"))
    return target


@pytest.mark.slow
def test_a_strategy_from_another_package_runs_through_lerobot_train(tiny_dataset, tmp_path, toy_strategy_path):
    env = cli_env(PYTHONPATH=str(toy_strategy_path))
    args = base_args(
        tiny_dataset,
        tmp_path,
        "--continual.sampler=latest_episode",
        "--continual.latest_episode.n_frames=2",
        "--continual.steps_per_task=2",
        "--batch_size=4",
        "--log_freq=0",
    )
    res = run_cli("lerobot-train", *args, env=env)
    assert res.returncode == 0, res.stderr[-4000:]
    tasks = sorted((tmp_path / "run" / "continual" / "tasks").iterdir())
    manifest = json.loads((tasks[1] / "buffer_manifest.json").read_text())
    assert manifest["sampler"] == "latest_episode" and manifest["meta"]["toy"] is True
    assert len(manifest["indices"]) == 2  # its own option reached it
    # ... and the same flag without the package is refused by name, before any work.
    bad = run_cli("lerobot-train", *args, env=cli_env())
    assert bad.returncode != 0 and "latest_episode" in bad.stderr


TINY_ACT = [
    "--policy.type=act",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.chunk_size=4",
    "--policy.n_action_steps=4",
    "--policy.dim_model=16",
    "--policy.n_heads=2",
    "--policy.dim_feedforward=32",
    "--policy.n_encoder_layers=1",
    "--policy.n_decoder_layers=1",
    "--policy.use_vae=false",
    *TRACKING_OFF,
]


@pytest.mark.slow
def test_plain_samplers_work_with_any_policy_and_mining_ones_fail_fast(tiny_dataset, tmp_path):
    """ACT has no adapter: `random` trains a two-task run; `anchor` is refused (exit 2) before any data."""
    repo_id, root = tiny_dataset
    common = [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_ACT,
        f"--continual.tasks=[{TINY_TASKS[0]},{TINY_TASKS[1]}]",
        "--continual.eval.enable=false",
        "--continual.steps_per_task=2",
        "--continual.buffer.budget=0.2",
        "--batch_size=4",
        "--log_freq=0",
    ]
    bad = run_cli("lerobot-continual-train", *common, "--continual.sampler=anchor", f"--output_dir={tmp_path / 'a'}")
    assert bad.returncode == 2 and "supported policy types" in bad.stderr, bad.stderr[-2000:]
    assert not (tmp_path / "a").exists()  # refused before anything was read or written
    ok = run_cli("lerobot-continual-train", *common, "--continual.sampler=random", f"--output_dir={tmp_path / 'r'}")
    assert ok.returncode == 0, ok.stderr[-4000:]
    tasks = sorted((tmp_path / "r" / "continual" / "tasks").iterdir())
    assert len(json.loads((tasks[1] / "buffer_manifest.json").read_text())["indices"]) > 0
    loss = json.loads((tmp_path / "r" / "continual" / "loss_matrix.json").read_text())["matrix"]
    assert loss[0][1] is not None  # forgetting measured by the held-out loss matrix, without an env
