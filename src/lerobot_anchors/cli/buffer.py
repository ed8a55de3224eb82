"""``lerobot-anchors-buffer``: export a replay buffer as a LeRobot dataset, push it, inspect it.

::

    lerobot-anchors-buffer --action=export --run_dir=outputs/train/run --task=1 \\
        --repo_id=me/anchors_task1 --root=exports/anchors_task1
    lerobot-anchors-buffer --action=push --root=exports/anchors_task1 --repo_id=me/anchors_task1
    lerobot-anchors-buffer --action=inspect --source=me/anchors_task1

``export`` reads the manifest the continual trainer saved for a task boundary
(``<run_dir>/continual/tasks/<NN>_<slug>/buffer_manifest.json``) or any ``--manifest=<path>``, opens the
source dataset(s) (``--dataset.repo_id/--dataset.root``, ``--datasets=[repo@root,...]``, or what the run's
``train_config.json`` names) and writes the buffer with :func:`lerobot_anchors.data.export.export_buffer`.
Every flag is checked before any dataset is opened; errors name the flag. Exit code 2: bad flags,
1: the export / push itself failed.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger("lerobot_anchors.cli.buffer")

ACTIONS: tuple[str, ...] = ("export", "push", "inspect")
MANIFEST_NAME = "buffer_manifest.json"


class CLIError(ValueError):
    """A flag is missing or wrong; the message names it."""


@dataclass
class SourceDatasetArgs:
    """The source dataset the manifest's global indices refer to (``--dataset.*``)."""

    repo_id: str | None = None
    root: str | None = None
    revision: str | None = None


@dataclass
class BufferCLIConfig:
    # export | push | inspect
    action: str = ""
    # export: the continual run's output dir (holds continual/tasks/<NN>_<slug>/buffer_manifest.json).
    run_dir: str | None = None
    # export: the task boundary, as its index in the training order (NN) or the task name.
    task: str | None = None
    # export: a buffer_manifest.json to export instead of --run_dir/--task.
    manifest: str | None = None
    # export: the source dataset the manifest indexes (default: the run's train_config.json).
    dataset: SourceDatasetArgs = field(default_factory=SourceDatasetArgs)
    # export: several sources, as ``repo_id`` or ``repo_id@root`` (same form as --continual.datasets).
    datasets: list[str] = field(default_factory=list)
    # export: repo id of the new dataset; push: target repo (default: the export's repo id).
    repo_id: str | None = None
    # export: new folder to write the buffer dataset to; push: the exported folder.
    root: str | None = None
    # export: frames kept before each selected frame (default: from the policy's delta timestamps).
    context_before: int | None = None
    # export: frames kept after each selected frame (default: from the policy's delta timestamps).
    context_after: int | None = None
    # export: a pretrained_model folder (config.json) for the windows and the provenance (default: the
    # run's last checkpoint).
    policy_path: str | None = None
    # push: create the repo private.
    private: bool | None = None
    # push: push to this branch (created if missing) instead of main.
    branch: str | None = None
    # inspect: an exported buffer folder or a hub repo id (downloaded into --root when given).
    source: str | None = None
    # inspect: hub revision to download (default: LeRobot's codebase version tag).
    revision: str | None = None


# ---------------------------------------------------------------------------------------------------
# run-dir helpers
# ---------------------------------------------------------------------------------------------------


def find_task_dir(run_dir: Path, task: str) -> Path:
    """``<run_dir>/continual/tasks/<NN>_<slug>`` for a task index (``1``), name or slug."""
    from lerobot_anchors.utils import slugify

    tasks_dir = run_dir / "continual" / "tasks"
    dirs = sorted(p for p in tasks_dir.glob("*") if p.is_dir()) if tasks_dir.is_dir() else []
    if not dirs:
        raise CLIError(
            f"--run_dir={run_dir} has no task folders under continual/tasks/; is it a continual run's "
            "output dir? Or pass --manifest=<path to buffer_manifest.json>."
        )
    task = task.strip()
    if task.isdigit():
        hits = [
            p for p in dirs if p.name.split("_", 1)[0].isdigit() and int(p.name.split("_", 1)[0]) == int(task)
        ]
    else:
        slug = slugify(task)
        hits = [p for p in dirs if p.name == task or p.name.split("_", 1)[-1] == slug]
    if len(hits) != 1:
        raise CLIError(
            f"--task={task!r} matches {len(hits)} task folders of {tasks_dir}; available: "
            f"{[p.name for p in dirs]}. Pass the task index (NN) or the task name."
        )
    return hits[0]


