"""The run context: everything a continual run is made of, built once and passed explicitly.

Buffer building, mining, the step loop and results writing are plain functions of a :class:`RunContext`
(and the run's :class:`~lerobot_anchors.train.state.RunState`); none of them keeps state of its own, so
what a function reads and writes is visible in its signature.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_anchors.data.tasks import GlobalFrames
from lerobot_anchors.errors import ContinualConfigError, RunError
from lerobot_anchors.samplers.strategies.base import PolicyTools, ReplayStrategy
from lerobot_anchors.train.sources import Source, TaskFrames, build_task_frames, load_sources, resolve_tasks
from lerobot_anchors.utils import slugify

logger = logging.getLogger(__name__)

CONTINUAL_DIR = "continual"


@dataclasses.dataclass
class RunContext:
    """A continual run's configuration, data, policy and output locations (built by :func:`build_context`)."""

    cfg: Any  # ContinualTrainPipelineConfig, validated
    strategy: ReplayStrategy
    order: list[str]
    sources: list[Source]
    global_frames: GlobalFrames
    frames: dict[str, TaskFrames]
    steps_per_task: int
    seed: int
    out: Path
    accelerator: Any
    show_progress: bool
    env_tasks: dict | None = None
    lerobot_datasets: list = dataclasses.field(default_factory=list)
    data: Any = None  # ConcatWindowDataset (in memory) or torch ConcatDataset of LeRobotDatasets
    policy: Any = None  # prepared by accelerate
    preprocessor: Any = None
    postprocessor: Any = None
    tracker: Any = None  # experiment logger (wandb / trackio through compat), main process only
    buffer_source: Any = None  # a loaded --continual.buffer.source export, when given
    # How it is replayed (data.buffer_source.BufferReplay: mode "frames" or "provenance"), when given.
    buffer_replay: Any = None
    stop: Any = None  # a train.state.SafeStop while the run is driven, else None
    image_transforms: Any = None  # --dataset.image_transforms (training batches only)
    camera_keys: list = dataclasses.field(default_factory=list)
    data_setup_s: float = 0.0  # building ctx.data (camera decoding + cache on the in-memory path)
    prefetcher: Any = None  # data.loading.BatchPrefetcher of the streamed path, made by start_batches

    # -- derived ------------------------------------------------------------------------------------

    @property
    def cc(self):
        return self.cfg.continual

    @property
    def n_tasks(self) -> int:
        return len(self.order)

    @property
    def cdir(self) -> Path:
        return self.out / CONTINUAL_DIR

    @property
    def is_main(self) -> bool:
        return self.accelerator.is_main_process

    @property
    def unwrapped(self):
        from lerobot_anchors.train.peft import base_policy

        return base_policy(
            self.accelerator.unwrap_model(self.policy)
        )  # --peft.*: the policy in the PeftModel

    def task_dir(self, n: int) -> Path:
        return self.cdir / "tasks" / f"{n:02d}_{slugify(self.order[n])}"

    def batch_from_indices(self, indices) -> dict:
        """The LeRobot-preprocessed batch of these global frames (windows, padding masks, normalisation).

        Training batches (the :class:`~lerobot_anchors.data.loading.TrainIndices` that
        :meth:`start_batches` yields) get ``--dataset.image_transforms`` and, on the streamed path, come
        from the prefetching loader; any other indices (mining, held-out losses, a per-step replay
        selection) are read synchronously and unaugmented.
        """
        from lerobot_anchors.adapters.encode import uint8_images_to_float
        from lerobot_anchors.data.loading import TrainIndices, apply_image_transforms

        train = isinstance(indices, TrainIndices)
        batch = self.prefetcher.take(indices) if train and self.prefetcher is not None else None
        if batch is None:
            batch = self.batch_from_raw(indices)
            if train:
                batch = apply_image_transforms(batch, self.image_transforms, self.camera_keys)
        return self.preprocessor(uint8_images_to_float(batch))

    def batch_from_raw(self, indices) -> dict:
        """The collated batch of these global frames as the data serves them (before the preprocessor)."""
        data = self.data
        if hasattr(data, "get_batch"):  # in-memory windows: one vectorised gather
            return data.get_batch(list(indices))
        return torch.utils.data.default_collate([data[int(i)] for i in indices])

    def start_batches(self, sampler, plan=None, task_index: int = 0):
        """The hook before a task's step loop: ``sampler = ctx.start_batches(sampler, plan, n)``.

        Returns an iterable over the same index lists as ``sampler`` whose items mark training batches
        (augmented by :meth:`batch_from_indices`). On the streamed path (``--continual.in_memory=false``)
        with ``--num_workers`` > 0 it also starts reading this process's batches ahead in DataLoader
        workers. Strategies that choose replay per step (``plan.selects``, e.g. MIR) rebuild the index
        list in the loop, so their batches are read synchronously (and unaugmented).
        """
        from lerobot_anchors.data.loading import BatchPrefetcher, TrainBatches

        batches = [list(b) for b in sampler]
        selects = bool(getattr(plan, "selects", False))
        if not self.cc.in_memory and self.cfg.num_workers > 0 and not selects:
            if self.prefetcher is None:
                self.prefetcher = BatchPrefetcher(
                    self.data, self.cfg, self.image_transforms, self.camera_keys
                )
            world, rank = self.accelerator.num_processes, self.accelerator.process_index
            mine = [b for i, b in enumerate(batches) if i % world == rank]
            self.prefetcher.start(mine, seed=self.seed * 1000 + task_index)
        elif self.prefetcher is not None:
            self.prefetcher.close_iteration()
        return TrainBatches(sampler, batches)

    def past_data(self, n: int):
        """Every training frame of tasks ``0 .. n-1``, as the strategies see the past at boundary ``n``."""
        from lerobot_anchors.samplers import PastData

        if n == 0:
            return PastData.empty()
        idx, eps, tids = [], [], []
        for j in range(n):
            f = self.frames[self.order[j]]
            idx.append(f.train)
            eps.append(f.episodes)
            tids.append(np.full(len(f.train), j))
        return PastData(np.concatenate(idx), np.concatenate(eps), np.concatenate(tids))

    def policy_tools(self) -> PolicyTools:
        from lerobot_anchors.adapters import make_adapter

        return PolicyTools(make_adapter(self.unwrapped), self.unwrapped, self.batch_from_indices)


