"""Loading an exported buffer back (local root or hub repo id): its selected frames in manifest order."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_anchors.data.export.common import (
    ANCHOR_FEATURES,
    LOCAL_PROVENANCE_FILE,
    PROVENANCE_FILE,
    PROVENANCE_VERSION,
    REASON_NAMES,
    column,
    http_error_text,
)
from lerobot_anchors.data.tasks import offsets_to_global


@dataclass
class LoadedBuffer:
    """The selected frames of an exported buffer, in manifest order, plus its provenance."""

    root: Path
    repo_id: str
    source_index: np.ndarray  # (M,) int64: ``index`` of the frame in its source dataset
    source_dataset: np.ndarray  # (M,) int64: position in ``provenance["sources"]``
    source_episode: np.ndarray  # (M,) int64
    source_frame: np.ndarray  # (M,) int64
    reasons: np.ndarray  # (M,) str
    scores: np.ndarray  # (M,) float64, NaN when none
    rows: np.ndarray  # (M,) int64: row of each selected frame in the exported dataset
    provenance: dict[str, Any]
    # The local-only facts (source roots, run dir, ...) when this machine exported it, else {}.
    local: dict[str, Any]
    # (M,) int64: ``episode_index`` of each selected frame in the *exported* dataset (its own episodes, what
    # a run replaying the export by its own frames counts them in; ``--continual.buffer.source_mode``).
    rows_episode: np.ndarray | None = None
    # ``meta/info.json`` fps and feature table of the exported dataset (checked against a replaying run's).
    fps: int | None = None
    features: dict[str, Any] | None = None

    def __len__(self) -> int:
        return int(len(self.source_index))

    @property
    def export_offsets(self) -> np.ndarray:
        """Start of each source in the global index space used when the buffer was exported.

        Recorded by the export (``plan.offsets``), in :class:`~lerobot_anchors.data.tasks.GlobalFrames`'
        convention: one start per source.
        """
        return np.asarray([s["offset"] for s in self.provenance["sources"]], dtype=np.int64)

    @property
    def indices(self) -> np.ndarray:
        """The manifest's original global indices (export-time offsets)."""
        return self.global_indices(self.export_offsets)

    def global_indices(self, offsets: Sequence[int] | Mapping[int, int]) -> np.ndarray:
        """Global indices in a trainer's index space: ``offsets[source_dataset] + source_index``.

        ``offsets[k]`` is where source ``k`` of ``provenance["sources"]`` starts in the trainer's
        concatenation (cumulative sizes of the datasets before it: ``GlobalFrames.frame_offsets``).
        """
        n_src = int(self.source_dataset.max()) + 1 if len(self) else 0
        if isinstance(offsets, Mapping):
            missing = [k for k in range(n_src) if k not in offsets]
            table = np.zeros(n_src, dtype=np.int64)
            for k in range(n_src):
                table[k] = offsets.get(k, 0)
        else:
            table = np.asarray(offsets, dtype=np.int64).reshape(-1)
            missing = list(range(len(table), n_src))
        if missing:
            raise ValueError(
                f"offsets has no start for source dataset(s) {missing} of this buffer "
                f"({[s['repo_id'] for s in self.provenance['sources']]}); pass one offset per source."
            )
        return offsets_to_global(table, self.source_dataset, self.source_index)

    def to_manifest(self, offsets: Sequence[int] | None = None):
        """Rebuild the :class:`~lerobot_anchors.samplers.manifest.BufferManifest` recorded at export time.

        With ``offsets``, its indices are remapped into that global index space.
        """
        from lerobot_anchors.samplers.manifest import BufferManifest

        data = self.provenance.get("manifest")
        if data is None:
            raise ValueError(
                f"buffer {self.root} was exported without a manifest (manifest= of export_buffer), so it "
                "has no sampler/seed/budget to rebuild one from; use its arrays directly."
            )
        data = dict(data)
        if offsets is not None:
            data["indices"] = self.global_indices(offsets).tolist()
            data["reasons"] = self.reasons.tolist()
            data["scores"] = [None if not math.isfinite(s) else float(s) for s in self.scores]
        return BufferManifest.from_dict(data)


def is_local_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(
            f"{what} {path} is not readable JSON ({type(exc).__name__}: {exc}); re-export the buffer."
        ) from exc


