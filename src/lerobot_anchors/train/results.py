"""After each task: evaluate the seen tasks, fill the success and held-out loss matrices, write the
metrics and plots (atomically: a crash leaves the previous complete version)."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import torch

from lerobot_anchors.train.context import RunContext
from lerobot_anchors.train.state import STATE_FILE, RunState, maybe_crash
from lerobot_anchors.train.tracking import log_evaluation
from lerobot_anchors.utils import RngPurpose, atomic_write_json, read_json, task_seed

logger = logging.getLogger(__name__)


def state_path(ctx: RunContext):
    return ctx.cdir / STATE_FILE


def _task_label(task: str, tasks: list[str], width: int = 40) -> str:
    """A short, still distinguishable name of ``task`` for log lines (its index, then a prefix)."""
    short = task if len(task) <= width else task[: width - 1] + "…"
    return f"{tasks.index(task)}:{short}"


def evaluate(ctx: RunContext, state: RunState, n: int, *, out_dir=None) -> RunState:
    """Evaluate after task ``n``; returns the state every rank continues with.

    ``out_dir``: where ``eval.json`` goes (default: task ``n``'s folder; the joint run's own folder).
    """
    cc = ctx.cc
    seen = ctx.order if cc.eval.all_tasks else ctx.order[: n + 1]
    if ctx.is_main:
        results: dict[str, Any] = {"after_task": n, "task": ctx.order[n]}
        if cc.eval.enable:
            from lerobot_anchors.eval.rollout import evaluate_tasks

            t0 = time.perf_counter()
            succ = evaluate_tasks(
                ctx.unwrapped,
                ctx.cfg.env,
                ctx.cfg.policy,
                list(seen),
                ctx.env_tasks,
                preprocessor=ctx.preprocessor,
                postprocessor=ctx.postprocessor,
                n_episodes=cc.eval.n_episodes,
                batch_size=cc.eval.batch_size,
                seed=cc.eval.seed,
            )
            for task, r in succ.items():
                state.success[ctx.order.index(task)][n] = r["success"]
            results["success"] = succ
            results["eval_s"] = time.perf_counter() - t0
            logging.info(
                "after task %d: success %s",
                n,
                {_task_label(t, ctx.order): round(r["success"], 3) for t, r in succ.items()},
            )
        if cc.eval.heldout_loss:
            losses = heldout_losses(ctx, seen)
            for task, v in losses.items():
                state.loss[ctx.order.index(task)][n] = v
            results["heldout_loss"] = losses
        maybe_crash("eval", n)
        atomic_write_json((out_dir or ctx.task_dir(n)) / "eval.json", results)
        log_evaluation(ctx, state, n, results)  # per-task success, held-out losses, the matrices so far
        state.evaluated[n] = True
        state.save(state_path(ctx))
        write_results(ctx, state)
    ctx.accelerator.wait_for_everyone()
    if not ctx.is_main:
        state = RunState.load(state_path(ctx))
    return state


def heldout_losses(ctx: RunContext, tasks, max_frames: int = 512) -> dict[str, float]:
    """Behaviour-cloning loss on each task's held-out episodes (a seeded, cheap proxy of success)."""
    from lerobot.utils.random_utils import seeded_context

    policy = ctx.unwrapped
    was_training = policy.training
    policy.eval()
    out = {}
    with seeded_context(task_seed(ctx.seed, 0, RngPurpose.HELDOUT_LOSS)), torch.no_grad():
        for task in tasks:
            idx = ctx.frames[task].heldout[:max_frames]
            if len(idx) == 0:
                continue
            total, count = 0.0, 0
            for start in range(0, len(idx), ctx.cfg.batch_size):
                chunk = idx[start : start + ctx.cfg.batch_size]
                loss, _ = policy.forward(ctx.batch_from_indices(chunk))
                total += float(loss) * len(chunk)
                count += len(chunk)
            out[task] = total / count
    policy.train(was_training)
    return out


def write_results(ctx: RunContext, state: RunState) -> None:
    """Matrices, metrics and plots of everything evaluated so far."""
    from lerobot_anchors.eval.metrics import all_metrics, heldout_loss_metrics
    from lerobot_anchors.eval.plots import (
        plot_delta_histogram,
        plot_loss_matrix,
        plot_success_matrix,
        plot_task_curves,
    )

    if ctx.strategy.trains_jointly:
        write_joint_results(ctx, state)
        return
    c = state.matrix("success")
    done = sum(state.evaluated)
    atomic_write_json(ctx.cdir / "success_matrix.json", {"tasks": ctx.order, "matrix": c})
    atomic_write_json(ctx.cdir / "loss_matrix.json", {"tasks": ctx.order, "matrix": state.matrix("loss")})
    if done == 0:
        return
    sub = c[:done, :done]
    metrics: dict[str, Any] = {"tasks_evaluated": done, "complete": done == ctx.n_tasks}
    if ctx.cc.eval.enable and not np.isnan(np.diag(sub)).any():
        metrics.update(all_metrics(sub, ctx.order[:done]))
    loss = state.matrix("loss")[:done, :done]
    if ctx.cc.eval.heldout_loss and np.isfinite(np.diag(loss)).all():
        metrics["heldout_loss"] = heldout_loss_metrics(loss, ctx.order[:done])
    metrics.update(concentration_metrics(ctx, done))
    atomic_write_json(ctx.cdir / "metrics.json", metrics)
    plots = ctx.cdir / "plots"
    try:
        if ctx.cc.eval.enable:
            plot_success_matrix(c, ctx.order, plots / "success_matrix.png", title=f"{ctx.cc.sampler}: success c[i, j]")
            plot_task_curves(c, ctx.order, plots / "task_curves.png")
            if done > 1:
                plot_delta_histogram(sub, plots / "delta_histogram.png")
        if "heldout_loss" in metrics:  # with or without a simulator: the forgetting picture of a robot run
            plot_loss_matrix(loss, ctx.order[:done], plots / "loss_matrix.png", title=f"{ctx.cc.sampler}: held-out loss")
    except Exception:  # noqa: BLE001 - a plot must never kill a training run
        logger.exception("plotting failed")


