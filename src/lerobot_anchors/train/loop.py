"""The continual trainer: tasks in sequence, a replay buffer per task boundary, evaluation after each task.

Per task ``n`` of the training order:

1. build the replay buffer with the configured sampler; mining samplers mine Memory Anchors with the
   policy *as it stands before task n* (pi^{n-1});
2. train ``steps_per_task`` updates on batches mixing the current task and the buffer, with a fresh
   optimizer and a per-task cosine schedule with warm-up (Appendix B.2), through LeRobot's
   ``update_policy``;
3. save a normal LeRobot checkpoint (``lerobot-eval --policy.path=.../pretrained_model`` loads it);
4. evaluate every task seen so far in the LeRobot env and fill the success and held-out loss matrices.

Resume: progress lives in ``<output_dir>/continual/state.json`` (atomic writes) and in each
checkpoint's ``training_state/continual_state.json``. Finished tasks and finished evaluations are never
redone; a task interrupted mid-way restarts from its last checkpoint with the same buffer (read back
from its manifest), the same batch sequence (a pure function of (seed, task, batch)) and the RNG state
LeRobot saved with the checkpoint. Every task starts from an RNG reseeded with (seed, task), and
evaluation/mining run in forked RNG contexts, so where a run was interrupted does not matter.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_anchors.config import ContinualConfigError, validate_tasks_against_dataset
from lerobot_anchors.train.buffers import BufferBuilding
from lerobot_anchors.train.mining import AnchorMining
from lerobot_anchors.utils import atomic_write_json, read_json, slugify, task_seed

logger = logging.getLogger(__name__)

CONTINUAL_DIR = "continual"
STATE_FILE = "state.json"
CKPT_STATE_FILE = "continual_state.json"
# Test hook: ``LEROBOT_ANCHORS_CRASH_AT=task_end:<n>`` or ``step:<global step>`` kills the process
# (os._exit, no cleanup) right after that point's checkpoint is written, like a real crash.
CRASH_ENV = "LEROBOT_ANCHORS_CRASH_AT"


def _maybe_crash(kind: str, value: int) -> None:
    spec = os.environ.get(CRASH_ENV, "")
    if spec and spec == f"{kind}:{value}":
        logging.getLogger(__name__).warning("%s=%s: simulating a crash", CRASH_ENV, spec)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(17)


# ----------------------------------------------------------------------------------------------------
# Sources and task frames
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Source:
    repo_id: str
    root: Path | None
    meta: Any  # LeRobotDatasetMetadata
    frame_offset: int
    episode_offset: int


@dataclasses.dataclass
class TaskFrames:
    """Global frame indices of one task (training frames usable as batch anchors, held-out frames)."""

    name: str
    source: int
    train: np.ndarray
    train_all: np.ndarray  # every training frame, including the last ones of each episode
    heldout: np.ndarray
    episodes: np.ndarray  # global episode id per ``train`` frame
    num_episodes: int


def _parse_source(entry: str) -> tuple[str, Path | None]:
    if "@" in entry:
        repo_id, root = entry.split("@", 1)
        return repo_id, Path(root)
    return entry, None


def load_sources(cfg) -> list[Source]:
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_anchors.data.tasks import check_same_features

    entries = [(cfg.dataset.repo_id, Path(cfg.dataset.root) if cfg.dataset.root else None)]
    entries += [_parse_source(e) for e in cfg.continual.datasets]
    sources: list[Source] = []
    frame_offset = episode_offset = 0
    for repo_id, root in entries:
        try:
            meta = LeRobotDatasetMetadata(repo_id, root=root, revision=cfg.dataset.revision)
        except Exception as e:  # noqa: BLE001 - re-raised with the flag to fix
            raise ContinualConfigError(
                f"Could not read dataset '{repo_id}' (root={root}): {e}. Check --dataset.repo_id/--dataset.root "
                "or the --continual.datasets entries (repo_id@root)."
            ) from e
        sources.append(Source(repo_id, root, meta, frame_offset, episode_offset))
        frame_offset += meta.total_frames
        episode_offset += meta.total_episodes
    if len(sources) > 1:
        try:
            check_same_features({f"{s.repo_id}": s.meta for s in sources})
        except ValueError as e:  # a flag to fix, not a crash: say which datasets
            raise ContinualConfigError(f"--dataset.repo_id / --continual.datasets: {e}") from e
    return sources


def resolve_tasks(cfg, sources: list[Source]) -> tuple[list[str], dict[str, int]]:
    """The training order and, for each task, which source holds it."""
    from lerobot_anchors.data.tasks import task_order

    where: dict[str, int] = {}
    for pos, s in enumerate(sources):
        for task in s.meta.tasks.index:
            if task in where:
                raise ContinualConfigError(
                    f"Task '{task}' is in both '{sources[where[task]].repo_id}' and '{s.repo_id}'; task strings "
                    "must be unique across --dataset.repo_id and --continual.datasets."
                )
            where[task] = pos
    tasks = list(cfg.continual.tasks) or list(where)
    validate_tasks_against_dataset(tasks, list(where), ", ".join(s.repo_id for s in sources))
    return task_order(tasks, cfg.continual.order_seed), where


def build_task_frames(
    tasks: list[str], where: dict[str, int], sources: list[Source], heldout: int, drop_last: int
) -> dict[str, TaskFrames]:
    from lerobot_anchors.data.tasks import split_by_task

    out: dict[str, TaskFrames] = {}
    for pos, s in enumerate(sources):
        mine = [t for t in tasks if where[t] == pos]
        if not mine:
            continue
        split = split_by_task(s.meta, mine, heldout)
        ep_from = np.asarray(s.meta.episodes["dataset_from_index"], dtype=np.int64)
        ep_to = np.asarray(s.meta.episodes["dataset_to_index"], dtype=np.int64)
        for t in mine:
            eps = np.asarray(split.train_episodes(t), dtype=np.int64)
            frames, frame_eps, all_frames = [], [], []
            for e in eps:
                lo, hi = int(ep_from[e]), int(ep_to[e])
                all_frames.append(np.arange(lo, hi))
                keep = np.arange(lo, max(lo + 1, hi - drop_last))
                frames.append(keep)
                frame_eps.append(np.full(len(keep), e))
            out[t] = TaskFrames(
                name=t,
                source=pos,
                train=np.concatenate(frames) + s.frame_offset,
                train_all=np.concatenate(all_frames) + s.frame_offset,
                heldout=np.asarray(split.heldout_frames(t), dtype=np.int64) + s.frame_offset,
                episodes=np.concatenate(frame_eps) + s.episode_offset,
                num_episodes=len(eps),
            )
    return out


# ----------------------------------------------------------------------------------------------------
# Progress state
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class RunState:
    """What has been finished. Written atomically after every finished piece of work."""

    tasks: list[str]
    trained: list[bool]
    evaluated: list[bool]
    success: list[list[float | None]]
    loss: list[list[float | None]]
    global_step: int = 0

    @classmethod
    def fresh(cls, tasks: list[str]) -> RunState:
        n = len(tasks)
        return cls(
            tasks=list(tasks),
            trained=[False] * n,
            evaluated=[False] * n,
            success=[[None] * n for _ in range(n)],
            loss=[[None] * n for _ in range(n)],
        )

    def save(self, path: Path) -> None:
        atomic_write_json(path, dataclasses.asdict(self))

    @classmethod
    def load(cls, path: Path) -> RunState:
        return cls(**read_json(path))

    def matrix(self, which: str) -> np.ndarray:
        rows = getattr(self, which)
        return np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=float)


# ----------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------


def _make_accelerator(cfg):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    return Accelerator(
        step_scheduler_with_optimizer=False,
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        cpu=cfg.policy.device == "cpu",
    )


def _inject_resume_config_path(cfg) -> None:
    """``--resume=true --output_dir=D`` without ``--config_path``: resume from ``D/checkpoints/last``."""
    from lerobot.configs import parser

    if not cfg.resume or parser.parse_arg("config_path"):
        return
    if cfg.output_dir is None:
        raise ContinualConfigError(
            "--resume=true needs --output_dir=<the run's directory> (or --config_path)."
        )
    last = Path(cfg.output_dir) / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.is_file():
        sys.argv.append(f"--config_path={last}")


class ContinualRun(BufferBuilding, AnchorMining):
    def __init__(self, cfg, accelerator=None):
        from lerobot.utils.utils import init_logging

        self.cfg = cfg
        cc = cfg.continual
        cc.validate()  # values first: fail before touching any data
        if cfg.resume:
            _inject_resume_config_path(cfg)
        # ``--resume`` of a run killed before its first checkpoint: only state.json (if anything) exists.
        self._resume_without_checkpoint = bool(
            cfg.resume and cfg.output_dir and not (Path(cfg.output_dir) / "checkpoints" / "last").exists()
        )
        if self._resume_without_checkpoint:
            cfg.resume = False  # LeRobot's validate() would insist on a checkpoint to resume from
            out_dir = Path(cfg.output_dir)
            # ... and would refuse the existing output dir of a non-resumed run: validate a stand-in path.
            cfg.output_dir = out_dir.with_name(out_dir.name + ".validate-placeholder")
            try:
                cfg.validate()
            finally:
                cfg.output_dir = out_dir
        else:
            cfg.validate()
        if cfg.optimizer is None and cfg.use_policy_training_preset:
            cfg.optimizer = cfg.trainable_config.get_optimizer_preset()
            cfg.scheduler = cfg.trainable_config.get_scheduler_preset()
        if cfg.env is None and cc.eval.enable:
            raise ContinualConfigError(
                "--continual.eval.enable=true (the default) needs an env to evaluate in: pass --env.type=... "
                "(e.g. fetch_goals) or --continual.eval.enable=false."
            )

        self.sources = load_sources(cfg)
        self.order, self.where = resolve_tasks(cfg, self.sources)
        self.accelerator = accelerator or _make_accelerator(cfg)
        init_logging(accelerator=self.accelerator)
        self.is_main = self.accelerator.is_main_process
        # Bars on an interactive terminal only: in log files (studies) they drown the log lines.
        self.show_progress = self.is_main and sys.stderr.isatty() and os.environ.get("TQDM_DISABLE") != "1"
        self.out = Path(cfg.output_dir)
        self.cdir = self.out / CONTINUAL_DIR
        self.seed = cfg.seed if cfg.seed is not None else 0
        self.n_tasks = len(self.order)
        self.steps_per_task = cfg.continual.steps_per_task  # epochs_per_task is resolved in setup()

    # -- set-up -------------------------------------------------------------------------------------

    def setup(self) -> None:
        from lerobot.datasets import LeRobotDataset
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.policies import make_policy, make_pre_post_processors

        cfg, cc = self.cfg, self.cfg.continual
        meta0 = self.sources[0].meta
        drop_last = getattr(cfg.policy, "drop_n_last_frames", 0) or 0
        self.frames = build_task_frames(self.order, self.where, self.sources, cc.heldout_episodes, drop_last)
        if cc.epochs_per_task is not None:
            # Same number of updates for every task: the mean task size sets the epoch length.
            mean_frames = np.mean([len(f.train_all) for f in self.frames.values()])
            per_step = cfg.batch_size * self.accelerator.num_processes * (1 - cc.replay_share)
            self.steps_per_task = max(1, math.ceil(cc.epochs_per_task * mean_frames / max(per_step, 1)))
        cfg.steps = self.steps_per_task * self.n_tasks

        # Env task mapping first: a mismatch must fail before any training.
        self.env_tasks = None
        if cc.eval.enable and self.is_main:
            from lerobot_anchors.eval.rollout import discover_env_tasks, match_tasks_to_env

            self.env_tasks = match_tasks_to_env(self.order, discover_env_tasks(cfg.env), cfg.env.type)

        delta_ts = resolve_delta_timestamps(cfg.policy, meta0)
        datasets = []
        for s in self.sources:
            datasets.append(
                LeRobotDataset(
                    s.repo_id,
                    root=s.root,
                    delta_timestamps=delta_ts,
                    revision=cfg.dataset.revision,
                    video_backend=cfg.dataset.video_backend or "pyav",
                    tolerance_s=cfg.tolerance_s,
                )
            )
        self.lerobot_datasets = datasets
        if cc.in_memory:
            from lerobot_anchors.data.windows import ConcatWindowDataset

            self.data = ConcatWindowDataset(datasets)
        else:
            self.data = torch.utils.data.ConcatDataset(datasets)

        stats = meta0.stats
        if len(self.sources) > 1:
            from lerobot.datasets.compute_stats import aggregate_stats

            stats = aggregate_stats([s.meta.stats for s in self.sources])
        from lerobot.utils.random_utils import set_seed

        set_seed(self.seed, accelerator=self.accelerator)  # the initial weights, as in lerobot-train
        self.policy = make_policy(cfg=cfg.policy, ds_meta=meta0, rename_map=cfg.rename_map)
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=cfg.policy, dataset_stats=stats
        )
        self.accelerator.wait_for_everyone()
        self.policy = self.accelerator.prepare(self.policy)

        self.state_path = self.cdir / STATE_FILE
        if (self.cfg.resume or self._resume_without_checkpoint) and self.state_path.exists():
            self.state = RunState.load(self.state_path)
            if self.state.tasks != self.order:
                raise ContinualConfigError(
                    f"--resume: the run in {self.out} trained tasks {self.state.tasks}, but this command asks "
                    f"for {self.order}; pass the same --continual.tasks / --continual.order_seed."
                )
        else:
            self.state = RunState.fresh(self.order)
        self.wandb = None
        if self.is_main and cfg.wandb.enable and cfg.wandb.project:
            from lerobot.common.wandb_utils import WandBLogger

            self.wandb = WandBLogger(cfg)
        if self.is_main:
            self.cdir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.cdir / "config.json", cfg.to_dict())
            self.state.save(self.state_path)
            logging.info(
                "Continual run: %d tasks %s, sampler=%s, %d steps/task, output %s",
                self.n_tasks,
                self.order,
                cc.sampler,
                self.steps_per_task,
                self.out,
            )

    # -- helpers ------------------------------------------------------------------------------------

    def task_dir(self, n: int) -> Path:
        return self.cdir / "tasks" / f"{n:02d}_{slugify(self.order[n])}"

    @property
    def unwrapped(self):
        return self.accelerator.unwrap_model(self.policy)

    def batch_from_indices(self, indices) -> dict:
        if hasattr(self.data, "get_batch"):
            batch = self.data.get_batch(list(indices))
        else:
            batch = torch.utils.data.default_collate([self.data[int(i)] for i in indices])
        from lerobot_anchors.adapters.encode import uint8_images_to_float

        return self.preprocessor(uint8_images_to_float(batch))

    def past_data(self, n: int):
        from lerobot_anchors.samplers import PastData

        idx, eps, tids = [], [], []
        for j in range(n):
            f = self.frames[self.order[j]]
            idx.append(f.train)
            eps.append(f.episodes)
            tids.append(np.full(len(f.train), j))
        return PastData(np.concatenate(idx), np.concatenate(eps), np.concatenate(tids))

    # -- training -----------------------------------------------------------------------------------

    def _optimizer_and_scheduler(self):
        cfg = self.cfg
        optimizer = cfg.optimizer.build(
            self.unwrapped.get_optim_params() if cfg.use_policy_training_preset else self.policy.parameters()
        )
        scheduler = None
        if cfg.scheduler is not None:
            sched_cfg = cfg.scheduler
            changes = {}
            if hasattr(sched_cfg, "num_warmup_steps"):
                changes["num_warmup_steps"] = math.ceil(cfg.continual.warmup_share * self.steps_per_task)
            if hasattr(sched_cfg, "num_decay_steps"):
                changes["num_decay_steps"] = self.steps_per_task
            sched_cfg = dataclasses.replace(sched_cfg, **changes) if changes else sched_cfg
            scheduler = sched_cfg.build(optimizer, self.steps_per_task)
        return optimizer, scheduler

    def train_task(self, n: int, manifest, resume_ckpt: Path | None, start_step: int) -> None:
        from lerobot.common.train_utils import load_training_state
        from lerobot.scripts.lerobot_train import update_policy
        from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
        from lerobot.utils.random_utils import set_seed
        from tqdm import tqdm

        from lerobot_anchors.samplers import ReplayBatchSampler

        cfg, cc = self.cfg, self.cfg.continual
        acc = self.accelerator
        optimizer, scheduler = self._optimizer_and_scheduler()
        if resume_ckpt is not None:
            start_step_ckpt, optimizer, scheduler = load_training_state(resume_ckpt, optimizer, scheduler)
        else:
            set_seed(task_seed(self.seed, n, 1))
        optimizer, scheduler = (
            acc.prepare(optimizer, scheduler) if scheduler else (acc.prepare(optimizer), None)
        )

        frames = self.frames[self.order[n]]
        world, rank = acc.num_processes, acc.process_index
        replay = np.asarray(manifest.indices, dtype=np.int64)
        batch_size, share = cfg.batch_size, cc.replay_share
        mir = cc.sampler == "mir" and len(replay) > 0
        if mir:
            # Draw C candidates per replay slot; MIR keeps the most interfered of them (see baselines).
            n_replay = int(np.floor(share * batch_size + 0.5))
            n_current = batch_size - n_replay
            n_cand = min(n_replay * cc.mir_candidates, len(replay))
            batch_size, share = n_current + n_cand, n_cand / (n_current + n_cand)
        self._replay_counts = self._load_replay_counts(resume_ckpt) if resume_ckpt is not None else {}
        sampler = ReplayBatchSampler(
            frames.train,
            replay,
            batch_size,
            share,
            seed=self.seed,
            task_index=n,
            num_batches=self.steps_per_task * world,
            start_batch=start_step * world,
        )
        meters = {
            "loss": AverageMeter("loss", ":.3f", reduction="mean"),
            "grad_norm": AverageMeter("grdn", ":.3f"),
            "lr": AverageMeter("lr", ":0.1e"),
            "update_s": AverageMeter("updt_s", ":.3f", reduction="max"),
            "dataloading_s": AverageMeter("data_s", ":.3f", reduction="max"),
        }
        tracker = MetricsTracker(
            cfg.batch_size,
            len(frames.train_all),
            frames.num_episodes,
            meters,
            initial_step=start_step,
            accelerator=acc,
        )
        step = start_step
        bar = tqdm(
            total=self.steps_per_task,
            initial=start_step,
            desc=f"task {n} {self.order[n][:30]}",
            unit="step",
            disable=not self.show_progress,
            leave=False,
        )
        self.policy.train()
        it = iter(sampler)
        for b, indices in enumerate(it):
            if b % world != rank:
                continue
            t0 = time.perf_counter()
            if mir:
                indices = self._mir_indices(n, b, indices, n_current, n_replay, optimizer)
            batch = self.batch_from_indices(indices)
            tracker.dataloading_s = time.perf_counter() - t0
            if len(replay):  # replay frames are the batch's non-current-task frames
                arr = np.asarray(indices, dtype=np.int64)
                for g in arr[~np.isin(arr, frames.train)]:
                    self._replay_counts[int(g)] = self._replay_counts.get(int(g), 0) + 1
            tracker, _ = update_policy(
                tracker,
                self.policy,
                batch,
                optimizer,
                cfg.optimizer.grad_clip_norm,
                accelerator=acc,
                lr_scheduler=scheduler,
            )
            step += 1
            tracker.step()
            bar.update(1)
            if cfg.log_freq > 0 and step % cfg.log_freq == 0:
                tracker.reduce_across_ranks()
                if self.is_main:
                    logging.info("task %d %s", n, tracker)
                    if self.wandb:
                        self.wandb.log_dict(
                            {**tracker.to_dict(), "task_index": n}, self.state.global_step + step
                        )
                tracker.reset_averages()
            if step < self.steps_per_task and cc.save_freq > 0 and step % cc.save_freq == 0:
                self.save(n, step, optimizer, scheduler)
                _maybe_crash("step", self.state.global_step + step)
        bar.close()
        if self.is_main and len(replay):
            counts = np.array([self._replay_counts.get(int(g), 0) for g in replay], dtype=np.int64)
            atomic_write_json(self.task_dir(n) / "replay_counts.json", {"indices": replay, "counts": counts})
            mining = getattr(self, "_mining", {}).get(n)
            if mining is not None and cc.sampler == "mir":
                self._write_buffer_stats(n, manifest, self.past_data(n), mining, sample_counts=counts)
        self.save(n, self.steps_per_task, optimizer, scheduler)
        self.state.global_step += self.steps_per_task
        self.state.trained[n] = True
        if self.is_main:
            self.state.save(self.state_path)
        acc.wait_for_everyone()

    def _mir_indices(self, n: int, b: int, indices, n_current: int, n_replay: int, optimizer) -> list[int]:
        from lerobot_anchors.adapters import make_adapter
        from lerobot_anchors.train.baselines import mir_select

        indices = np.asarray(indices, dtype=np.int64)
        current, candidates = indices[:n_current], indices[n_current:]
        pos = mir_select(
            make_adapter(self.unwrapped),
            self.unwrapped,
            self.batch_from_indices(current),
            self.batch_from_indices(candidates),
            candidates,
            n_select=n_replay,
            lr=float(optimizer.param_groups[0]["lr"]),
            seed=task_seed(self.seed, n, 20 + b),
        )
        return [*current.tolist(), *candidates[pos].tolist()]

    def _load_replay_counts(self, ckpt: Path | None) -> dict[int, int]:
        try:
            info = read_json(ckpt / "training_state" / CKPT_STATE_FILE)
        except (OSError, ValueError, TypeError):
            return {}
        return {int(k): int(v) for k, v in info.get("replay_counts", [])}

    def save(self, n: int, step_in_task: int, optimizer, scheduler) -> None:
        from lerobot.common.train_utils import (
            get_step_checkpoint_dir,
            save_checkpoint,
            update_last_checkpoint,
        )

        global_step = self.state.global_step + step_in_task
        if self.is_main:
            ckpt = get_step_checkpoint_dir(self.out, self.cfg.steps, global_step)
            save_checkpoint(
                checkpoint_dir=ckpt,
                step=global_step,
                cfg=self.cfg,
                policy=self.unwrapped,
                optimizer=optimizer,
                scheduler=scheduler,
                preprocessor=self.preprocessor,
                postprocessor=self.postprocessor,
                num_processes=self.accelerator.num_processes,
                batch_size=self.cfg.batch_size,
            )
            atomic_write_json(
                ckpt / "training_state" / CKPT_STATE_FILE,
                {
                    "task_index": n,
                    "task": self.order[n],
                    "step_in_task": step_in_task,
                    "replay_counts": sorted(getattr(self, "_replay_counts", {}).items()),
                    "steps_per_task": self.steps_per_task,
                    "global_step": global_step,
                },
            )
            update_last_checkpoint(ckpt)
        self.accelerator.wait_for_everyone()

    # -- evaluation ---------------------------------------------------------------------------------

    def evaluate(self, n: int) -> None:
        cc = self.cfg.continual
        seen = self.order if cc.eval.all_tasks else self.order[: n + 1]
        if self.is_main:
            results: dict[str, Any] = {"after_task": n, "task": self.order[n]}
            if cc.eval.enable:
                from lerobot_anchors.eval.rollout import evaluate_tasks

                t0 = time.perf_counter()
                succ = evaluate_tasks(
                    self.unwrapped,
                    self.cfg.env,
                    self.cfg.policy,
                    list(seen),
                    self.env_tasks,
                    preprocessor=self.preprocessor,
                    postprocessor=self.postprocessor,
                    n_episodes=cc.eval.n_episodes,
                    batch_size=cc.eval.batch_size,
                    seed=cc.eval.seed,
                )
                for task, r in succ.items():
                    self.state.success[self.order.index(task)][n] = r["success"]
                results["success"] = succ
                results["eval_s"] = time.perf_counter() - t0
                logging.info(
                    "after task %d: success %s", n, {t[:25]: round(r["success"], 3) for t, r in succ.items()}
                )
            if cc.eval.heldout_loss:
                losses = self.heldout_losses(seen)
                for task, v in losses.items():
                    self.state.loss[self.order.index(task)][n] = v
                results["heldout_loss"] = losses
            atomic_write_json(self.task_dir(n) / "eval.json", results)
            if self.wandb:
                log = {f"success/{t}": r["success"] for t, r in results.get("success", {}).items()}
                log.update({f"heldout_loss/{t}": v for t, v in results.get("heldout_loss", {}).items()})
                self.wandb.log_dict({**log, "after_task": n}, self.state.global_step, mode="eval")
            self.state.evaluated[n] = True
            self.state.save(self.state_path)
            self.write_results()
        self.accelerator.wait_for_everyone()
        if not self.is_main:
            self.state = RunState.load(self.state_path)

    def heldout_losses(self, tasks, max_frames: int = 512) -> dict[str, float]:
        from lerobot.utils.random_utils import seeded_context

        policy = self.unwrapped
        was_training = policy.training
        policy.eval()
        out = {}
        with seeded_context(task_seed(self.seed, 0, 9)), torch.no_grad():
            for task in tasks:
                idx = self.frames[task].heldout[:max_frames]
                if len(idx) == 0:
                    continue
                total, count = 0.0, 0
                for start in range(0, len(idx), self.cfg.batch_size):
                    chunk = idx[start : start + self.cfg.batch_size]
                    loss, _ = policy.forward(self.batch_from_indices(chunk))
                    total += float(loss) * len(chunk)
                    count += len(chunk)
                out[task] = total / count
        policy.train(was_training)
        return out

    # -- results ------------------------------------------------------------------------------------

    def write_results(self) -> None:
        from lerobot_anchors.eval.metrics import all_metrics
        from lerobot_anchors.eval.plots import plot_delta_histogram, plot_success_matrix, plot_task_curves

        c = self.state.matrix("success")
        done = sum(self.state.evaluated)
        atomic_write_json(self.cdir / "success_matrix.json", {"tasks": self.order, "matrix": c})
        atomic_write_json(
            self.cdir / "loss_matrix.json", {"tasks": self.order, "matrix": self.state.matrix("loss")}
        )
        if done == 0:
            return
        sub = c[:done, :done]
        metrics = {"tasks_evaluated": done, "complete": done == self.n_tasks}
        if self.cfg.continual.eval.enable and not np.isnan(np.diag(sub)).any():
            metrics.update(all_metrics(sub, self.order[:done]))
        concs = []
        for n in range(1, done):
            stats = self.task_dir(n) / "buffer_stats.json"
            if stats.exists():
                concs.append(read_json(stats)["anchor_concentration"])
        if concs:
            metrics["anchor_concentration_per_task"] = concs
            metrics["anchor_concentration"] = float(np.nanmean([np.nan if c is None else c for c in concs]))
        atomic_write_json(self.cdir / "metrics.json", metrics)
        plots = self.cdir / "plots"
        try:
            if self.cfg.continual.eval.enable:
                plot_success_matrix(
                    c,
                    self.order,
                    plots / "success_matrix.png",
                    title=f"{self.cfg.continual.sampler}: success c[i, j]",
                )
                plot_task_curves(c, self.order, plots / "task_curves.png")
                if done > 1:
                    plot_delta_histogram(sub, plots / "delta_histogram.png")
        except Exception:  # noqa: BLE001
            logger.exception("plotting failed")

    # -- driver -------------------------------------------------------------------------------------

    def resume_point(self) -> tuple[Path | None, int | None, int]:
        """(checkpoint to load, task it belongs to, step within that task)."""
        last = self.out / "checkpoints" / "last"
        if not self.cfg.resume or not last.exists():
            return None, None, 0
        info = read_json(last / "training_state" / CKPT_STATE_FILE)
        return last.resolve(), int(info["task_index"]), int(info["step_in_task"])

    def run(self) -> dict:
        self.setup()
        ckpt, ckpt_task, ckpt_step = self.resume_point()
        if ckpt is not None:
            self._load_weights(ckpt)
            # Global step = steps of the tasks before the checkpoint's task.
            self.state.global_step = ckpt_task * self.steps_per_task + (
                self.steps_per_task if self.state.trained[ckpt_task] else 0
            )
            if ckpt_step >= self.steps_per_task:
                self.state.trained[ckpt_task] = True
                self.state.global_step = (ckpt_task + 1) * self.steps_per_task
        manifest = None
        for n in range(self.n_tasks):
            if self.state.trained[n] and self.state.evaluated[n]:
                manifest = self._load_manifest(n)
                continue
            if not self.state.trained[n]:
                manifest = self.build_buffer(n, manifest)
                resume_here = ckpt is not None and ckpt_task == n and ckpt_step < self.steps_per_task
                if resume_here:
                    self.state.global_step = n * self.steps_per_task
                self.train_task(n, manifest, ckpt if resume_here else None, ckpt_step if resume_here else 0)
                _maybe_crash("task_end", n)
            else:
                manifest = self._load_manifest(n)
            self.evaluate(n)
            _maybe_crash("eval_end", n)
        if self.is_main:
            self.write_results()
            logging.info("Continual run finished: %s", self.cdir)
        self.accelerator.wait_for_everyone()
        self.accelerator.end_training()
        return read_json(self.cdir / "metrics.json") if (self.cdir / "metrics.json").exists() else {}

    def _load_manifest(self, n: int):
        from lerobot_anchors.samplers import BufferManifest

        path = self.task_dir(n) / "buffer_manifest.json"
        return BufferManifest.load(path) if path.exists() else None

    def _load_weights(self, ckpt: Path) -> None:
        from safetensors.torch import load_file

        state = load_file(str(ckpt / "pretrained_model" / "model.safetensors"))
        missing, unexpected = self.unwrapped.load_state_dict(state, strict=False)
        if unexpected:
            raise RuntimeError(f"checkpoint {ckpt} has unexpected weights {unexpected[:5]}")
        logging.info("Resumed weights from %s", ckpt)


def run_continual(cfg, accelerator=None) -> dict:
    return ContinualRun(cfg, accelerator).run()
