"""The step loop of one task: a fresh optimizer and per-task schedule, mixed current/replay batches through
LeRobot's ``update_policy``, mid-task and end-of-task checkpoints."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np

from lerobot_anchors import compat
from lerobot_anchors.errors import NonFiniteError
from lerobot_anchors.samplers.strategies.base import StepReplay
from lerobot_anchors.train.context import RunContext
from lerobot_anchors.train.state import (
    CKPT_STATE_FILE,
    ResumePoint,
    RunState,
    StopRequested,
    checkpoint_state,
    maybe_crash,
    relink_last,
    task_checkpoint_name,
)
from lerobot_anchors.utils import RngPurpose, atomic_write_json, task_seed

logger = logging.getLogger(__name__)


def optimizer_and_scheduler(ctx: RunContext):
    """A fresh optimizer and a per-task cosine schedule with warm-up (Appendix B.2)."""
    cfg = ctx.cfg
    optimizer = cfg.optimizer.build(
        ctx.unwrapped.get_optim_params() if cfg.use_policy_training_preset else ctx.policy.parameters()
    )
    scheduler = None
    if cfg.scheduler is not None:
        sched_cfg = cfg.scheduler
        changes = {}
        if hasattr(sched_cfg, "num_warmup_steps"):
            changes["num_warmup_steps"] = math.ceil(cfg.continual.warmup_share * ctx.steps_per_task)
        if hasattr(sched_cfg, "num_decay_steps"):
            changes["num_decay_steps"] = ctx.steps_per_task
        sched_cfg = dataclasses.replace(sched_cfg, **changes) if changes else sched_cfg
        scheduler = sched_cfg.build(optimizer, ctx.steps_per_task)
    return optimizer, scheduler


def save(ctx: RunContext, state: RunState, n: int, step_in_task: int, optimizer, scheduler, counts) -> None:
    """A normal LeRobot checkpoint plus the continual run's position in it."""
    from lerobot.common.train_utils import get_step_checkpoint_dir

    global_step = state.global_step + step_in_task
    ckpt = get_step_checkpoint_dir(ctx.out, ctx.cfg.steps, global_step)
    compat.save_checkpoint(
        ckpt,
        step=global_step,
        cfg=ctx.cfg,
        policy=ctx.accelerator.unwrap_model(ctx.policy),  # a PeftModel in --peft.* runs: LeRobot saves the adapter
        optimizer=optimizer,
        scheduler=scheduler,
        preprocessor=ctx.preprocessor,
        postprocessor=ctx.postprocessor,
        accelerator=ctx.accelerator,
    )
    if ctx.is_main:
        atomic_write_json(
            ckpt / "training_state" / CKPT_STATE_FILE,
            checkpoint_state(n, ctx.order[n], step_in_task, ctx.steps_per_task, global_step, counts),
        )
        relink_last(ckpt)  # atomic, unlike a remove-then-link
        if step_in_task == ctx.steps_per_task:  # a stable name for each finished task's checkpoint
            relink_last(ckpt, name=task_checkpoint_name(n, ctx.order[n]))
        from lerobot_anchors.train.hub import after_save

        after_save(ctx, ckpt, n, task_finished=step_in_task == ctx.steps_per_task)  # --*push*_to_hub
    ctx.accelerator.wait_for_everyone()