def _find_train_config(run_dir: Path) -> Path | None:
    """The run's ``train_config.json``: the last checkpoint's, else the newest one under ``run_dir``."""
    last = run_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.is_file():
        return last
    found = sorted(run_dir.glob("checkpoints/*/pretrained_model/train_config.json"))
    if found:
        return found[-1]
    direct = run_dir / "train_config.json"
    return direct if direct.is_file() else None


def _checkpoint_info(pretrained_dir: Path) -> dict[str, Any]:
    """``{"path", "step"}`` of a LeRobot checkpoint's ``pretrained_model`` folder."""
    step = None
    step_file = pretrained_dir.parent / "training_state" / "training_step.json"
    if step_file.is_file():
        try:
            step = int(json.loads(step_file.read_text()).get("step"))
        except (ValueError, TypeError):
            step = None
    if step is None and pretrained_dir.parent.name.isdigit():
        step = int(pretrained_dir.parent.name)
    return {"path": str(pretrained_dir.resolve()), "step": step}


def _parse_dataset_entry(entry: str) -> tuple[str, str | None]:
    repo_id, _, root = entry.partition("@")
    if not repo_id:
        raise CLIError(f"--datasets entry {entry!r} is empty; use 'repo_id' or 'repo_id@root'.")
    return repo_id, (root or None)


# ---------------------------------------------------------------------------------------------------
# validation (no dataset is opened here)
# ---------------------------------------------------------------------------------------------------


def _check_repo_id(flag: str, value: str | None) -> str:
    if not value:
        raise CLIError(f"--{flag} is required, e.g. --{flag}=<user_or_org>/anchor_buffer.")
    if value.count("/") != 1 or not all(value.split("/")):
        raise CLIError(f"--{flag}={value!r} must look like '<user_or_org>/<name>'.")
    return value


def validate(cfg: BufferCLIConfig) -> None:
    """Check every flag the action needs, before any work; raises :class:`CLIError` naming the flag."""
    if cfg.action not in ACTIONS:
        raise CLIError(f"--action={cfg.action!r} is not one of {'|'.join(ACTIONS)}; e.g. --action=export.")
    if cfg.action == "export":
        _check_repo_id("repo_id", cfg.repo_id)
        if not cfg.root:
            raise CLIError("--root is required: the new folder the buffer dataset is written to.")
        if Path(cfg.root).exists():
            raise CLIError(f"--root={cfg.root} already exists; LeRobot writes a dataset into a new folder.")
        if cfg.manifest:
            if not Path(cfg.manifest).is_file():
                raise CLIError(f"--manifest={cfg.manifest} is not a file.")
        else:
            if not cfg.run_dir or cfg.task is None:
                raise CLIError(
                    "export needs --run_dir=<continual output dir> and --task=<index or name>, or --manifest."
                )
            if not Path(cfg.run_dir).is_dir():
                raise CLIError(f"--run_dir={cfg.run_dir} is not a folder.")
            manifest = find_task_dir(Path(cfg.run_dir), str(cfg.task)) / MANIFEST_NAME
            if not manifest.is_file():
                raise CLIError(
                    f"--task={cfg.task!r}: {manifest} does not exist (no buffer was built at this boundary?)."
                )
        if cfg.dataset.repo_id and cfg.datasets:
            raise CLIError("pass either --dataset.repo_id (one source) or --datasets (several), not both.")
        if cfg.dataset.root and not cfg.dataset.repo_id:
            raise CLIError("--dataset.root needs --dataset.repo_id too.")
        for entry in cfg.datasets:
            _parse_dataset_entry(entry)
        if not cfg.dataset.repo_id and not cfg.datasets:
            if not cfg.run_dir or _find_train_config(Path(cfg.run_dir)) is None:
                raise CLIError(
                    "no source dataset: pass --dataset.repo_id (and --dataset.root) or --datasets; "
                    "it could not be read from the run's train_config.json."
                )
        for name in ("context_before", "context_after"):
            value = getattr(cfg, name)
            if value is not None and value < 0:
                raise CLIError(f"--{name}={value} must be >= 0.")
        if (cfg.context_before is None) != (cfg.context_after is None):
            raise CLIError("pass both --context_before and --context_after, or neither (policy default).")
        if cfg.policy_path and not (Path(cfg.policy_path) / "config.json").is_file():
            raise CLIError(f"--policy_path={cfg.policy_path} has no config.json (a pretrained_model folder).")
    elif cfg.action == "push":
        if not cfg.root:
            raise CLIError("--root is required: the exported buffer folder to push.")
        if not (Path(cfg.root) / "meta" / "info.json").is_file():
            raise CLIError(f"--root={cfg.root} is not an exported dataset (no meta/info.json).")
        if cfg.repo_id:
            _check_repo_id("repo_id", cfg.repo_id)
    elif cfg.action == "inspect":
        if not cfg.source:
            raise CLIError("--source is required: an exported buffer folder or a hub repo id.")


