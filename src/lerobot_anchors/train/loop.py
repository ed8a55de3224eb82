"""The continual trainer: tasks in sequence, a replay buffer per task boundary, evaluation after each task.

Per task ``n`` of the training order:

1. build the replay buffer with the configured strategy (:mod:`~lerobot_anchors.train.buffers`); mining
   strategies mine Memory Anchors with the policy *as it stands before task n* (pi^{n-1});
2. train ``steps_per_task`` updates on batches mixing the current task and the buffer
   (:mod:`~lerobot_anchors.train.steps`);
3. save a normal LeRobot checkpoint (``lerobot-eval --policy.path=.../pretrained_model`` loads it);
4. evaluate every task seen so far and fill the success and held-out loss matrices
   (:mod:`~lerobot_anchors.train.results`).

Every task starts from an RNG reseeded with (seed, task), and evaluation/mining run in forked RNG
contexts, so where a run was interrupted does not matter (:mod:`~lerobot_anchors.train.state`).

A strategy with ``trains_jointly`` (``--continual.sampler=joint``) is driven by :func:`_drive_joint`
instead: one training phase over every task's frames, ``steps_per_task x n_tasks`` steps, then one
evaluation of every task (the joint reference row).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.train.buffers import build_buffer, load_manifest
from lerobot_anchors.train.context import RunContext, build_context
from lerobot_anchors.train.mining import independent_enabled, record_independent_concentration
from lerobot_anchors.train.results import evaluate, state_path, write_results
from lerobot_anchors.train.sources import TaskFrames
from lerobot_anchors.train.state import RunState, SafeStop, StopRequested, find_resume_point, maybe_crash
from lerobot_anchors.train.steps import load_weights, train_task
from lerobot_anchors.utils import atomic_write_json, read_json

logger = logging.getLogger(__name__)


def open_state(ctx: RunContext, resuming: bool) -> RunState:
    """The run's progress: read back when resuming, fresh otherwise; written once at start."""
    path = state_path(ctx)
    if resuming and path.exists():
        state = RunState.load(path)
        if state.tasks != ctx.order:
            raise ContinualConfigError(
                f"--resume: the run in {ctx.out} trained tasks {state.tasks}, but this command asks "
                f"for {ctx.order}; pass the same --continual.tasks / --continual.order_seed."
            )
    else:
        state = RunState.fresh(ctx.order)
    if ctx.is_main:
        ctx.cdir.mkdir(parents=True, exist_ok=True)
        if not (resuming and (ctx.cdir / "config.json").exists()):  # stored once; a resume is checked against it
            atomic_write_json(ctx.cdir / "config.json", ctx.cfg.to_dict())
        state.save(path)
        logging.info(
            "Continual run: %d tasks %s, sampler=%s, %d steps/task, output %s",
            ctx.n_tasks,
            ctx.order,
            ctx.cc.sampler,
            ctx.steps_per_task,
            ctx.out,
        )
    return state


def run_context(ctx: RunContext, resuming: bool) -> dict:
    """Drive a built context through every task; returns the final metrics.

    SIGTERM / SIGINT stop the run at the next safe point (after the current step, with a checkpoint, or
    between tasks) with :class:`~lerobot_anchors.train.state.StopRequested`.
    """
    with SafeStop() as stop:
        ctx.stop = stop
        try:
            return _drive(ctx, resuming)
        finally:
            ctx.stop = None


def _drive(ctx: RunContext, resuming: bool) -> dict:
    if ctx.strategy.trains_jointly:
        return _drive_joint(ctx, resuming)
    state = open_state(ctx, resuming)
    resume = find_resume_point(ctx.out, ctx.cfg.resume)
    if resume.checkpoint is not None:
        load_weights(ctx, resume.checkpoint)
        k = resume.task
        # Global step = steps of the tasks before the checkpoint's task.
        state.global_step = k * ctx.steps_per_task + (ctx.steps_per_task if state.trained[k] else 0)
        if resume.step_in_task >= ctx.steps_per_task:
            state.trained[k] = True
            state.global_step = (k + 1) * ctx.steps_per_task
    manifest = None
    for n in range(ctx.n_tasks):
        if state.trained[n] and state.evaluated[n]:
            manifest = load_manifest(ctx, n)
            continue
        if not state.trained[n]:
            manifest, mining = build_buffer(ctx, n, manifest)
            here = resume.checkpoint is not None and resume.task == n and resume.step_in_task < ctx.steps_per_task
            if n > 0 and independent_enabled(ctx) and not here:  # pi^{n-1}: before any step of task n
                record_independent_concentration(ctx, n, manifest, ctx.past_data(n), building=mining)
            if here:
                state.global_step = n * ctx.steps_per_task
            train_task(ctx, state, n, manifest, mining, resume if here else None)
            if n > 0 and independent_enabled(ctx) and ctx.strategy.concentration_from_replay_counts:
                record_independent_concentration(ctx, n, manifest, ctx.past_data(n), after_training=True)
            if ctx.is_main:
                state.save(state_path(ctx))
            ctx.accelerator.wait_for_everyone()
            maybe_crash("task_end", n)
        else:
            manifest = load_manifest(ctx, n)
        state = evaluate(ctx, state, n)
        maybe_crash("eval_end", n)
        if n + 1 < ctx.n_tasks and ctx.stop.requested(ctx.accelerator):
            raise StopRequested(ctx.stop.signum or 15, f"after task {n} ({ctx.order[n]}) and its evaluation")
    return _finish(ctx, state)


