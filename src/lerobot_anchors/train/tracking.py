"""What a continual run sends to the experiment tracker (``--wandb.*`` on LeRobot 0.6.1, ``--trackio.*`` on 0.7).

The run's tracker is LeRobot's own logger (``compat.make_experiment_logger``), so everything lands in the
same run as the training metrics:

* **each boundary's mining statistics** (:func:`log_mining`), under ``train/mining/<name>`` at the boundary's
  global step (``n x steps per task``): the set sizes (``n_old``, ``n_new``, ``n_overlap``,
  ``n_disagreement``, ``n_anchors``), the step-2 pass rate and thresholds, and the timings and rates of the
  mining report (``seconds``, ``encoding/*_per_s``, ``encoding/*_s``, ``timings/<stage>``);
* **each evaluation** (:func:`log_evaluation`, after every task) at the global step where the task ended:
  the per-task success ``eval/success/<task>`` and held-out loss ``eval/heldout_loss/<task>`` (with
  ``eval/after_task``), and the matrices so far as tables, ``eval/matrix/success`` and
  ``eval/matrix/loss`` (a row per task in training order, a column ``after_<j>`` per evaluation; empty
  cells are ``None``). The final plots (``eval/success_matrix`` etc., images) come at the end of the run.

Tracking is a side channel: a tracker error is logged, never raised.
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


def matrix_table(matrix, tasks: list[str], upto: int) -> tuple[list[str], list[list[Any]]]:
    """``(columns, rows)`` of a results matrix (``c[i][j]``: task ``i`` after training task ``j``) through
    column ``upto``: ``["task", "after_0", ..., "after_<upto>"]`` and one row per task, ``None`` where nothing
    was measured (a task not seen yet)."""
    columns = ["task", *(f"after_{j}" for j in range(upto + 1))]
    rows = []
    for i, task in enumerate(tasks):
        cells = [matrix[i][j] for j in range(upto + 1)]
        rows.append([task, *(None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v) for v in cells)])
    return columns, rows


def log_evaluation(ctx, state, n: int, results: dict) -> None:
    """Evaluation ``n`` (after task ``n``) to the run's tracker: per-task success and held-out losses as
    scalars, the success and loss matrices so far as tables, at ``state.global_step``. Main process only;
    a no-op without a tracker; errors are logged, never raised."""
    if ctx.tracker is None or not ctx.is_main:
        return
    from lerobot_anchors import compat

    log: dict[str, float | int] = {f"success/{t}": r["success"] for t, r in results.get("success", {}).items()}
    log.update({f"heldout_loss/{t}": v for t, v in results.get("heldout_loss", {}).items()})
    try:
        ctx.tracker.log_dict({**log, "after_task": n}, state.global_step, mode="eval")
        lib = compat._tracking_module(ctx.tracker)
        tables = {}
        for which, key in (("success", "success"), ("loss", "heldout_loss")):
            if key not in results:
                continue
            columns, rows = matrix_table(getattr(state, which), list(ctx.order), n)
            tables[f"eval/matrix/{which}"] = lib.Table(columns=columns, data=rows)
        if tables:
            lib.log(tables, step=state.global_step)
    except Exception:  # noqa: BLE001 - tracking is a side channel
        logger.exception("logging evaluation %d to the tracker failed", n)