# ---------------------------------------------------------------------------------------------------
# actions
# ---------------------------------------------------------------------------------------------------


def _open_sources(cfg: BufferCLIConfig, train_cfg: dict[str, Any] | None) -> list:
    from lerobot.datasets import LeRobotDataset

    entries: list[tuple[str, str | None, str | None]] = []
    if cfg.dataset.repo_id:
        entries = [(cfg.dataset.repo_id, cfg.dataset.root, cfg.dataset.revision)]
    elif cfg.datasets:
        entries = [(*_parse_dataset_entry(e), None) for e in cfg.datasets]
    elif train_cfg is not None:
        cont = train_cfg.get("continual") or {}
        if cont.get("datasets"):
            entries = [(*_parse_dataset_entry(e), None) for e in cont["datasets"]]
        else:
            ds_cfg = train_cfg.get("dataset") or {}
            entries = [(ds_cfg.get("repo_id"), ds_cfg.get("root"), ds_cfg.get("revision"))]
    if not entries or not all(e[0] for e in entries):
        raise CLIError("no source dataset: pass --dataset.repo_id (and --dataset.root) or --datasets.")
    return [LeRobotDataset(r, root=root, revision=rev, video_backend="pyav") for r, root, rev in entries]


def _policy_delta_timestamps(policy_dir: Path, ds_meta) -> dict[str, list[float]] | None:
    import lerobot.policies  # noqa: F401  (registers the policy types)
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps

    return resolve_delta_timestamps(PreTrainedConfig.from_pretrained(policy_dir), ds_meta)