def _finish(ctx: RunContext, state: RunState) -> dict:
    if ctx.is_main:
        if not _results_current(ctx, state):  # the last evaluation wrote them already (unless resumed past it)
            write_results(ctx, state)
        _log_final(ctx, state)
        logging.info("Continual run finished: %s", ctx.cdir)
    ctx.accelerator.wait_for_everyone()
    ctx.accelerator.end_training()
    metrics = ctx.cdir / "metrics.json"
    return read_json(metrics) if metrics.exists() else {}


def _results_current(ctx: RunContext, state: RunState) -> bool:
    """Whether ``metrics.json`` already covers every evaluation of ``state`` (so the plots are current too)."""
    path = ctx.cdir / "metrics.json"
    if not path.exists():
        return False
    try:
        metrics = read_json(path)
    except (OSError, ValueError):
        return False
    done = ctx.n_tasks if ctx.strategy.trains_jointly else sum(state.evaluated)
    return bool(metrics.get("complete")) and metrics.get("tasks_evaluated") == done


def joint_context(ctx: RunContext) -> RunContext:
    """The run seen as one task: every task's training frames pooled, ``steps_per_task x n_tasks`` steps.

    The step loop (:func:`~lerobot_anchors.train.steps.train_task`) then trains it like any task: one
    optimizer, one warm-up + cosine schedule over the whole run, uniform batches over the pool, mid-run
    checkpoints and resume (the checkpoint records task 0 of this one-task view).
    """
    from lerobot_anchors.samplers.strategies.joint import JOINT_TASK

    parts = [ctx.frames[t] for t in ctx.order]
    pooled = TaskFrames(
        name=JOINT_TASK,
        source=parts[0].source,
        train=np.concatenate([p.train for p in parts]),
        train_all=np.concatenate([p.train_all for p in parts]),
        heldout=np.concatenate([p.heldout for p in parts]),
        episodes=np.concatenate([p.episodes for p in parts]),
        num_episodes=sum(p.num_episodes for p in parts),
    )
    return dataclasses.replace(
        ctx, order=[JOINT_TASK], frames={JOINT_TASK: pooled}, steps_per_task=ctx.steps_per_task * ctx.n_tasks
    )


def _drive_joint(ctx: RunContext, resuming: bool) -> dict:
    """The joint reference: train once on every task's data, then evaluate every task.

    Progress uses the run's normal state file (tasks = the real tasks): ``trained`` and ``evaluated``
    turn true for every task at once, and the final success of task ``i`` is ``success[i][N - 1]`` (the
    policy after the whole run, as in the last column of a continual run's matrix).
    """
    from lerobot_anchors.samplers import Budget, BufferManifest
    from lerobot_anchors.train.buffers import manifest_path

    state = open_state(ctx, resuming)
    jctx = joint_context(ctx)
    total, last = jctx.steps_per_task, ctx.n_tasks - 1
    resume = find_resume_point(ctx.out, ctx.cfg.resume)
    if resume.checkpoint is not None:
        load_weights(ctx, resume.checkpoint)
        if resume.step_in_task >= total:
            state.trained = [True] * ctx.n_tasks
    if not state.trained[last]:
        manifest = BufferManifest.empty(
            sampler=ctx.cc.sampler, seed=ctx.seed, task_index=0, budget=Budget(0, "frames"), n_past=0
        )
        if ctx.is_main:
            manifest.save(manifest_path(jctx, 0))
        here = resume.checkpoint is not None and resume.step_in_task < total
        state.global_step = 0
        train_task(jctx, state, 0, manifest, None, resume if here else None)
        state.trained = [True] * ctx.n_tasks
        if ctx.is_main:
            state.save(state_path(ctx))
        ctx.accelerator.wait_for_everyone()
        maybe_crash("task_end", 0)
    state.global_step = total
    if not state.evaluated[last]:
        state = evaluate(ctx, state, last, out_dir=jctx.task_dir(0))
        maybe_crash("eval_end", 0)
    state.evaluated = [True] * ctx.n_tasks
    if ctx.is_main:
        state.save(state_path(ctx))
    return _finish(ctx, state)


def _log_final(ctx: RunContext, state: RunState) -> None:
    """The run's final metrics and plots to the experiment tracker (wandb on 0.6.1, trackio on 0.7)."""
    from lerobot_anchors import compat

    if ctx.tracker is None:
        return
    metrics = ctx.cdir / "metrics.json"
    if metrics.exists():
        scalars = {k: v for k, v in read_json(metrics).items() if isinstance(v, int | float) and not isinstance(v, bool)}
        ctx.tracker.log_dict({f"continual/{k}": v for k, v in scalars.items()}, state.global_step, mode="eval")
    plots = {p.stem: p for p in sorted((ctx.cdir / "plots").glob("*.png"))}
    compat.log_experiment_images(ctx.tracker, plots, state.global_step)
    compat.finish_experiment_logger(ctx.tracker)


def run_continual(cfg, accelerator=None, *, resuming: bool | None = None) -> dict:
    """Run a resolved continual config (see :func:`lerobot_anchors.train.entry.prepare_config`)."""
    ctx = build_context(cfg, accelerator)
    return run_context(ctx, cfg.resume if resuming is None else resuming)