def load_buffer(
    source: str | os.PathLike[str],
    *,
    root: str | os.PathLike[str] | None = None,
    revision: str | None = None,
    video_backend: str = "pyav",
) -> LoadedBuffer:
    """Open an exported buffer from a local dataset root or a hub repo id and read its selection.

    ``source`` is a folder holding ``meta/info.json`` (local export), or a hub repo id
    (``<user>/<name>``), downloaded with ``LeRobotDataset(source, root=root, revision=revision)`` (into
    ``root`` when given, else LeRobot's snapshot cache). ``root`` alone may also point at a local copy.

    Raises:
        FileNotFoundError: neither a local dataset nor a repo id, or the download failed (offline included).
        ValueError: a dataset that is not a buffer, or a newer provenance version.
    """
    from huggingface_hub import constants
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled
    from lerobot.datasets import LeRobotDataset

    src_path = Path(source)
    if is_local_dataset(src_path):
        ds_root, repo_id = src_path, None
    elif root is not None and is_local_dataset(Path(root)):
        ds_root, repo_id = Path(root), str(source)
    elif (
        isinstance(source, str)
        and source.count("/") == 1
        and not src_path.is_absolute()
        and not src_path.exists()
    ):
        ds_root, repo_id = (Path(root) if root is not None else None), source
    else:
        raise FileNotFoundError(
            f"buffer source {str(source)!r} is neither a local dataset folder (no meta/info.json there) nor "
            "a hub repo id '<user>/<name>'; pass --continual.buffer.source=<export root or repo id>."
        )
    if repo_id is None:
        try:
            repo_id = json.loads((ds_root / PROVENANCE_FILE).read_text()).get("repo_id") or "local/buffer"
        except (OSError, ValueError):
            repo_id = f"local/{ds_root.name}"
    try:
        ds = LeRobotDataset(repo_id, root=ds_root, revision=revision, video_backend=video_backend)
    except (OfflineModeIsEnabled, LocalEntryNotFoundError) as exc:
        raise FileNotFoundError(
            f"buffer '{repo_id}' is not on this machine and the Hugging Face hub is offline "
            f"(HF_HUB_OFFLINE=1 or no network): {type(exc).__name__}. Download it once online, or pass a "
            "local export folder."
        ) from exc
    except HfHubHTTPError as exc:
        raise FileNotFoundError(
            f"could not download buffer '{repo_id}' (revision {revision or 'default'}) from {constants.ENDPOINT}: "
            f"{http_error_text(exc)}. Check the repo id, HF_TOKEN for private repos, and HF_ENDPOINT."
        ) from exc
    prov_path = Path(ds.root) / PROVENANCE_FILE
    missing = [k for k in ANCHOR_FEATURES if k not in ds.meta.features]
    if not prov_path.is_file() or missing:
        raise ValueError(
            f"{source!s} is a LeRobot dataset but not a lerobot-anchors buffer (missing "
            f"{PROVENANCE_FILE if not prov_path.is_file() else missing}); export one with "
            "`lerobot-anchors-buffer --action=export`."
        )
    prov = _read_json(prov_path, "buffer provenance")
    if prov.get("version", PROVENANCE_VERSION) > PROVENANCE_VERSION:
        raise ValueError(
            f"buffer {source!s} has provenance version {prov['version']}, newer than this lerobot-anchors "
            f"({PROVENANCE_VERSION}); upgrade the package."
        )
    local_path = Path(ds.root) / LOCAL_PROVENANCE_FILE
    local = _read_json(local_path, "local buffer provenance") if local_path.is_file() else {}
    cols = {key: column(ds, key) for key in (*ANCHOR_FEATURES, "episode_index")}
    sel = np.flatnonzero(cols["anchors.selected"].astype(bool))
    sel = sel[np.argsort(cols["anchors.order"][sel], kind="stable")]
    codes = cols["anchors.reason"][sel].astype(np.int64)
    scores = cols["anchors.score"][sel].astype(np.float64)
    scores[~cols["anchors.has_score"][sel].astype(bool)] = np.nan
    return LoadedBuffer(
        root=Path(ds.root),
        repo_id=repo_id,
        source_index=cols["anchors.source_index"][sel].astype(np.int64),
        source_dataset=cols["anchors.source_dataset"][sel].astype(np.int64),
        source_episode=cols["anchors.source_episode"][sel].astype(np.int64),
        source_frame=cols["anchors.source_frame"][sel].astype(np.int64),
        reasons=np.array([REASON_NAMES.get(int(c), f"code{int(c)}") for c in codes], dtype=str),
        scores=scores,
        rows=sel.astype(np.int64),
        provenance=prov,
        local=local,
        rows_episode=cols["episode_index"][sel].astype(np.int64),
        fps=int(ds.meta.fps),
        features={k: dict(v) for k, v in ds.meta.features.items()},
    )
