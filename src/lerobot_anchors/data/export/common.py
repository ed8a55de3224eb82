"""Names shared by the planning, writing, provenance, card, load and push parts of a buffer export."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_anchors.errors import RunError, UsageError
from lerobot_anchors.reasons import REASON_CODES, REASON_NAMES, SELECTABLE_REASONS

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

# Public provenance: uploaded with the data. Holds no local path (see provenance.py).
PROVENANCE_FILE = "meta/anchors_provenance.json"
# Local-only facts (source roots, run dir, manifest and checkpoint paths). Never uploaded: push_buffer
# uploads only data/, meta/ and videos/, and this file sits at the dataset root.
LOCAL_PROVENANCE_FILE = "anchors_local.json"
PROVENANCE_FORMAT = "lerobot-anchors/buffer"
PROVENANCE_VERSION = 2  # 2: sources named by repo id, revision and content hash; local paths split off
CARD_TAGS: tuple[str, ...] = ("lerobot-anchors", "memory-anchors")
# What push_buffer uploads of an export (the card is pushed separately by LeRobot).
UPLOAD_PATTERNS: tuple[str, ...] = ("data/*", "meta/*", "videos/*", "README.md")

# Reason codes of ``anchors.reason`` (``context`` marks frames exported only for the delta windows) and
# the reasons a selected frame can have: one table, ``lerobot_anchors.reasons``, re-exported here.
__all__ = ["REASON_CODES", "REASON_NAMES", "SELECTABLE_REASONS"]

ANCHOR_FEATURES: dict[str, dict[str, Any]] = {
    "anchors.source_index": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.source_dataset": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.source_episode": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.source_frame": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.order": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.reason": {"dtype": "int64", "shape": (1,), "names": None},
    "anchors.score": {"dtype": "float32", "shape": (1,), "names": None},
    "anchors.has_score": {"dtype": "bool", "shape": (1,), "names": None},
    "anchors.selected": {"dtype": "bool", "shape": (1,), "names": None},
}

# Columns LeRobot fills in itself; never copied from the source row.
LEROBOT_DEFAULT_KEYS = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})


class BufferExportError(UsageError):
    """The buffer cannot be exported as asked; the message names the argument and the fix."""


class BufferPushError(RunError):
    """``push_to_hub`` failed; the message names the repo, the endpoint and the HTTP error."""


def column(ds: LeRobotDataset, key: str) -> np.ndarray:
    """One column of the loaded rows as numpy, without LeRobot's per-row torch transform."""
    # Arrow format applies any row selection of the HF dataset, unlike ``hf_dataset.data``.
    return np.asarray(ds.hf_dataset.with_format("arrow")[key].to_numpy(zero_copy_only=False))


def check_repo_id(name: str, repo_id: object) -> str:
    """``repo_id`` if it looks like ``<user_or_org>/<name>``; else :class:`BufferExportError` naming ``name``."""
    if not isinstance(repo_id, str) or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise BufferExportError(f"{name}={repo_id!r} must look like '<user_or_org>/<name>'.")
    return repo_id


def http_error_text(exc: BaseException) -> str:
    """``HTTP 403: <first line>: server said: <hub message>`` for a hub error, else the exception's line."""
    response = getattr(exc, "response", None)
    status = getattr(response, "status_code", None)
    server = getattr(exc, "server_message", None)
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    parts = [f"HTTP {status}" if status is not None else type(exc).__name__, first]
    if server and server not in first:
        parts.append(f"server said: {server}")
    return ": ".join(parts)