def _resolve_steps(cfg, frames: dict[str, TaskFrames], world: int) -> int:
    cc = cfg.continual
    if cc.epochs_per_task is None:
        return cc.steps_per_task
    # Same number of updates for every task: the mean task size sets the epoch length.
    mean_frames = np.mean([len(f.train_all) for f in frames.values()])
    per_step = cfg.batch_size * world * (1 - cc.replay_share)
    return max(1, math.ceil(cc.epochs_per_task * mean_frames / max(per_step, 1)))


def build_context(cfg, accelerator=None) -> RunContext:
    """Read the metadata, check tasks against data and env, build datasets and the policy.

    ``cfg`` must already be resolved (:func:`lerobot_anchors.train.entry.prepare_config`). Metadata
    checks come first, so a wrong task or env fails before any frame or weight is loaded. The Python API
    (:class:`lerobot_anchors.api.ContinualReplay`) runs the same two stages, :func:`new_context` and
    :func:`load_data`, with its own sources, a one-process accelerator and the user's policy.
    """
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import set_seed
    from lerobot.utils.utils import init_logging

    from lerobot_anchors import compat

    sources, global_frames = load_sources(cfg)
    from lerobot_anchors.stock_fields import check_stock_fields

    check_stock_fields(cfg, camera_keys=sources[0].meta.camera_keys)  # the rules that depend on the data
    order, where = resolve_tasks(cfg, sources)
    accelerator = accelerator or compat.make_accelerator(cfg)
    init_logging(accelerator=accelerator)
    is_main = accelerator.is_main_process
    ctx = new_context(
        cfg,
        sources,
        global_frames,
        order,
        where,
        accelerator,
        # Bars on an interactive terminal only: in log files (studies) they drown the log lines.
        show_progress=is_main and sys.stderr.isatty() and os.environ.get("TQDM_DISABLE") != "1",
    )
    stats = load_data(ctx)
    set_seed(ctx.seed, accelerator=accelerator)  # the initial weights, as in lerobot-train
    policy = make_policy(cfg=cfg.policy, ds_meta=sources[0].meta, rename_map=cfg.rename_map)
    from lerobot_anchors.train.peft import wrap_policy

    policy = wrap_policy(cfg, policy)  # --peft.*: LoRA, as stock lerobot-train wraps it
    ctx.preprocessor, ctx.postprocessor = make_pre_post_processors(policy_cfg=cfg.policy, dataset_stats=stats)
    accelerator.wait_for_everyone()
    ctx.policy = accelerator.prepare(policy)
    check_mining_memory(ctx)
    if is_main:
        ctx.tracker = compat.make_experiment_logger(cfg)
    return ctx


