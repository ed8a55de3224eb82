"""Hub pushes of a continual run: ``--save_checkpoint_to_hub`` and ``--policy.push_to_hub``.

What is pushed follows stock ``lerobot-train`` (0.6.1 and 0.7.x):

* ``--save_checkpoint_to_hub=true``: *every* checkpoint the run writes (each task's end, and the mid-task
  ones of ``--save_freq`` / ``--continual.save_freq``) goes to ``checkpoints/<step>/`` of the model repo
  ``--policy.repo_id``, tagged ``<step>``, through LeRobot's own ``push_checkpoint_to_hub``. The step of
  task ``n``'s end is ``(n + 1) x steps per task`` (``checkpoints/task_<n>_<slug>`` names it locally).
* ``--policy.push_to_hub=true``: the *final* policy (the last task's checkpoint) is published to the root
  of ``--policy.repo_id`` once, when the last task is trained, as stock ``lerobot-train`` publishes its
  final policy: weights (or the LoRA adapter of a ``--peft.*`` run), ``config.json``, processors,
  ``train_config.json`` and LeRobot's model card (``--policy.tags``, ``--policy.license``); the repo is
  created with ``--policy.private``.

Nothing local is published: the pushed files are a staged copy of the checkpoint in which every JSON file
has its local paths removed (``output_dir``, ``dataset.root``, ``repo_id@root`` entries, a local
``pretrained_path`` / LoRA ``base_model_name_or_path`` become ``null`` or the bare repo id; the same scrubber
as buffer exports), and a last check refuses any text file that still names this machine's home, working
or temporary directory or the run directory. The token stays in ``huggingface_hub``'s hands (``HF_TOKEN`` /
``hf auth login``); it is never written to a file.

A push that fails stops the run with exit code 1 *after* its checkpoint is on disk; the same command with
``--resume=true`` retries every push that did not complete (``continual/hub_pushed.json`` records the
ones that did) before training on.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from lerobot_anchors.errors import ContinualConfigError, RunError
from lerobot_anchors.utils import atomic_write_json, read_json

logger = logging.getLogger(__name__)

PUSHED_FILE = "hub_pushed.json"  # <output_dir>/continual/: the pushes that completed
_TEXT_SUFFIXES = {".json", ".md", ".yaml", ".yml", ".txt"}
UPLOAD_PATTERNS = ["*.safetensors", "*.json", "*.yaml", "*.md"]  # what stock's policy publish uploads


class HubPushError(RunError):
    """A Hub push failed or was refused; the local checkpoint is kept and ``--resume=true`` retries."""


def pushes_checkpoints(cfg) -> bool:
    return bool(getattr(cfg, "save_checkpoint_to_hub", False))


def pushes_policy(cfg) -> bool:
    return bool(getattr(cfg.policy, "push_to_hub", False)) if cfg.policy is not None else False


def check_hub_config(cfg) -> None:
    """Before any data is read: a push needs ``--policy.repo_id`` (``<namespace>/<name>``) and the Hub."""
    wanted = [f for f, on in (("--policy.push_to_hub", pushes_policy(cfg)),
                              ("--save_checkpoint_to_hub", pushes_checkpoints(cfg))) if on]  # fmt: skip
    if not wanted:
        return
    repo_id = getattr(cfg.policy, "repo_id", None)
    if not repo_id or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise ContinualConfigError(
            f"{' and '.join(wanted)}=true need --policy.repo_id=<namespace>/<name> (the model repo to push "
            f"to); got {repo_id!r}."
        )
    from huggingface_hub import constants

    if constants.HF_HUB_OFFLINE:
        raise ContinualConfigError(
            f"{' and '.join(wanted)}=true need the Hugging Face Hub, but it is offline (HF_HUB_OFFLINE=1): "
            "unset HF_HUB_OFFLINE, or pass --policy.push_to_hub=false --save_checkpoint_to_hub=false."
        )


# ----------------------------------------------------------------------------------------------------
# What completed
# ----------------------------------------------------------------------------------------------------


def _record_path(ctx) -> Path:
    return ctx.cdir / PUSHED_FILE


def pushed(ctx) -> dict[str, Any]:
    """``{"repo_id", "checkpoints": [names], "policy": name | None}`` of the pushes that completed."""
    path = _record_path(ctx)
    data = read_json(path) if path.exists() else {}
    return {"checkpoints": list(data.get("checkpoints", [])), "policy": data.get("policy"), **data}


def _record(ctx, **changes) -> None:
    data = pushed(ctx)
    if "checkpoint" in changes:
        name = changes.pop("checkpoint")
        data["checkpoints"] = sorted(set(data["checkpoints"]) | {name})
    data.update(changes, repo_id=ctx.cfg.policy.repo_id)
    atomic_write_json(_record_path(ctx), data)


# ----------------------------------------------------------------------------------------------------
# Staging: the checkpoint's files without local paths
# ----------------------------------------------------------------------------------------------------


def _scrub_json(text: str) -> str:
    from lerobot_anchors.data.export.provenance import split_local

    public, _local = split_local({"doc": json.loads(text)})
    return json.dumps(public["doc"], indent=4)


def _scrub_text(text: str) -> str:
    """A text file (e.g. the ``README.md`` PEFT writes next to an adapter) without local paths: metadata lines
    of a card's YAML front matter that name one (``- base_model:adapter:/home/...``) are dropped, paths in
    the rest redacted."""
    from lerobot_anchors.data.export.provenance import _EMBEDDED_ABS, REDACTED

    lines, fences = [], 0
    for line in text.splitlines(keepends=True):
        if line.strip() == "---" and fences < 2:
            fences += 1
        elif fences == 1 and _EMBEDDED_ABS.search(line.partition(":")[2]):
            continue  # inside the front matter
        lines.append(_EMBEDDED_ABS.sub(lambda m: REDACTED if len(m.group(0)) > 1 else m.group(0), line))
    return "".join(lines)


def stage(src: Path, dst: Path) -> Path:
    """A copy of folder ``src`` at ``dst`` whose text files carry no local path (others hard-linked)."""
    for path in sorted(Path(src).rglob("*")):
        rel = path.relative_to(src)
        target = dst / rel
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".json":
            target.write_text(_scrub_json(path.read_text()))
            continue
        if path.suffix in _TEXT_SUFFIXES:
            target.write_text(_scrub_text(path.read_text(errors="replace")))
            continue
        try:
            os.link(path, target)
        except OSError:
            shutil.copy2(path, target)
    return dst


def check_nothing_local(root: Path, *markers_extra: Path) -> None:
    """Refuse to push ``root`` when a text file in it names a local path of this machine."""
    from lerobot_anchors.data.export.provenance import find_local_markers, local_markers

    markers = local_markers(*markers_extra)
    for path in sorted(root.rglob("*")):
        if path.is_file() and path.suffix in _TEXT_SUFFIXES:
            hits = find_local_markers(path.read_text(errors="replace"), markers)
            if hits:
                raise HubPushError(
                    f"refusing to push {path.relative_to(root)}: it contains the local path {hits[0]!r} of "
                    "this machine."
                )


def _staging_dir(ctx) -> tempfile.TemporaryDirectory:
    # Inside the run dir: the same file system as the checkpoint, so staging hard-links the weights.
    base = ctx.out / ".hub_staging"
    base.mkdir(parents=True, exist_ok=True)
    return tempfile.TemporaryDirectory(dir=base)


def _failed(what: str, repo_id: str, ckpt: Path, exc: BaseException) -> HubPushError:
    from lerobot_anchors.data.export.common import http_error_text

    return HubPushError(
        f"pushing {what} to model repo '{repo_id}' failed: {http_error_text(exc)}. The checkpoint "
        f"{ckpt.name} is kept; run the same command with --resume=true to retry the push."
    )


# ----------------------------------------------------------------------------------------------------
# Pushes
# ----------------------------------------------------------------------------------------------------


def push_checkpoint(ctx, ckpt: Path) -> None:
    """``--save_checkpoint_to_hub``: checkpoint folder ``ckpt`` to ``checkpoints/<step>/`` (main process)."""
    from lerobot_anchors import compat

    cfg = ctx.cfg
    if not (ctx.is_main and pushes_checkpoints(cfg)) or ckpt.name in pushed(ctx)["checkpoints"]:
        return
    repo_id = cfg.policy.repo_id
    with _staging_dir(ctx) as tmp:
        staged = stage(ckpt, Path(tmp) / ckpt.name)
        check_nothing_local(staged, ctx.out)
        try:
            compat.push_checkpoint_to_hub(staged, repo_id, private=cfg.policy.private)
        except Exception as e:  # noqa: BLE001 - any hub/network failure: kept locally, retried on resume
            raise _failed(f"checkpoint {ckpt.name}", repo_id, ckpt, e) from e
    _record(ctx, checkpoint=ckpt.name)
    logger.info("Pushed checkpoint %s to %s (checkpoints/%s)", ckpt.name, repo_id, ckpt.name)


def publish_policy(ctx, ckpt: Path) -> None:
    """``--policy.push_to_hub``: the final policy (checkpoint ``ckpt``) to the root of ``--policy.repo_id``."""
    from huggingface_hub import HfApi

    from lerobot_anchors import compat

    cfg = ctx.cfg
    if not (ctx.is_main and pushes_policy(cfg)) or pushed(ctx)["policy"] is not None:
        return
    repo_id = cfg.policy.repo_id
    with _staging_dir(ctx) as tmp:
        staged = stage(ckpt / "pretrained_model", Path(tmp) / "policy")
        card = compat.policy_model_card(ctx.unwrapped, cfg, ctx.sources[0].meta if ctx.sources else None)
        card.save(str(staged / "README.md"))
        check_nothing_local(staged, ctx.out)
        try:
            api = HfApi()
            repo_id = api.create_repo(repo_id=repo_id, private=cfg.policy.private, exist_ok=True).repo_id
            api.upload_folder(
                repo_id=repo_id,
                repo_type="model",
                folder_path=staged,
                commit_message=f"Upload the continual policy after {ctx.n_tasks} tasks (checkpoint {ckpt.name})",
                allow_patterns=UPLOAD_PATTERNS,
                ignore_patterns=["*.tmp", "*.log"],
            )
        except Exception as e:  # noqa: BLE001 - any hub/network failure: kept locally, retried on resume
            raise _failed("the final policy", repo_id, ckpt, e) from e
    _record(ctx, policy=ckpt.name)
    logger.info("Model pushed to %s (the policy after the last task, checkpoint %s)", repo_id, ckpt.name)


def after_save(ctx, ckpt: Path, n: int, task_finished: bool) -> None:
    """The pushes due once checkpoint ``ckpt`` (task ``n``) is on disk (main process only)."""
    push_checkpoint(ctx, ckpt)
    if task_finished and n == ctx.n_tasks - 1:
        publish_policy(ctx, ckpt)


def retry_pending(ctx) -> None:
    """On resume: the pushes that a stopped run did not complete (checkpoints on disk, the final policy)."""
    if not ctx.is_main or not (pushes_checkpoints(ctx.cfg) or pushes_policy(ctx.cfg)):
        return
    from lerobot_anchors.train.state import complete_checkpoints

    done = set(pushed(ctx)["checkpoints"])
    for ckpt in complete_checkpoints(ctx.out):
        if pushes_checkpoints(ctx.cfg) and ckpt.name not in done:
            logger.info("Retrying the push of checkpoint %s", ckpt.name)
            push_checkpoint(ctx, ckpt)
    from lerobot_anchors.train.state import task_checkpoint_name

    last = ctx.out / "checkpoints" / task_checkpoint_name(ctx.n_tasks - 1, ctx.order[-1])
    if pushes_policy(ctx.cfg) and last.exists():
        publish_policy(ctx, last.resolve())
