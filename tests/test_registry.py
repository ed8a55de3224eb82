"""The replay-strategy registry: every strategy in one module, options grouped under its name, the trainer
extended by a third-party package through the entry-point group alone; validation in-process.

Tiers: the registry and config checks are unit tests (in-process parsing); the ACT runs are integration
(``run_main``); the third-party strategy run is e2e: a ``lerobot-train`` process that finds the toy package
through its entry point (the ``continual`` config class, with ``--continual.<strategy>.*``, is built when
the interpreter imports the plugin, so a package made visible later in this process would not be seen).
It is also the suite's one ``lerobot-train --continual.*`` smoke run as a process.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest
from support import (
    TINY_ACT,
    TINY_TASKS,
    cli_env,
    parse_continual_config,
    read_json,
    run_cli,
    run_main,
    tiny_base_flags,
)

from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.samplers import strategies
from lerobot_anchors.samplers.strategies.base import NoOptions, ReplayStrategy

FIXTURE = Path(__file__).parent / "fixtures" / "toy_strategy"
BUILTIN = ["none", "fixed", "random", "anchor", "random_minus_anchors", "anchor_no_disagreement", "mir", "gss"]


# Kept for the modules of other groups that still import it from here (tests/test_cli.py,
# tests/test_reliability.py); new code imports ``support.parse_continual_config``.
parse = parse_continual_config


def base_args(dataset, tmp_path, *extra: str) -> list[str]:
    return [
        *tiny_base_flags(dataset),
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
    cfg = parse_continual_config(base_args(tiny_dataset, tmp_path, "--continual.sampler=mir", "--continual.mir.candidates=7"))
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

    cfg = parse_continual_config(base_args(tiny_dataset, tmp_path, *flags))
    with pytest.raises(ContinualConfigError) as err:
        prepare_config(cfg)
    assert needle in str(err.value)
    assert not (tmp_path / "run").exists()


def test_samplers_that_need_an_adapter_are_refused_for_policies_without_one(tiny_dataset, tmp_path):
    import copy

    from lerobot_anchors.train.entry import prepare_config

    args = [a for a in base_args(tiny_dataset, tmp_path) if not a.startswith("--policy.")]
    # parsed once (draccus: ~1.5 s of CPU a parse), then one copy per sampler, as --continual.sampler=<s> sets it
    parsed = parse_continual_config([*args, "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false"])
    for sampler in ("anchor", "random_minus_anchors", "anchor_no_disagreement", "mir", "gss"):
        cfg = copy.deepcopy(parsed)
        cfg.continual.sampler = sampler
        with pytest.raises(ContinualConfigError, match="supported policy types: .*diffusion"):
            prepare_config(cfg)
    for sampler in ("none", "fixed", "random"):
        cfg = copy.deepcopy(parsed)
        cfg.continual.sampler = sampler
        prepare_config(cfg)  # accepted: these work with any LeRobot policy
    assert not (tmp_path / "run").exists()  # checked before anything is written


@pytest.fixture(scope="module")
def toy_strategy_path(tmp_path_factory) -> str:
    """A ``PYTHONPATH`` under which the throwaway strategy package (outside src/) is installed, as far as
    imports and entry points go: its ``src/`` and a folder with its ``*.dist-info`` (what ``pip install``
    leaves behind, written from the fixture's own pyproject.toml by ``fixtures.visible``)."""
    from fixtures.visible import write_dist_info

    site = tmp_path_factory.mktemp("toy_site")
    dist = write_dist_info(FIXTURE, site)
    assert "lerobot_anchors.strategies" in (dist / "entry_points.txt").read_text()
    return os.pathsep.join([str(site), str(FIXTURE / "src"), *filter(None, [os.environ.get("PYTHONPATH")])])


def _toy_args(dataset, tmp_path) -> list[str]:
    return base_args(
        dataset,
        tmp_path,
        "--continual.sampler=latest_episode",
        "--continual.latest_episode.n_frames=2",
        "--continual.steps_per_task=2",
        "--batch_size=4",
        "--log_freq=0",
    )


@pytest.mark.e2e
def test_a_strategy_from_another_package_runs_through_lerobot_train(tiny_dataset, tmp_path, toy_strategy_path):
    res = run_cli("lerobot-train", *_toy_args(tiny_dataset, tmp_path), env=cli_env(PYTHONPATH=toy_strategy_path))
    assert res.returncode == 0, res.stderr[-4000:]
    out = tmp_path / "run"
    tasks = sorted((out / "continual" / "tasks").iterdir())
    manifest = json.loads((tasks[1] / "buffer_manifest.json").read_text())
    assert manifest["sampler"] == "latest_episode" and manifest["meta"]["toy"] is True
    assert len(manifest["indices"]) == 2  # its own option reached it
    # the smoke checks of a lerobot-train --continual.* process: the run finished, per-task checkpoints
    assert read_json(out / "continual" / "config.json")["continual"]["sampler"] == "latest_episode"
    assert read_json(out / "continual" / "metrics.json")["complete"] is True
    named = sorted(p.name for p in (out / "checkpoints").glob("task_*"))
    assert named == [f"task_00_{TINY_TASKS[0].replace(' ', '_')}", f"task_01_{TINY_TASKS[1].replace(' ', '_')}"]
    assert (out / "checkpoints" / named[-1] / "pretrained_model" / "model.safetensors").is_file()


@pytest.mark.integration
def test_a_strategy_without_its_package_is_refused_by_name(tiny_dataset, tmp_path):
    """The toy run's flags without the toy package (this process never sees it): refused by name,
    before any work."""
    bad = run_main("lerobot-train", *_toy_args(tiny_dataset, tmp_path))
    assert bad.returncode != 0 and "latest_episode" in bad.stderr
    assert not (tmp_path / "run").exists()




@pytest.mark.integration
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
    bad = run_main("lerobot-continual-train", *common, "--continual.sampler=anchor", f"--output_dir={tmp_path / 'a'}")
    assert bad.returncode == 2 and "supported policy types" in bad.stderr, bad.stderr[-2000:]
    assert not (tmp_path / "a").exists()  # refused before anything was read or written
    ok = run_main("lerobot-continual-train", *common, "--continual.sampler=random", f"--output_dir={tmp_path / 'r'}")
    assert ok.returncode == 0, ok.stderr[-4000:]
    tasks = sorted((tmp_path / "r" / "continual" / "tasks").iterdir())
    assert len(json.loads((tasks[1] / "buffer_manifest.json").read_text())["indices"]) > 0
    loss = json.loads((tmp_path / "r" / "continual" / "loss_matrix.json").read_text())["matrix"]
    assert loss[0][1] is not None  # forgetting measured by the held-out loss matrix, without an env
