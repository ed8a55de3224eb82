"""Kept for tests/test_stock_env_eval.py (another group's module), which imports ``run_in_process`` from here.

The tiny AnchorER run that test_forecast.py, test_concentration.py and test_own_data.py share lives in
tests/support.py (``anchor_tiny_run_flags``, ``anchor_tiny_run``: trained once per session through the
``session_cache`` fixture). Once tests/test_stock_env_eval.py imports from ``support``, delete this module.
"""

from __future__ import annotations

from pathlib import Path

from support import anchor_tiny_run_flags, parse_continual_config


def run_args(dataset, out: Path, sampler: str = "anchor") -> list[str]:
    """The shared tiny run's flags, with ``--output_dir=out``."""
    return [*anchor_tiny_run_flags(dataset, sampler), f"--output_dir={out}"]


def run_in_process(args: list[str]) -> dict:
    """Parse and run a continual config in this process (``prepare_config`` + ``run_continual``)."""
    from lerobot_anchors.train.entry import prepare_config
    from lerobot_anchors.train.loop import run_continual

    cfg = parse_continual_config(args)
    prepare_config(cfg)
    return run_continual(cfg)
