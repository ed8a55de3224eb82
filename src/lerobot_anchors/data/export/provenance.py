"""Provenance of an exported buffer: what is published with it, and what stays on this machine.

Published (``meta/anchors_provenance.json`` and the dataset card) names every source by **repo id,
revision and a content hash** (sha256 of its ``meta/info.json``, ``meta/tasks.parquet`` and
``meta/episodes/**``), the policy checkpoint by **name, step and weights hash**, plus the sampler, seed,
task, budget, miner settings and the manifest. It never holds a local path: the exporting machine's
directory layout (dataset roots, run dir, manifest and checkpoint paths, the user's home and name) goes
to the local-only ``anchors_local.json`` at the dataset root, which ``push_buffer`` never uploads.

Caller facts pass through :func:`split_local`: a ``"local"`` entry is local by definition, and any other
value that is a local path (absolute, ``~``, an existing relative path, a ``repo_id@root`` entry, or a
string that embeds an absolute path) is moved to the local file, so a caller that forgets cannot leak one.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lerobot_anchors.data.export.common import PROVENANCE_FORMAT, PROVENANCE_VERSION, REASON_CODES
from lerobot_anchors.data.export.plan import ExportPlan, describe_plan
from lerobot_anchors.utils import to_jsonable

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.samplers.manifest import BufferManifest

LOCAL_KEY = "local"
REDACTED = "<local path>"
# Keys whose string values are file-system locations whenever they look like one.
_PATH_KEY = re.compile(r"(^|_)(root|path|dir|file|source)s?$")
# An absolute POSIX path embedded in text ("source:/home/me/buf", "saved to /tmp/x"): a "/" (or "~/") not
# preceded by a word char, ".", "-", "~" or "/" and not followed by "/", so repo ids ("me/buf") and URLs
# ("https://host/x") do not match.
_EMBEDDED_ABS = re.compile(r"(?<![\w.~/-])(?:~/|/(?!/))[^\s\"'`,;()\[\]{}<>|]*")
# A --continual.datasets entry: "<user>/<name>@<root>".
_DATASET_ENTRY = re.compile(r"^[\w.-]+/[\w.-]+@.+$")
_WINDOWS_ABS = re.compile(r"^[A-Za-z]:[\\/]")


def source_content_hash(root: str | os.PathLike[str] | None) -> str | None:
    """``sha256:<hex>`` of a LeRobot dataset's identity files, or None when ``root`` has none.

    Hashes ``meta/info.json``, ``meta/tasks.parquet`` and every ``meta/episodes/**`` file (name and bytes),
    so two copies of the same dataset revision agree wherever they live, and any change of frames,
    episodes or tasks changes it.
    """
    if root is None:
        return None
    root = Path(root)
    files = [root / "meta" / "info.json", root / "meta" / "tasks.parquet"]
    files += sorted(p for p in (root / "meta" / "episodes").rglob("*") if p.is_file())
    files = [p for p in files if p.is_file()]
    if not files:
        return None
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return "sha256:" + h.hexdigest()


def _file_sha256(path: Path) -> str | None:
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()


def checkpoint_info(checkpoint: str | os.PathLike[str] | None) -> tuple[dict[str, Any] | None, str | None]:
    """(public facts, local path) of a LeRobot checkpoint folder or its ``pretrained_model`` folder.

    Public: ``name`` (the step folder, e.g. ``000100``, with ``checkpoints/last`` resolved), ``step`` and the
    ``sha256`` of ``model.safetensors`` (identifies the weights without saying where they are).
    """
    if checkpoint is None:
        return None, None
    path = Path(checkpoint)
    ckpt_dir = path.parent if path.name == "pretrained_model" else path
    resolved = ckpt_dir.resolve()
    pretrained = resolved / "pretrained_model"
    step = None
    step_file = resolved / "training_state" / "training_step.json"
    if step_file.is_file():
        try:
            step = int(json.loads(step_file.read_text()).get("step"))
        except (ValueError, TypeError, AttributeError):
            step = None
    if step is None and resolved.name.isdigit():
        step = int(resolved.name)
    public = {
        "name": resolved.name,
        "step": step,
        "sha256": _file_sha256(pretrained / "model.safetensors"),
    }
    return public, str(path.resolve())


def make_provenance(
    sources: Sequence[tuple[str, str | os.PathLike[str] | None, str | None]],
    *,
    task_index: int,
    task: str | None,
    sampler: str,
    seed: int,
    budget: Mapping[str, Any],
    miner: Mapping[str, Any] | None,
    checkpoint: str | os.PathLike[str] | None,
    local: Mapping[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The caller facts of a buffer export, safe to publish, for ``export_buffer(provenance=...)``.

    ``sources`` are ``(repo_id, root, revision)`` as the run opened them; ``checkpoint`` a checkpoint
    folder (``checkpoints/last`` is resolved to its step) or its ``pretrained_model`` folder. Paths go
    under the ``"local"`` key (with ``local``'s entries, e.g. the run dir), which ``export_buffer`` writes
    to the local-only file; ``extra`` entries are added as they are (and still pass through the path
    scrubber).
    """
    ckpt_public, ckpt_path = checkpoint_info(checkpoint)
    public_sources, local_sources = [], []
    for position, (repo_id, root, revision) in enumerate(sources):
        public_sources.append(
            {
                "position": position,
                "repo_id": repo_id,
                "revision": revision,
                "content_hash": source_content_hash(root),
            }
        )
        local_sources.append(
            {"position": position, "repo_id": repo_id, "root": None if root is None else str(root)}
        )
    return {
        "task_index": int(task_index),
        "task": task,
        "sampler": sampler,
        "seed": int(seed),
        "budget": to_jsonable(dict(budget)),
        "miner": None if miner is None else to_jsonable(dict(miner)),
        "policy_checkpoint": ckpt_public,
        "run_sources": public_sources,
        **extra,
        LOCAL_KEY: {
            "sources": local_sources,
            "policy_checkpoint": ckpt_path,
            **to_jsonable({str(k): v for k, v in (local or {}).items()}),
        },
    }


def _exists(value: str) -> bool:
    try:
        return Path(value).exists()
    except (OSError, ValueError):  # a name too long, an embedded NUL: not a path of this machine
        return False


def _is_local_path(value: str) -> bool:
    if not value or "\n" in value or len(value) > 4096:
        return False
    if value.startswith(("/", "~")) or _WINDOWS_ABS.match(value):
        return True
    if _DATASET_ENTRY.match(value):
        return True  # --continual.datasets entry "repo_id@root"
    return os.sep in value and value.count("/") != 1 and _exists(value)


def _scrub(obj: Any, key: str, where: str, local: dict[str, Any]) -> Any:
    """``obj`` without local paths; each removed value recorded in ``local[where]``."""
    if isinstance(obj, Mapping):
        return {str(k): _scrub(v, str(k), f"{where}.{k}" if where else str(k), local) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_scrub(v, key, f"{where}[{i}]", local) for i, v in enumerate(obj)]
    if isinstance(obj, os.PathLike):
        obj = os.fspath(obj)
    if not isinstance(obj, str):
        return obj
    if _DATASET_ENTRY.match(obj):
        local[where] = obj
        return obj.split("@", 1)[0]  # keep the repo id of "repo_id@root"
    if _is_local_path(obj) or (
        _PATH_KEY.search(key) and (os.sep in obj or obj.startswith(".")) and _exists(obj)
    ):
        local[where] = obj
        return None
    if _EMBEDDED_ABS.search(obj):
        cleaned = _EMBEDDED_ABS.sub(lambda m: REDACTED if len(m.group(0)) > 1 else m.group(0), obj)
        if cleaned != obj:
            local[where] = obj
        return cleaned
    return obj


def split_local(facts: Mapping[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(publishable facts, local-only facts) of caller provenance; see the module docstring."""
    facts = dict(facts or {})
    local = dict(to_jsonable(facts.pop(LOCAL_KEY, None) or {}))
    moved: dict[str, Any] = {}
    public = _scrub(to_jsonable(facts), "", "", moved)
    if moved:
        local["moved_from_public"] = moved
    return public, local


def build_provenance(
    plan: ExportPlan,
    *,
    repo_id: str,
    manifest: BufferManifest | None,
    delta_timestamps: Mapping[str, Sequence[float]] | None,
    caller: Mapping[str, Any] | None,
    root: Path,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(published provenance, local-only provenance) of a planned export written to ``root``."""
    import lerobot_anchors

    public_sources, local_sources = [], []
    for k, ds in enumerate(plan.sources):
        public_sources.append(_source_info(k, ds, int(plan.offsets[k])))
        local_sources.append({"position": k, "repo_id": ds.repo_id, "root": str(Path(ds.root).resolve())})
    prov: dict[str, Any] = {
        "format": PROVENANCE_FORMAT,
        "version": PROVENANCE_VERSION,
        "plugin_version": lerobot_anchors.__version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "repo_id": repo_id,
        "sources": public_sources,
        "reason_codes": {str(v): k for k, v in REASON_CODES.items()},
        "counts": describe_plan(plan),
        "context": {"before": plan.before, "after": plan.after, "delta_timestamps": delta_timestamps},
        "score_encoding": "anchors.score is float32; missing scores are 0.0 with anchors.has_score=False",
        "dropped_features": plan.dropped,
    }
    if manifest is not None:
        prov.update(
            sampler=manifest.sampler,
            seed=int(manifest.seed),
            task_index=int(manifest.task_index),
            budget=manifest.budget.to_dict(),
            manifest=manifest.to_dict(),
        )
    public_caller, local_caller = split_local(caller)
    for key, value in public_caller.items():
        prov.setdefault(key, value)
    public, moved = split_local(prov)  # the export's own facts pass the same check (e.g. a path-like task)
    local = {
        "note": "Local-only facts of this export; never uploaded by lerobot-anchors (push_buffer).",
        "root": str(root.resolve()),
        "sources": local_sources,
        **{k: v for k, v in local_caller.items() if k != "sources"},
        **moved,
    }
    if "sources" in local_caller:
        local["caller_sources"] = local_caller["sources"]
    return to_jsonable(public), to_jsonable(local)


def _source_info(k: int, ds: LeRobotDataset, offset: int) -> dict[str, Any]:
    info = ds.meta.info
    return {
        "position": k,
        "repo_id": ds.repo_id,
        "revision": getattr(ds, "revision", None),
        "content_hash": source_content_hash(ds.root),
        "codebase_version": getattr(info, "codebase_version", None),
        "fps": int(ds.fps),
        "total_frames": int(ds.meta.total_frames),
        "total_episodes": int(ds.meta.total_episodes),
        "loaded_episodes": None if ds.episodes is None else [int(e) for e in ds.episodes],
        "offset": int(offset),
    }


def local_markers(*extra: str | os.PathLike[str] | None) -> list[str]:
    """Strings that identify this machine and must not appear in anything published.

    The user's home, the working directory, the temp dir and ``extra`` (e.g. the export root), each
    resolved; ``/`` and one-character entries are skipped (they would match everything).
    """
    import tempfile

    candidates = [os.path.expanduser("~"), os.getcwd(), tempfile.gettempdir(), *extra]
    out: list[str] = []
    for c in candidates:
        if c is None:
            continue
        for form in {str(c), str(Path(c).resolve())}:
            if len(form) > 1 and form != os.sep and form not in out:
                out.append(form)
    return sorted(out, key=len, reverse=True)


def find_local_markers(text: str, markers: Sequence[str]) -> list[str]:
    """The ``markers`` that occur in ``text`` as a path (followed by a separator, a quote or the end)."""
    hits = []
    for m in markers:
        if re.search(re.escape(m) + r"(?=$|[/\\\"'\s`,)\]])", text):
            hits.append(m)
    return hits