def concentration_metrics(ctx: RunContext, done: int) -> dict[str, Any]:
    """Per-boundary anchor concentrations from each ``buffer_stats.json`` and their means: against the
    building mining (``anchor_concentration``) and against an independent one
    (``anchor_concentration_independent``, with ``--continual.miner.independent_concentration``)."""
    out: dict[str, Any] = {}
    per: dict[str, list] = {"anchor_concentration": [], "anchor_concentration_independent": [], "top_anchor_overlap": []}
    for n in range(1, done):
        path = ctx.task_dir(n) / "buffer_stats.json"
        if not path.exists():
            continue
        stats = read_json(path)
        for key, values in per.items():
            if key in stats:
                values.append(stats[key])
    for key, values in per.items():
        finite = [v for v in values if v is not None and np.isfinite(v)]
        if values:
            out[f"{key}_per_task"] = values
            out[key] = float(np.mean(finite)) if finite else None
    return out


#: Why the sequence metrics are absent from a joint run's metrics.json (written there, for readers).
JOINT_UNDEFINED = (
    "joint training has no task sequence: c[i, j] exists only for the final policy, so NBT, FWT, AUC, "
    "task-task deltas and the forgetting forecast are not defined for this run"
)


def write_joint_results(ctx: RunContext, state: RunState) -> None:
    """The joint reference's outputs: a one-row success matrix (the final policy on every task), its
    average, the held-out losses, and metrics that say what this run is.

    ``success_matrix.json``: ``{"tasks", "rows": ["joint (final)"], "matrix": [[c_0, ..., c_{N-1}]],
    "joint_reference": true}``. ``metrics.json``: ``joint_reference``, ``complete``, ``success_per_task``,
    ``average_success`` (the row's mean, the number the continual runs' final average is compared with),
    ``total_steps``, and ``not_defined`` naming the sequence metrics with the reason (no NBT/FWT value is
    written, not even null under those keys).
    """
    from lerobot_anchors.eval.metrics import _json_float
    from lerobot_anchors.eval.plots import plot_success_matrix

    last = ctx.n_tasks - 1
    row = state.matrix("success")[:, last]
    loss = state.matrix("loss")[:, last]
    done = bool(state.evaluated[last])
    atomic_write_json(
        ctx.cdir / "success_matrix.json",
        {"tasks": ctx.order, "rows": ["joint (final)"], "matrix": [row.tolist()], "joint_reference": True},
    )
    atomic_write_json(
        ctx.cdir / "loss_matrix.json",
        {"tasks": ctx.order, "rows": ["joint (final)"], "matrix": [loss.tolist()], "joint_reference": True},
    )
    if not done:
        return
    metrics: dict[str, Any] = {
        "joint_reference": True,
        "sampler": ctx.cc.sampler,
        "tasks_evaluated": ctx.n_tasks,
        "complete": True,
        "total_steps": ctx.steps_per_task * ctx.n_tasks,
        "task_names": list(ctx.order),
        "not_defined": {"metrics": ["nbt", "fwt", "auc", "delta_pairs", "task_conflict_nbt"], "why": JOINT_UNDEFINED},
    }
    if ctx.cc.eval.enable and np.isfinite(row).all():
        metrics["success_per_task"] = [_json_float(v) for v in row]
        metrics["average_success"] = _json_float(float(row.mean()))
    if ctx.cc.eval.heldout_loss and np.isfinite(loss).any():
        metrics["heldout_loss_per_task"] = [_json_float(v) for v in loss]
    atomic_write_json(ctx.cdir / "metrics.json", metrics)
    if ctx.cc.eval.enable and np.isfinite(row).all():
        try:
            plot_success_matrix(
                _joint_square(row),
                ctx.order,
                ctx.cdir / "plots" / "success_matrix.png",
                title="joint reference: final success (last column)",
            )
        except Exception:  # noqa: BLE001 - a plot must never kill a training run
            logger.exception("plotting failed")


def _joint_square(row: np.ndarray) -> np.ndarray:
    """The plot helpers draw square matrices: the joint row as the last column, NaN elsewhere."""
    sq = np.full((len(row), len(row)), np.nan)
    sq[:, -1] = row
    return sq