def run_export(cfg: BufferCLIConfig) -> Path:
    from lerobot_anchors.data.export import export_buffer

    run_dir = Path(cfg.run_dir) if cfg.run_dir else None
    if cfg.manifest:
        manifest_path, task_dir = Path(cfg.manifest), None
    else:
        task_dir = find_task_dir(run_dir, str(cfg.task))
        manifest_path = task_dir / MANIFEST_NAME
    manifest = _load_manifest(manifest_path)

    train_cfg_path = _find_train_config(run_dir) if run_dir else None
    train_cfg = json.loads(train_cfg_path.read_text()) if train_cfg_path else None
    sources = _open_sources(cfg, train_cfg)

    policy_dir = (
        Path(cfg.policy_path) if cfg.policy_path else (train_cfg_path.parent if train_cfg_path else None)
    )
    if policy_dir is not None and not (policy_dir / "config.json").is_file():
        policy_dir = None
    delta = None
    if cfg.context_before is not None:
        context: tuple[int, int] | None = (cfg.context_before, cfg.context_after)
    else:
        context = None
        if policy_dir is not None:
            delta = _policy_delta_timestamps(policy_dir, sources[0].meta)
        else:
            logger.warning(
                "No policy config found (--policy_path / the run's checkpoints): exporting without "
                "context frames; pass --context_before/--context_after for the policy's windows."
            )
    provenance: dict[str, Any] = {
        "policy_checkpoint": _checkpoint_info(policy_dir) if policy_dir is not None else None,
        "run_dir": str(run_dir.resolve()) if run_dir else None,
        "task_dir": task_dir.name if task_dir else None,
        "manifest_path": str(manifest_path.resolve()),
    }
    if train_cfg is not None:
        cont = train_cfg.get("continual") or {}
        provenance["miner"] = cont.get("miner")
        provenance["continual"] = {k: v for k, v in cont.items() if k not in ("miner",)}
    export_buffer(
        sources,
        manifest=manifest,
        repo_id=cfg.repo_id,
        root=cfg.root,
        provenance=provenance,
        context_frames=context,
        delta_timestamps=delta,
        progress=True,
    )
    return Path(cfg.root)


def _load_manifest(path: Path) -> Any:
    """The trainer's :class:`BufferManifest` (or its JSON as a dict when the class is unavailable)."""
    try:
        from lerobot_anchors.samplers import BufferManifest
    except ImportError:  # pragma: no cover - samplers is part of the package
        return json.loads(path.read_text())
    try:
        return BufferManifest.load(path)
    except (KeyError, ValueError) as exc:
        raise CLIError(f"--manifest {path} is not a valid buffer manifest: {exc}") from exc


def _summary(loaded) -> dict[str, Any]:
    import numpy as np

    prov = loaded.provenance
    reasons, counts = np.unique(loaded.reasons, return_counts=True)
    return {
        "root": str(loaded.root),
        "repo_id": loaded.repo_id,
        "selected_frames": len(loaded),
        "by_reason": {str(r): int(c) for r, c in zip(reasons, counts)},
        "with_score": int(np.isfinite(loaded.scores).sum()),
        "sources": [
            {k: s.get(k) for k in ("repo_id", "root", "total_frames", "codebase_version", "offset")}
            for s in prov.get("sources", [])
        ],
        "counts": prov.get("counts"),
        "context": prov.get("context"),
        "sampler": prov.get("sampler"),
        "seed": prov.get("seed"),
        "task_index": prov.get("task_index"),
        "budget": prov.get("budget"),
        "policy_checkpoint": prov.get("policy_checkpoint"),
        "miner": prov.get("miner"),
        "plugin_version": prov.get("plugin_version"),
        "created": prov.get("created"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    import draccus

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = list(sys.argv[1:] if argv is None else argv)
    cfg = draccus.parse(config_class=BufferCLIConfig, args=args)
    try:
        validate(cfg)
    except CLIError as exc:
        print(f"lerobot-anchors-buffer: error: {exc}", file=sys.stderr)
        return 2

    from lerobot_anchors.data.export import BufferExportError, BufferPushError, load_buffer, push_buffer

    try:
        if cfg.action == "export":
            root = run_export(cfg)
            print(json.dumps(_summary(load_buffer(str(root))), indent=2))
        elif cfg.action == "push":
            url = push_buffer(cfg.root, cfg.repo_id, private=cfg.private, branch=cfg.branch)
            print(f"pushed {cfg.root} -> {url}")
        else:
            loaded = load_buffer(cfg.source, root=cfg.root, revision=cfg.revision)
            print(json.dumps(_summary(loaded), indent=2))
    except CLIError as exc:
        print(f"lerobot-anchors-buffer: error: {exc}", file=sys.stderr)
        return 2
    except (BufferExportError, BufferPushError, FileNotFoundError, ValueError) as exc:
        print(f"lerobot-anchors-buffer: {cfg.action} failed: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
