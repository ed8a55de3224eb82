"""Where a run's frames come from: the source datasets, the task order, and each task's frames.

Everything here reads dataset *metadata* only (cheap, no frame is decoded), so a bad dataset, a missing
task or mismatched features fail before any training.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_anchors.config import validate_tasks_against_dataset
from lerobot_anchors.data.tasks import GlobalFrames
from lerobot_anchors.errors import ContinualConfigError, DataError


@dataclasses.dataclass
class Source:
    repo_id: str
    root: Path | None
    revision: str | None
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


def parse_repo_at_root(spec: str, *, flag: str) -> tuple[str, Path | None]:
    """``"repo_id"`` or ``"repo_id@root"`` (split at the first ``@``) as ``(repo_id, root or None)``.

    The one reader of this form (``--continual.datasets``, the buffer CLI's ``--datasets``, the Python
    API's dataset entries), so every place accepts and refuses the same strings. ``flag`` names where the
    entry came from in the error: an empty repo id or an empty root after ``@`` is refused rather than
    read as the hub (an empty root) or as the current folder.
    """
    repo_id, at, root = str(spec).partition("@")
    if not repo_id or (at and not root):
        raise ContinualConfigError(
            f"{flag} entry {spec!r} has an empty {'repo id' if not repo_id else 'root'}; use 'repo_id' or "
            "'repo_id@root', e.g. local/my_robot@data/my_robot."
        )
    return repo_id, Path(root) if root else None


def load_sources(cfg) -> tuple[list[Source], GlobalFrames]:
    """The run's datasets (``--dataset.*`` then ``--continual.datasets``) and their global index space."""
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_anchors.data.tasks import check_same_features

    entries = [(cfg.dataset.repo_id, Path(cfg.dataset.root) if cfg.dataset.root else None)]
    entries += [parse_repo_at_root(e, flag="--continual.datasets") for e in cfg.continual.datasets]
    metas = []
    for pos, (repo_id, root) in enumerate(entries):
        try:
            metas.append(LeRobotDatasetMetadata(repo_id, root=root, revision=cfg.dataset.revision))
        except Exception as e:  # noqa: BLE001 - re-raised with the flag to fix
            given = (
                f"--dataset.repo_id={repo_id}" + (f" --dataset.root={root}" if root else "")
                if pos == 0
                else f"the --continual.datasets entry {cfg.continual.datasets[pos - 1]!r}"
            )
            raise ContinualConfigError(
                f"Could not read dataset '{repo_id}' (root={root}), given by {given}: {e}. Check "
                "--dataset.repo_id/--dataset.root or the --continual.datasets entries (repo_id@root)."
            ) from e
    frames = GlobalFrames.from_metas(metas)
    sources = [
        Source(
            repo_id,
            root,
            cfg.dataset.revision,
            meta,
            int(frames.frame_offsets[p]),
            int(frames.episode_offsets[p]),
        )
        for p, ((repo_id, root), meta) in enumerate(zip(entries, metas))
    ]
    if len(sources) > 1:
        try:
            check_same_features({f"{s.repo_id}": s.meta for s in sources})
        except ValueError as e:  # a flag to fix, not a crash: say which datasets
            raise ContinualConfigError(f"--dataset.repo_id / --continual.datasets: {e}") from e
    return sources, frames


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
    tasks: list[str],
    where: dict[str, int],
    sources: list[Source],
    heldout: int,
    drop_last: int,
    episodes: list[int] | None = None,
) -> dict[str, TaskFrames]:
    """Each task's training and held-out frames (global indices); the last ``drop_last`` frames of each
    episode are not batch anchors (LeRobot's ``drop_n_last_frames``). ``episodes`` (``--dataset.episodes``)
    restricts the episodes of the first dataset (``--dataset.repo_id``); datasets added with
    ``--continual.datasets`` are used whole."""
    from lerobot_anchors.data.tasks import split_by_task

    out: dict[str, TaskFrames] = {}
    for pos, s in enumerate(sources):
        mine = [t for t in tasks if where[t] == pos]
        if not mine:
            continue
        try:
            split = split_by_task(s.meta, mine, heldout, episodes=episodes if pos == 0 else None)
        except (ValueError, TypeError) as e:
            flag = "--dataset.repo_id" if pos == 0 else "--continual.datasets"
            raise DataError(f"dataset '{s.repo_id}' ({flag}): {e}") from None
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
