"""Mining statistics to the experiment tracker (``--wandb.*`` on LeRobot 0.6.1, ``--trackio.*`` on 0.7).

The run's tracker is LeRobot's own logger (``compat.make_experiment_logger``), so the statistics land in
the same run as the training metrics, under ``train/mining/<name>`` at the boundary's global step
(``n x steps per task``): the set sizes of each boundary (``n_old``, ``n_new``, ``n_overlap``,
``n_disagreement``, ``n_anchors``), the step-2 pass rate and thresholds, and the timings and rates of the
mining report (``seconds``, ``encoding/*_per_s``, ``encoding/*_s``, ``timings/<stage>``).
"""

from __future__ import annotations

import logging
import math
from typing import Any

from lerobot_anchors.utils import read_json

logger = logging.getLogger(__name__)

PREFIX = "mining"


def _scalar(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def mining_scalars(report: dict) -> dict[str, float | int]:
    """The numeric statistics of a ``mining_report.json`` dict, flat, as ``mining/<name>``."""
    summary = report.get("summary") or {}
    step2 = report.get("step2") or {}
    out: dict[str, float | int] = {}

    def put(name: str, value: Any) -> None:
        if _scalar(value):
            out[f"{PREFIX}/{name}"] = value

    for name in ("n_old", "n_new", "seconds"):
        put(name, report.get(name))
    for name in ("n_overlap", "n_disagreement", "n_anchors", "k"):
        put(name, summary.get(name))
    put("pass_rate", step2.get("pass_rate"))
    for name, value in (report.get("thresholds") or {}).items():
        put(f"thresholds/{name}", value)
    for name, value in (report.get("encoding") or {}).items():
        if isinstance(value, dict):  # latent cache hits / misses
            for sub, v in value.items():
                put(f"encoding/{name}/{sub}", v)
        else:
            put(f"encoding/{name}", value)
    for name, value in (summary.get("timings") or {}).items():
        put(f"timings/{name}", value)
    return out


def log_mining(ctx, n: int, report: dict | None = None) -> None:
    """Log boundary ``n``'s mining statistics to the run's tracker (main process; no-op without one).

    ``report`` defaults to the boundary's ``mining_report.json``. A tracker error is logged, never raised:
    a dashboard must not stop a training run.
    """
    if ctx.tracker is None or not ctx.is_main:
        return
    if report is None:
        path = ctx.task_dir(n) / "mining_report.json"
        if not path.exists():
            return
        report = read_json(path)
    scalars = mining_scalars(report)
    if not scalars:
        return
    try:
        ctx.tracker.log_dict({**scalars, "task_index": n}, n * ctx.steps_per_task, mode="train")
    except Exception:  # noqa: BLE001 - tracking is a side channel
        logger.exception("logging the mining statistics of boundary %d to the tracker failed", n)
