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
from lerobot_anchors.utils import RngPurpose, atomic_write_json, read_json, task_seed

logger = logging.getLogger(__name__)


def state_path(ctx: RunContext):
    return ctx.cdir / STATE_FILE


def _task_label(task: str, tasks: list[str], width: int = 40) -> str:
    """A short, still distinguishable name of ``task`` for log lines (its index, then a prefix)."""
    short = task if len(task) <= width else task[: width - 1] + "…"
    return f"{tasks.index(task)}:{short}"


def evaluate(ctx: RunContext, state: RunState, n: int) -> RunState:
    """Evaluate after task ``n``; returns the state every rank continues with."""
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
        atomic_write_json(ctx.task_dir(n) / "eval.json", results)
        if ctx.tracker:
            log = {f"success/{t}": r["success"] for t, r in results.get("success", {}).items()}
            log.update({f"heldout_loss/{t}": v for t, v in results.get("heldout_loss", {}).items()})
            ctx.tracker.log_dict({**log, "after_task": n}, state.global_step, mode="eval")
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
    from lerobot_anchors.eval.metrics import all_metrics
    from lerobot_anchors.eval.plots import plot_delta_histogram, plot_success_matrix, plot_task_curves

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
    concs = []
    for n in range(1, done):
        stats = ctx.task_dir(n) / "buffer_stats.json"
        if stats.exists():
            concs.append(read_json(stats)["anchor_concentration"])
    if concs:
        metrics["anchor_concentration_per_task"] = concs
        metrics["anchor_concentration"] = float(np.nanmean([np.nan if v is None else v for v in concs]))
    atomic_write_json(ctx.cdir / "metrics.json", metrics)
    plots = ctx.cdir / "plots"
    try:
        if ctx.cc.eval.enable:
            plot_success_matrix(c, ctx.order, plots / "success_matrix.png", title=f"{ctx.cc.sampler}: success c[i, j]")
            plot_task_curves(c, ctx.order, plots / "task_curves.png")
            if done > 1:
                plot_delta_histogram(sub, plots / "delta_histogram.png")
    except Exception:  # noqa: BLE001 - a plot must never kill a training run
        logger.exception("plotting failed")