def train_task(ctx: RunContext, state: RunState, n: int, manifest, mining, resume: ResumePoint | None) -> None:
    """Train task ``n`` from ``resume`` (a checkpoint inside this task) or from its first step."""
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    from lerobot_anchors.samplers import ReplayBatchSampler
    from lerobot_anchors.train.buffers import write_buffer_stats

    cfg, cc, acc, strategy = ctx.cfg, ctx.cc, ctx.accelerator, ctx.strategy
    start_step = resume.step_in_task if resume is not None else 0
    optimizer, scheduler = optimizer_and_scheduler(ctx)
    if resume is not None:
        _, optimizer, scheduler = compat.load_training_state(
            resume.checkpoint, optimizer, scheduler, accelerator=acc
        )
    else:
        set_seed(task_seed(ctx.seed, n, RngPurpose.TRAIN_TORCH))
    optimizer, scheduler = acc.prepare(optimizer, scheduler) if scheduler else (acc.prepare(optimizer), None)

    frames = ctx.frames[ctx.order[n]]
    world, rank = acc.num_processes, acc.process_index
    replay = np.asarray(manifest.indices, dtype=np.int64)
    plan = strategy.replay_plan(cfg.batch_size, cc.replay_share, len(replay))
    tools = ctx.policy_tools() if plan.selects else None
    counts: dict[int, int] = dict(resume.replay_counts) if resume is not None else {}
    sampler = ReplayBatchSampler(
        frames.train,
        replay,
        plan.batch_size,
        plan.replay_share,
        seed=ctx.seed,
        task_index=n,
        num_batches=ctx.steps_per_task * world,
        start_batch=start_step * world,
    )
    sampler = ctx.start_batches(sampler, plan, n)  # training batches: image transforms + streamed prefetch
    meters = {
        "loss": AverageMeter("loss", ":.3f", reduction="mean"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f", reduction="max"),
        "dataloading_s": AverageMeter("data_s", ":.3f", reduction="max"),
    }
    tracker = compat.metrics_tracker(
        cfg.batch_size, len(frames.train_all), frames.num_episodes, meters, initial_step=start_step, accelerator=acc
    )
    step = start_step
    bar = tqdm(
        total=ctx.steps_per_task,
        initial=start_step,
        desc=f"task {n} {ctx.order[n][:30]}",
        unit="step",
        disable=not ctx.show_progress,
        leave=False,
    )
    ctx.policy.train()
    for b, indices in enumerate(sampler):
        if b % world != rank:
            continue
        t0 = time.perf_counter()
        if plan.selects:
            arr = np.asarray(indices, dtype=np.int64)
            current, candidates = arr[: plan.n_current], arr[plan.n_current :]
            chosen = strategy.select_replay(
                StepReplay(
                    task_index=n,
                    batch_index=b,
                    seed=ctx.seed,
                    current=current,
                    candidates=candidates,
                    n_select=plan.n_replay,
                    lr=float(optimizer.param_groups[0]["lr"]),
                    tools=tools,
                )
            )
            indices = [*current.tolist(), *np.asarray(chosen, dtype=np.int64).tolist()]
        batch = ctx.batch_from_indices(indices)
        tracker.dataloading_s = time.perf_counter() - t0
        if len(replay):  # replay frames are the batch's non-current-task frames
            arr = np.asarray(indices, dtype=np.int64)
            for g in arr[~np.isin(arr, frames.train)]:
                counts[int(g)] = counts.get(int(g), 0) + 1
        tracker, _ = update_policy(
            tracker,
            ctx.policy,
            batch,
            optimizer,
            cfg.optimizer.grad_clip_norm,
            accelerator=acc,
            lr_scheduler=scheduler,
        )
        check_finite_step(tracker, n, step + 1, b, indices)
        step += 1
        tracker.step()
        bar.update(1)
        if cfg.log_freq > 0 and step % cfg.log_freq == 0:
            tracker.reduce_across_ranks()
            if ctx.is_main:
                logging.info("task %d %s", n, tracker)
                if ctx.tracker:
                    ctx.tracker.log_dict({**tracker.to_dict(), "task_index": n}, state.global_step + step)
            tracker.reset_averages()
        if step < ctx.steps_per_task and cc.save_freq > 0 and step % cc.save_freq == 0:
            save(ctx, state, n, step, optimizer, scheduler, counts)
        maybe_crash("step", state.global_step + step)
        if step < ctx.steps_per_task and ctx.stop is not None and ctx.stop.requested(acc):
            save(ctx, state, n, step, optimizer, scheduler, counts)
            bar.close()
            raise StopRequested(ctx.stop.signum or 15, f"task {n} ({ctx.order[n]}), step {step} of {ctx.steps_per_task}")
    bar.close()
    if ctx.is_main and len(replay):
        replayed = np.array([counts.get(int(g), 0) for g in replay], dtype=np.int64)
        atomic_write_json(ctx.task_dir(n) / "replay_counts.json", {"indices": replay, "counts": replayed})
        if mining is not None and strategy.concentration_from_replay_counts:
            write_buffer_stats(ctx, n, manifest, ctx.past_data(n), mining, sample_counts=replayed)
    save(ctx, state, n, ctx.steps_per_task, optimizer, scheduler, counts)
    state.global_step += ctx.steps_per_task
    state.trained[n] = True


def check_finite_step(tracker, n: int, step: int, batch_index: int, indices) -> None:
    """Stop at the first non-finite loss or gradient norm: the weights are no longer trustworthy, so no
    checkpoint is written from them (the last one on disk is from before)."""
    loss, grad = float(tracker.loss.val), float(tracker.grad_norm.val)
    if not (math.isfinite(loss) and math.isfinite(grad)):
        raise NonFiniteError(
            f"task {n}, step {step} (batch {batch_index}): loss {loss} / grad norm {grad} is not finite; the "
            f"run stopped without checkpointing these weights. The batch held frames {list(indices)[:8]}...; "
            "check those frames, or lower the learning rate (--policy.optimizer_lr), then resume with "
            "--resume=true from the last checkpoint."
        )


def load_weights(ctx: RunContext, ckpt: Path) -> None:
    """Resume: the weights of checkpoint ``ckpt`` (the LoRA adapter of a ``--peft.*`` run, whose base
    weights are the frozen ``--policy.path`` ones), then the Hub pushes the stopped run left undone."""
    from safetensors.torch import load_file

    from lerobot_anchors.train import hub, peft

    pretrained = ckpt / "pretrained_model"
    if peft.has_adapter(pretrained):
        peft.load_adapter_weights(ctx.accelerator.unwrap_model(ctx.policy), pretrained)
    else:
        weights = load_file(str(pretrained / "model.safetensors"))
        _, unexpected = ctx.unwrapped.load_state_dict(weights, strict=False)
        if unexpected:
            raise RuntimeError(f"checkpoint {ckpt} has unexpected weights {unexpected[:5]}")
    logging.info("Resumed weights from %s", ckpt)
    hub.retry_pending(ctx)