def new_context(
    cfg,
    sources: list[Source],
    global_frames: GlobalFrames,
    order: list[str],
    where: dict[str, int],
    accelerator: Any,
    *,
    show_progress: bool,
) -> RunContext:
    """The run's :class:`RunContext` before its data and policy: each task's frames, the training length,
    and every check that needs the task frames (:func:`~lerobot_anchors.train.preflight.preflight`).

    The one place a ``RunContext`` is made, for the CLI (:func:`build_context`) and the Python API alike,
    so both split tasks, seed and check boundaries the same way. ``order`` and ``where`` are
    :func:`~lerobot_anchors.train.sources.resolve_tasks`' result (resolved by the caller first, so a wrong
    task fails before an accelerator is made).
    """
    cc = cfg.continual
    drop_last = getattr(cfg.policy, "drop_n_last_frames", 0) or 0
    frames = build_task_frames(
        order, where, sources, cc.heldout_episodes, drop_last, episodes=cfg.dataset.episodes
    )
    steps_per_task = _resolve_steps(cfg, frames, accelerator.num_processes)
    cfg.steps = steps_per_task * len(order)  # what LeRobot's checkpoint names and train_config record

    ctx = RunContext(
        cfg=cfg,
        strategy=cc.strategy(),
        order=order,
        sources=sources,
        global_frames=global_frames,
        frames=frames,
        steps_per_task=steps_per_task,
        seed=cfg.seed if cfg.seed is not None else 0,
        out=Path(cfg.output_dir),
        accelerator=accelerator,
        show_progress=show_progress,
    )
    from lerobot_anchors.train.preflight import preflight

    preflight(ctx)  # budgets at every boundary, flags that would have no effect, env tasks (ctx.env_tasks)
    return ctx


def load_data(ctx: RunContext) -> Any:
    """Open the run's data into ``ctx`` (``--continual.buffer.source`` planned first, then
    :func:`~lerobot_anchors.data.loading.build_training_data`: the datasets, the in-memory windows and
    video cache, the image transforms) and return the dataset statistics a new preprocessor is made from."""
    cfg, cc = ctx.cfg, ctx.cc
    if cc.buffer.source:
        from lerobot_anchors.data.buffer_source import plan_replay
        from lerobot_anchors.data.export import load_buffer

        flag = f"--continual.buffer.source={cc.buffer.source}"
        try:
            ctx.buffer_source = load_buffer(cc.buffer.source)
        except FileNotFoundError as e:  # not on this machine with the hub offline, or the download failed
            raise RunError(f"{flag}: {e}") from e
        except ValueError as e:  # a dataset that is not a buffer, or a newer provenance version
            raise ContinualConfigError(f"{flag}: {e}") from e
        # frames or provenance (a resumed run keeps its own); frames: features checked, metadata only
        ctx.buffer_replay = plan_replay(
            cfg, ctx.sources, ctx.buffer_source, cdir=ctx.cdir, frames=ctx.global_frames
        )

    from lerobot_anchors.data.loading import build_training_data

    td = build_training_data(
        cfg, ctx.sources, ctx.frames, out_dir=ctx.out, progress=ctx.show_progress, buffer=ctx.buffer_replay
    )
    ctx.lerobot_datasets, ctx.data = td.lerobot_datasets, td.data
    if ctx.buffer_replay is not None:
        check_buffer_replay(ctx)  # a frames-mode buffer's batches look like the run's, before any training
    ctx.image_transforms, ctx.camera_keys, ctx.data_setup_s = td.image_transforms, td.camera_keys, td.setup_s
    return td.stats


def check_buffer_replay(ctx: RunContext) -> None:
    """Log and record how ``--continual.buffer.source`` is replayed; in frames mode, first compare one real
    batch of the export's selected frames with one of the run's own (keys, dtypes, shapes, image range)."""
    from lerobot_anchors.data.buffer_source import check_batches_match, write_record

    replay = ctx.buffer_replay
    if replay.frames and len(replay.loaded):
        own = ctx.frames[ctx.order[0]].train[:2]
        theirs = replay.global_indices()[:2]
        check_batches_match(ctx.batch_from_raw(own), ctx.batch_from_raw(theirs), replay.source)
    logger.info(
        "--continual.buffer.source=%s: %d frames replayed in %s mode (%s)%s.",
        replay.source,
        len(replay.loaded),
        replay.mode,
        replay.reason,
        ", as an extra data source from task 0 on, without the source dataset" if replay.frames else "",
    )
    if ctx.is_main:
        ctx.cdir.mkdir(parents=True, exist_ok=True)
        write_record(ctx.cdir, replay)


def check_mining_memory(ctx: RunContext) -> None:
    """With ``--continual.miner.memory_limit_gb``, every boundary's latents must fit: checked now, from the
    frame counts and the policy's latent size, not when the boundary is reached hours later."""
    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.anchors.memory import check_memory_limit

    mc = ctx.cc.miner
    if not mc.memory_limit_gb or not (
        ctx.strategy.needs_mining or mc.measure_concentration or mc.independent_concentration
    ):
        return
    dim = make_adapter(ctx.unwrapped).latent_dim
    for n in range(1, ctx.n_tasks):
        n_new = len(ctx.frames[ctx.order[n]].train)
        n_new = min(n_new, mc.max_frames) if mc.max_frames else n_new
        check_memory_limit(
            len(ctx.past_data(n)), n_new, dim, mc.memory_limit_gb, reference_size=mc.reference_size, k=mc.k
        )
