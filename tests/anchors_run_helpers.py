"""One tiny AnchorER run shared by test_forecast.py and test_concentration.py (built once per session).

Two tasks of the tiny low-dim dataset, evaluation off, with the independent-concentration mining pass on:
its mining report (forecast, step-2 diagnostics), ``independent_mining.json`` and ``buffer_stats.json``,
and its task-0 checkpoint (pi^0, for ``lerobot-anchors-forecast``) are what the tests read.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from conftest import TINY_POLICY, TINY_TASKS

_RUNS: dict[str, Path] = {}


def _has_flag() -> bool:
    from lerobot_anchors.config import MinerConfig

    return "independent_concentration" in {f.name for f in dataclasses.fields(MinerConfig)}


def run_args(dataset, out: Path, sampler: str = "anchor") -> list[str]:
    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        f"--continual.tasks=[{TINY_TASKS[0]},{TINY_TASKS[1]}]",
        "--continual.eval.enable=false",
        f"--continual.sampler={sampler}",
        "--continual.steps_per_task=4",
        "--continual.buffer.budget=0.3",
        "--continual.miner.k=3",
        "--continual.miner.measure_concentration=true" if sampler not in ("anchor",) else "--log_freq=0",
        "--batch_size=8",
        "--log_freq=0",
        "--seed=7",
        f"--output_dir={out}",
        *(["--continual.miner.independent_concentration=true"] if _has_flag() else []),
    ]


def run_in_process(args: list[str]) -> dict:
    """Parse and run a continual config in this process, with the independent mining pass on."""
    from test_registry import parse

    from lerobot_anchors.train.entry import prepare_config
    from lerobot_anchors.train.loop import run_continual

    cfg = parse(args)
    prepare_config(cfg)
    return run_continual(cfg)


def anchor_run_dir(dataset, tmp_path_factory) -> Path:
    key = str(dataset[1])
    if key not in _RUNS:
        out = tmp_path_factory.mktemp("anchor_run") / "run"
        run_in_process(run_args(dataset, out))
        _RUNS[key] = out
    return _RUNS[key]
