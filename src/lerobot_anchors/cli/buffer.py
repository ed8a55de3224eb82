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
Every flag, the manifest and the run's config files are checked before any dataset is opened; errors
name the flag or file. Exit codes (:mod:`lerobot_anchors.exits`): 0 done, 2 bad flags or input files
(nothing done), 1 the export / push / download failed; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_anchors.cli.errors import (
    check_output_dir,
    cli_main,
    configure_logging,
    dump,
    parse_config,
)
from lerobot_anchors.errors import RunError, UsageError

logger = logging.getLogger("lerobot_anchors.cli.buffer")

PROG = "lerobot-anchors-buffer"
ACTIONS: tuple[str, ...] = ("export", "push", "inspect")
MANIFEST_NAME = "buffer_manifest.json"


@dataclass
class SourceDatasetArgs:
    """The source dataset the manifest's global indices refer to (``--dataset.*``)."""

    # Repo id of the source dataset (the one the run trained on), e.g. local/fetch_goals.
    repo_id: str | None = None
    # Local folder of the source dataset (holds meta/info.json); default: LeRobot's cache for repo_id.
    root: str | None = None
    # Hub revision of the source dataset (default: LeRobot's codebase version tag).
    revision: str | None = None


@dataclass
class BufferCLIConfig:
    """Flags of ``lerobot-anchors-buffer`` (``--action=export|push|inspect``)."""

    # What to do: export (manifest -> LeRobot dataset), push (to the hub) or inspect (print the provenance).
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
    # export: new folder to write the buffer dataset to (must not exist); push: the exported folder.
    root: str | None = None
    # export: frames kept before each selected frame (default: from the policy's delta timestamps).
    context_before: int | None = None
    # export: frames kept after each selected frame (default: from the policy's delta timestamps).
    context_after: int | None = None
    # export: a pretrained_model folder (config.json) for the windows and the provenance (default: the
    # run's last checkpoint).
    policy_path: str | None = None
    # push: create the repo private (default: the hub's default for the namespace).
    private: bool | None = None
    # push: push to this branch (created if missing) instead of main.
    branch: str | None = None
    # inspect: an exported buffer folder or a hub repo id (downloaded into --root when given).
    source: str | None = None
    # inspect: hub revision to download (default: LeRobot's codebase version tag).
    revision: str | None = None
    # Show the Python traceback of an error (also: LEROBOT_ANCHORS_DEBUG=1).
    debug: bool = False


# ---------------------------------------------------------------------------------------------------
# run-dir helpers
# ---------------------------------------------------------------------------------------------------


