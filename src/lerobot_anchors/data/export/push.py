"""Pushing an exported buffer with LeRobot's own ``push_to_hub``: only published files, idempotently."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

from lerobot_anchors.data.export.card import provenance_markdown
from lerobot_anchors.data.export.common import (
    CARD_TAGS,
    LOCAL_PROVENANCE_FILE,
    PROVENANCE_FILE,
    UPLOAD_PATTERNS,
    BufferPushError,
    check_repo_id,
    http_error_text,
)
from lerobot_anchors.data.export.load import _read_json, is_local_dataset
from lerobot_anchors.data.export.provenance import find_local_markers, local_markers

logger = logging.getLogger(__name__)

_TEXT_SUFFIXES = {".json", ".jsonl", ".md", ".txt", ".yaml", ".yml"}


def files_to_upload(root: Path) -> list[str]:
    """The files of ``root`` that a push uploads (relative paths): data/, meta/, videos/ and README.md."""
    from huggingface_hub.utils import filter_repo_objects

    rel = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return list(filter_repo_objects(rel, allow_patterns=list(UPLOAD_PATTERNS), ignore_patterns=["images/*"]))


def check_nothing_local(root: Path) -> None:
    """Refuse to push when an uploaded text file names a local path of this machine.

    A last guard behind the provenance split (an export written by an older version, or edited by hand).

    Raises:
        BufferPushError: naming the file and the local path found.
    """
    markers = local_markers(root, root.parent)
    for rel in files_to_upload(root):
        if Path(rel).suffix not in _TEXT_SUFFIXES:
            continue
        hits = find_local_markers((root / rel).read_text(errors="replace"), markers)
        if hits:
            raise BufferPushError(
                f"refusing to push {root}: {rel} contains the local path {hits[0]!r} of this machine. "
                "Re-export the buffer with this version of lerobot-anchors (local paths go to "
                f"{LOCAL_PROVENANCE_FILE}, which is never uploaded)."
            )


def push_buffer(
    root: str | os.PathLike[str],
    repo_id: str | None = None,
    *,
    private: bool | None = None,
    branch: str | None = None,
    tags: Sequence[str] = (),
    license: str | None = "apache-2.0",
    video_backend: str = "pyav",
) -> str:
    """Push an exported buffer with LeRobot's own ``LeRobotDataset.push_to_hub`` and return its URL.

    Only ``data/``, ``meta/``, ``videos/`` and the card are uploaded (never the local-only
    ``anchors_local.json``), after :func:`check_nothing_local`. The card is regenerated with the published
    provenance and the ``lerobot-anchors`` / ``memory-anchors`` tags. The hub endpoint is
    ``huggingface_hub``'s (``HF_ENDPOINT``). Nothing in ``root`` is modified and every hub call is
    create-or-update (repo and branch ``exist_ok``, the folder commit, the card, the version tag), so a
    failed push can simply be rerun, and a repeated push leaves the same files.

    Raises:
        FileNotFoundError / ValueError: ``root`` is not an exported buffer, ``repo_id`` is malformed.
        BufferPushError: the hub refused or could not be reached (repo, endpoint and HTTP error named),
            or a file to upload names a local path.
    """
    import httpx
    from huggingface_hub import constants
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled
    from lerobot.datasets import LeRobotDataset

    root = Path(root)
    if not is_local_dataset(root) or not (root / PROVENANCE_FILE).is_file():
        raise FileNotFoundError(
            f"--root={str(root)!r} is not an exported anchors buffer (needs meta/info.json and "
            f"{PROVENANCE_FILE}); export one first with `lerobot-anchors-buffer --action=export`."
        )
    prov = _read_json(root / PROVENANCE_FILE, "buffer provenance")
    repo_id = check_repo_id("--repo_id", repo_id or prov.get("repo_id"))
    check_nothing_local(root)
    ds = LeRobotDataset(repo_id, root=root, video_backend=video_backend)
    endpoint = constants.ENDPOINT
    unchanged = f"The local export at {root} is unchanged"
    try:
        ds.push_to_hub(
            branch=branch,
            tags=list(CARD_TAGS) + [t for t in tags if t not in CARD_TAGS],
            license=license,
            private=private,
            allow_patterns=list(UPLOAD_PATTERNS),
            dataset_description=provenance_markdown(prov),
        )
    except OfflineModeIsEnabled as exc:
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' needs the hub, but it is offline "
            f"(HF_HUB_OFFLINE=1): {exc}. {unchanged}; unset HF_HUB_OFFLINE and rerun the push."
        ) from exc
    except HfHubHTTPError as exc:
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' at {endpoint} failed: {http_error_text(exc)}. "
            f"{unchanged}; fix the cause (token/permissions: HF_TOKEN or "
            "`hf auth login`; repo name: --repo_id) and rerun the push."
        ) from exc
    except ValueError as exc:  # the hub's card validation (HTTP 400) and malformed answers
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' at {endpoint} failed: "
            f"{type(exc).__name__}: {exc}. {unchanged}."
        ) from exc
    except (httpx.HTTPError, OSError) as exc:
        raise BufferPushError(
            f"pushing buffer {root} to dataset repo '{repo_id}' could not reach {endpoint}: "
            f"{type(exc).__name__}: {exc}. {unchanged}; check the network / "
            "HF_ENDPOINT and rerun the push."
        ) from exc
    url = f"{endpoint.rstrip('/')}/datasets/{repo_id}"
    url = f"{url}/tree/{branch}" if branch else url
    logger.info("Pushed buffer %s to %s", root, url)
    return url
