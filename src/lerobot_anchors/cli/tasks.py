"""``lerobot-anchors-tasks``: list the task strings of a LeRobot dataset, with episode and frame counts.

::

    lerobot-anchors-tasks --dataset.repo_id=me/kitchen --dataset.root=data/kitchen
    lerobot-anchors-tasks --dataset.repo_id=me/pick --dataset.root=data/pick \\
        '--datasets=[me/place@data/place]' --heldout_episodes=2 --json=true

A continual run trains on the dataset's *task strings* (what ``lerobot-record --dataset.single_task=...``
stored for each episode) in the order given by ``--continual.tasks``. This command reads the metadata only
(no frame is decoded) and prints, for every task, its episodes and frames and what
``--continual.heldout_episodes`` would leave for training, then a ready-to-paste ``--continual.tasks`` flag.
Tasks and counts come from :func:`lerobot_anchors.data.tasks.split_by_task`, the same function the trainer
splits tasks with, so what is listed is what a run sees. Several datasets (``--datasets``, the form of
``--continual.datasets``) are concatenated like in a run.

Exit codes (:mod:`lerobot_anchors.exits`): 0 listed; 2 a bad flag, a folder that is not a dataset, or
a dataset a continual run cannot split (an episode with several tasks, a task in two datasets); 1 the
metadata could not be read.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_anchors.cli.errors import cli_main, configure_logging, dump, parse_config
from lerobot_anchors.errors import UsageError

logger = logging.getLogger("lerobot_anchors.cli.tasks")

PROG = "lerobot-anchors-tasks"


@dataclass
class TasksDatasetArgs:
    """The dataset to list (``--dataset.*``, as for ``lerobot-train``)."""

    # Repo id of the dataset, e.g. me/kitchen (a local one needs --dataset.root).
    repo_id: str | None = None
    # Local folder of the dataset (holds meta/info.json); default: LeRobot's cache for repo_id.
    root: str | None = None
    # Hub revision (default: LeRobot's codebase version tag).
    revision: str | None = None


@dataclass
class TasksCLIConfig:
    """Flags of ``lerobot-anchors-tasks``."""

    # The (first) dataset.
    dataset: TasksDatasetArgs = field(default_factory=TasksDatasetArgs)
    # More datasets, as ``repo_id`` or ``repo_id@root`` (the form of --continual.datasets); their indices are
    # offset by the datasets before them, like in a run.
    datasets: list[str] = field(default_factory=list)
    # Episodes per task a run would hold out (--continual.heldout_episodes): the table shows what is left.
    heldout_episodes: int = 1
    # Print JSON (one object with a "tasks" list) instead of a table.
    json: bool = False
    # Show the Python traceback of an error (also: LEROBOT_ANCHORS_DEBUG=1).
    debug: bool = False


def _entries(cfg: TasksCLIConfig) -> list[tuple[str, str | None, str | None]]:
    """``(repo_id, root, revision)`` of every dataset to list, checked before any metadata is read."""
    from lerobot_anchors.cli.buffer import _parse_dataset_entry

    out: list[tuple[str, str | None, str | None]] = []
    if cfg.dataset.repo_id:
        repo_id, _ = _parse_dataset_entry(cfg.dataset.repo_id, "--dataset.repo_id")
        out.append((repo_id, cfg.dataset.root, cfg.dataset.revision))
    elif cfg.dataset.root:
        raise UsageError("--dataset.root needs --dataset.repo_id too (any '<user>/<name>', e.g. local/data).")
    for entry in cfg.datasets:
        repo_id, root = _parse_dataset_entry(entry, "--datasets")
        out.append((repo_id, root, cfg.dataset.revision))
    if not out:
        raise UsageError(
            "no dataset: pass --dataset.repo_id=<user>/<name> (and --dataset.root=<folder> for a local one), "
            "or --datasets=[repo_id@root,...]."
        )
    for flag, (_, root, _) in zip(["--dataset.root"] + [f"--datasets entry {e!r}" for e in cfg.datasets], out):
        if root is not None and not (Path(root) / "meta" / "info.json").is_file():
            raise UsageError(
                f"{flag}: {root} is not a LeRobot dataset folder (no meta/info.json); pass the folder "
                "lerobot-record (or LeRobotDataset.create) wrote."
            )
    if isinstance(cfg.heldout_episodes, bool) or cfg.heldout_episodes < 0:
        raise UsageError(f"--heldout_episodes={cfg.heldout_episodes!r} must be an integer >= 0.")
    return out


def _open_metas(entries: list[tuple[str, str | None, str | None]]) -> list[Any]:
    from lerobot.datasets import LeRobotDatasetMetadata

    metas = []
    for repo_id, root, revision in entries:
        try:
            metas.append(LeRobotDatasetMetadata(repo_id, root=root, revision=revision))
        except Exception as e:  # noqa: BLE001 - re-raised naming the dataset and the flag
            raise UsageError(
                f"could not read dataset {repo_id!r} (root={root}): {type(e).__name__}: {e}. Check "
                "--dataset.repo_id/--dataset.root or the --datasets entries."
            ) from e
    return metas


def list_tasks(metas: list[Any], names: list[str], heldout_episodes: int = 1) -> dict[str, Any]:
    """Every task of ``metas`` (in order of first appearance) with its dataset, episodes and frames.

    Raises :class:`UsageError` when a continual run could not split the data (an episode with several
    tasks, a task string in two datasets), naming the dataset.
    """
    import numpy as np

    from lerobot_anchors.data.tasks import split_by_task

    try:
        split = split_by_task(metas, None, 0)
    except ValueError as e:
        raise UsageError(f"{e} Re-record or split those episodes before a continual run.") from None
    dataset_of_episode = split.dataset_of_episode(np.arange(len(split.episode_from)))
    tasks = []
    for pos, task in enumerate(split.available_tasks):
        eps = split.episodes(task)
        where = sorted({int(p) for p in dataset_of_episode[eps]})
        if len(where) > 1:
            raise UsageError(
                f"task {task!r} is in datasets {[names[p] for p in where]}; a continual run needs each task "
                "string in one dataset: merge them (lerobot-edit-dataset) or rename the task in one."
            )
        lengths = split.episode_to[eps] - split.episode_from[eps]
        n_train = max(len(eps) - heldout_episodes, 0)
        tasks.append(
            {
                "position": pos,
                "task": task,
                "dataset": names[where[0]],
                "episodes": len(eps),
                "frames": int(lengths.sum()),
                "train_episodes": n_train,
                "train_frames": int(lengths[:n_train].sum()),
                "heldout_episodes": len(eps) - n_train,
                "heldout_frames": int(lengths[n_train:].sum()),
                "trainable": len(eps) > heldout_episodes,
            }
        )
    return {
        "datasets": [
            {"repo_id": n, "episodes": int(m.total_episodes), "frames": int(m.total_frames), "fps": int(m.fps),
             "cameras": list(m.camera_keys)}
            for n, m in zip(names, metas)
        ],
        "heldout_episodes_per_task": heldout_episodes,
        "tasks": tasks,
        "continual_tasks_flag": continual_tasks_flag([t["task"] for t in tasks]),
    }


def continual_tasks_flag(tasks: list[str]) -> str:
    """``'--continual.tasks=[a,b]'``, quoted for a POSIX shell (task strings often hold spaces)."""
    import shlex

    return shlex.quote(f"--continual.tasks=[{','.join(tasks)}]")


def format_table(listing: dict[str, Any]) -> str:
    """The human-readable listing: one header line per dataset, one row per task, then the flag."""
    lines = []
    for d in listing["datasets"]:
        cams = ", ".join(d["cameras"]) or "none"
        lines.append(f"{d['repo_id']}: {d['episodes']} episodes, {d['frames']} frames, {d['fps']} fps, cameras: {cams}")
    h = listing["heldout_episodes_per_task"]
    several = len(listing["datasets"]) > 1
    header = f"{'#':>3}  {'episodes':>8}  {'frames':>7}  {f'train (held out {h})':>22}  " + (
        "dataset  " if several else ""
    ) + "task"
    lines += ["", header]
    for t in listing["tasks"]:
        train = f"{t['train_episodes']} ep / {t['train_frames']} fr" if t["trainable"] else "none: too few episodes"
        lines.append(
            f"{t['position']:>3}  {t['episodes']:>8}  {t['frames']:>7}  {train:>22}  "
            + (f"{t['dataset']}  " if several else "")
            + t["task"]
        )
    short = [t["task"] for t in listing["tasks"] if not t["trainable"]]
    if short:
        lines.append(
            f"\n{len(short)} task(s) keep no training episode with --continual.heldout_episodes={h}: lower it "
            "or record more episodes of them."
        )
    if any("," in t["task"] for t in listing["tasks"]):
        lines.append("\nNote: a task string holds a comma, which a --continual.tasks list cannot express.")
    lines += ["", "Train them in this order with:", f"  {listing['continual_tasks_flag']}"]
    return "\n".join(lines)


@cli_main(PROG)
def main(argv: list[str]) -> int:
    """Parse and check the flags (exit 2), read the metadata, print the tasks."""
    configure_logging(logging.WARNING)
    cfg = parse_config(TasksCLIConfig, argv, prog=PROG)
    entries = _entries(cfg)
    metas = _open_metas(entries)
    listing = list_tasks(metas, [r for r, _, _ in entries], cfg.heldout_episodes)
    print(dump(listing) if cfg.json else format_table(listing))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