def find_task_dir(run_dir: Path, task: str) -> Path:
    """``<run_dir>/continual/tasks/<NN>_<slug>`` for a task index (``1``), name or slug."""
    from lerobot_anchors.utils import slugify

    tasks_dir = run_dir / "continual" / "tasks"
    dirs = sorted(p for p in tasks_dir.glob("*") if p.is_dir()) if tasks_dir.is_dir() else []
    if not dirs:
        raise UsageError(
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
        raise UsageError(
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


def _parse_dataset_entry(entry: str, flag: str = "--datasets") -> tuple[str, str | None]:
    from lerobot_anchors.train.sources import parse_repo_at_root

    repo_id, root = parse_repo_at_root(entry, flag=flag)
    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise UsageError(
            f"{flag} entry {entry!r}: the repo id must look like '<user>/<name>', e.g. local/fetch_goals."
        )
    return repo_id, (str(root) if root else None)


def _read_json_file(path: Path, flag: str) -> dict[str, Any]:
    """A JSON file the CLI depends on, or a :class:`UsageError` naming the file and what to do."""
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise UsageError(f"{flag}: cannot read {path}: {exc.strerror or exc}.") from exc
    except ValueError as exc:
        raise UsageError(
            f"{flag}: {path} is not valid JSON ({exc}); restore it or pass the value by flag."
        ) from exc
    if not isinstance(data, dict):
        raise UsageError(f"{flag}: {path} holds a JSON {type(data).__name__}, not an object.")
    return data


def _check_source_root(flag: str, root: str | None) -> None:
    if root is not None and not (Path(root) / "meta" / "info.json").is_file():
        raise UsageError(
            f"{flag}: {root} is not a LeRobot dataset folder (no meta/info.json); pass the folder the run "
            "trained on (or leave the root out to use LeRobot's cache / the hub)."
        )


def _source_entries(
    cfg: BufferCLIConfig, train_cfg: dict[str, Any] | None
) -> list[tuple[str, str | None, str | None]]:
    """``(repo_id, root, revision)`` of every source dataset, from the flags or the run's train config."""
    if cfg.dataset.repo_id:
        return [(cfg.dataset.repo_id, cfg.dataset.root, cfg.dataset.revision)]
    if cfg.datasets:
        return [(*_parse_dataset_entry(e), None) for e in cfg.datasets]
    if train_cfg is not None:
        cont = train_cfg.get("continual") or {}
        if cont.get("datasets"):
            return [
                (*_parse_dataset_entry(e, "train_config continual.datasets"), None) for e in cont["datasets"]
            ]
        ds_cfg = train_cfg.get("dataset") or {}
        if ds_cfg.get("repo_id"):
            return [(ds_cfg.get("repo_id"), ds_cfg.get("root"), ds_cfg.get("revision"))]
    return []


# ---------------------------------------------------------------------------------------------------
# validation (no dataset is opened here)
# ---------------------------------------------------------------------------------------------------


def _check_repo_id(flag: str, value: str | None) -> str:
    from lerobot_anchors.data.export.common import BufferExportError, check_repo_id

    if not value:
        raise UsageError(f"--{flag} is required, e.g. --{flag}=<user_or_org>/anchor_buffer.")
    try:
        return check_repo_id(f"--{flag}", value)
    except BufferExportError as exc:
        raise UsageError(str(exc)) from exc


def _manifest_path(cfg: BufferCLIConfig) -> Path:
    if cfg.manifest:
        return Path(cfg.manifest)
    return find_task_dir(Path(cfg.run_dir), str(cfg.task)) / MANIFEST_NAME


def validate(cfg: BufferCLIConfig) -> None:
    """Check every flag and input file the action needs, before any work; raises :class:`UsageError`."""
    if cfg.action not in ACTIONS:
        raise UsageError(f"--action={cfg.action!r} is not one of {'|'.join(ACTIONS)}; e.g. --action=export.")
    if cfg.action == "export":
        _validate_export(cfg)
    elif cfg.action == "push":
        if not cfg.root:
            raise UsageError("--root is required: the exported buffer folder to push.")
        from lerobot_anchors.data.export import PROVENANCE_FILE

        if not (Path(cfg.root) / "meta" / "info.json").is_file():
            raise UsageError(f"--root={cfg.root} is not an exported dataset (no meta/info.json).")
        if not (Path(cfg.root) / PROVENANCE_FILE).is_file():
            raise UsageError(
                f"--root={cfg.root} is a LeRobot dataset but not an exported buffer (no {PROVENANCE_FILE}); "
                "export one with --action=export."
            )
        _read_json_file(Path(cfg.root) / PROVENANCE_FILE, "--root")
        if cfg.repo_id:
            _check_repo_id("repo_id", cfg.repo_id)
    elif cfg.action == "inspect":
        if not cfg.source:
            raise UsageError("--source is required: an exported buffer folder or a hub repo id.")
        src = Path(cfg.source)
        looks_like_repo = (
            cfg.source.count("/") == 1 and not src.is_absolute() and not cfg.source.startswith(".")
        )
        if not (src / "meta" / "info.json").is_file() and (src.exists() or not looks_like_repo):
            raise UsageError(
                f"--source={cfg.source} is neither an exported buffer folder (no meta/info.json there) nor a "
                "hub repo id '<user>/<name>'."
            )


def _validate_export(cfg: BufferCLIConfig) -> None:
    _check_repo_id("repo_id", cfg.repo_id)
    if not cfg.root:
        raise UsageError("--root is required: the new folder the buffer dataset is written to.")
    if Path(cfg.root).exists():
        raise UsageError(f"--root={cfg.root} already exists; LeRobot writes a dataset into a new folder.")
    check_output_dir("--root", cfg.root)
    if cfg.manifest:
        if not Path(cfg.manifest).is_file():
            raise UsageError(f"--manifest={cfg.manifest} is not a file.")
    else:
        if not cfg.run_dir or cfg.task is None:
            raise UsageError(
                "export needs --run_dir=<continual output dir> and --task=<index or name>, or --manifest."
            )
        if not Path(cfg.run_dir).is_dir():
            raise UsageError(f"--run_dir={cfg.run_dir} is not a folder.")
        manifest = _manifest_path(cfg)
        if not manifest.is_file():
            raise UsageError(
                f"--task={cfg.task!r}: {manifest} does not exist (no buffer was built at this boundary?)."
            )
    loaded = _load_manifest(_manifest_path(cfg), "--manifest" if cfg.manifest else "--task")  # corrupt: named
    meta = getattr(loaded, "meta", None) or {}
    if meta.get("source_mode") == "frames" or str(getattr(loaded, "sampler", "")).startswith("source-frames:"):
        raise UsageError(
            f"{'--manifest' if cfg.manifest else '--task'}: {_manifest_path(cfg)}: this boundary replayed the "
            "exported buffer "
            f"{meta.get('buffer_source', loaded.sampler.split(':', 1)[-1])!r} by its own frames; that export "
            "is the buffer: push or reuse it directly (--continual.buffer.source=<it>)."
        )
    if cfg.dataset.repo_id and cfg.datasets:
        raise UsageError("pass either --dataset.repo_id (one source) or --datasets (several), not both.")
    if cfg.dataset.root and not cfg.dataset.repo_id:
        raise UsageError("--dataset.root needs --dataset.repo_id too.")
    if cfg.dataset.repo_id:
        _parse_dataset_entry(cfg.dataset.repo_id, "--dataset.repo_id")
        _check_source_root("--dataset.root", cfg.dataset.root)
    for entry in cfg.datasets:
        _check_source_root(f"--datasets entry {entry!r}", _parse_dataset_entry(entry)[1])
    train_cfg_path = _find_train_config(Path(cfg.run_dir)) if cfg.run_dir else None
    train_cfg = _read_json_file(train_cfg_path, "--run_dir") if train_cfg_path else None
    if not cfg.dataset.repo_id and not cfg.datasets:
        entries = _source_entries(cfg, train_cfg)
        if not entries:
            raise UsageError(
                "no source dataset: pass --dataset.repo_id (and --dataset.root) or --datasets; "
                "it could not be read from the run's train_config.json."
            )
        for repo_id, root, _ in entries:
            _check_source_root(f"{train_cfg_path} (dataset {repo_id!r}; override with --dataset.root)", root)
    for name in ("context_before", "context_after"):
        value = getattr(cfg, name)
        if value is not None and value < 0:
            raise UsageError(f"--{name}={value} must be >= 0.")
    if (cfg.context_before is None) != (cfg.context_after is None):
        raise UsageError("pass both --context_before and --context_after, or neither (policy default).")
    if cfg.policy_path and not (Path(cfg.policy_path) / "config.json").is_file():
        raise UsageError(f"--policy_path={cfg.policy_path} has no config.json (a pretrained_model folder).")


# ---------------------------------------------------------------------------------------------------
# actions
# ---------------------------------------------------------------------------------------------------


def _source_flag(cfg: BufferCLIConfig, position: int, train_cfg_path: Path | None) -> str:
    """Where source ``position`` came from, for an error: the flag the user typed, or the run's config."""
    if cfg.dataset.repo_id:
        return f"--dataset.repo_id={cfg.dataset.repo_id}"
    if cfg.datasets:
        return f"--datasets entry {cfg.datasets[position]!r}"
    return f"{train_cfg_path} (override with --dataset.repo_id / --dataset.root)"


def _open_sources(
    entries: list[tuple[str, str | None, str | None]], flags: list[str] | None = None
) -> list:
    """The source datasets; one that cannot be opened (missing, the hub offline) is an error that starts
    with the flag it came from (``flags``), keeping the exit code and message of the failure itself."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.exits import EXIT_USAGE, describe

    out = []
    for pos, (r, root, rev) in enumerate(entries):
        try:
            out.append(LeRobotDataset(r, root=root, revision=rev, video_backend="pyav"))
        except Exception as exc:  # noqa: BLE001 - re-raised naming the flag, classified as the contract does
            if flags is None:
                raise
            code, message = describe(exc)
            raise (UsageError if code == EXIT_USAGE else RunError)(f"{flags[pos]}: {message}") from exc
    return out


def _policy_delta_timestamps(policy_dir: Path, ds_meta) -> dict[str, list[float]] | None:
    import lerobot.policies  # noqa: F401  (registers the policy types)
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps

    return resolve_delta_timestamps(PreTrainedConfig.from_pretrained(policy_dir), ds_meta)


def run_export(cfg: BufferCLIConfig) -> Path:
    """Export the manifest named by the flags; returns the export root."""
    from lerobot_anchors.data.export import export_buffer, make_provenance

    run_dir = Path(cfg.run_dir) if cfg.run_dir else None
    task_dir = None if cfg.manifest else find_task_dir(run_dir, str(cfg.task))
    manifest_path = _manifest_path(cfg)
    manifest = _load_manifest(manifest_path)

    train_cfg_path = _find_train_config(run_dir) if run_dir else None
    train_cfg = _read_json_file(train_cfg_path, "--run_dir") if train_cfg_path else None
    entries = _source_entries(cfg, train_cfg)
    sources = _open_sources(entries, [_source_flag(cfg, p, train_cfg_path) for p in range(len(entries))])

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
    cont = (train_cfg or {}).get("continual") or {}
    provenance = make_provenance(
        [(ds.repo_id, ds.root, getattr(ds, "revision", None)) for ds in sources],
        task_index=manifest.task_index,
        task=task_dir.name.split("_", 1)[-1] if task_dir else None,
        sampler=manifest.sampler,
        seed=manifest.seed,
        budget=manifest.budget.to_dict(),
        miner=cont.get("miner"),
        checkpoint=policy_dir,
        local={
            "run_dir": str(run_dir.resolve()) if run_dir else None,
            "manifest_path": str(manifest_path.resolve()),
        },
        task_dir=task_dir.name if task_dir else None,
        continual={k: v for k, v in cont.items() if k != "miner"} if train_cfg is not None else None,
    )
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


def _load_manifest(path: Path, flag: str = "--manifest"):
    """The trainer's :class:`~lerobot_anchors.samplers.manifest.BufferManifest` saved at ``path``; a corrupt
    or unreadable one is a usage error naming ``flag`` and the file (``BufferManifest.load``)."""
    from lerobot_anchors.samplers.manifest import BufferManifest

    return BufferManifest.load(path, flag=flag)


def _summary(loaded) -> dict[str, Any]:
    import numpy as np

    prov = loaded.provenance
    reasons, counts = np.unique(loaded.reasons, return_counts=True)
    local_roots = {s.get("position"): s.get("root") for s in loaded.local.get("sources", [])}
    return {
        "root": str(loaded.root),
        "repo_id": loaded.repo_id,
        "selected_frames": len(loaded),
        "by_reason": {str(r): int(c) for r, c in zip(reasons, counts)},
        "with_score": int(np.isfinite(loaded.scores).sum()),
        "sources": [
            {
                **{k: s.get(k) for k in ("repo_id", "revision", "content_hash", "total_frames", "offset")},
                "codebase_version": s.get("codebase_version"),
                "local_root": local_roots.get(s.get("position")),
            }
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


@cli_main(PROG)
def main(argv: list[str]) -> int:
    """Parse, validate (exit 2 on a bad flag), run the action (exit 1 when it fails)."""
    configure_logging()
    cfg = parse_config(BufferCLIConfig, argv, prog=PROG)
    validate(cfg)

    from lerobot_anchors.data.export import BufferExportError, BufferPushError, load_buffer, push_buffer

    if cfg.action == "export":
        root = run_export(cfg)
        print(dump(_summary(load_buffer(str(root)))))
    elif cfg.action == "push":
        flag = f"--repo_id={cfg.repo_id}" if cfg.repo_id else f"--root={cfg.root}"
        try:
            url = push_buffer(cfg.root, cfg.repo_id, private=cfg.private, branch=cfg.branch)
        except BufferPushError as exc:  # the hub refused or is unreachable: names the repo and the endpoint
            raise RunError(f"{flag}: {exc}") from exc
        except BufferExportError as exc:  # the export's own repo id (no --repo_id) is not <user>/<name>
            raise UsageError(f"{flag}: {exc}") from exc
        print(f"pushed {cfg.root} -> {url}")
    else:
        try:
            loaded = load_buffer(cfg.source, root=cfg.root, revision=cfg.revision)
        except FileNotFoundError as exc:  # not on this machine with the hub offline, or the download failed
            raise RunError(f"--source={cfg.source}: {exc}") from exc
        except ValueError as exc:  # a LeRobot dataset that is not a buffer, or a newer provenance version
            raise UsageError(f"--source={cfg.source}: {exc}") from exc
        print(dump(_summary(loaded)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
