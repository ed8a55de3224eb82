"""``export_buffer``: plan, write (into a partial folder), provenance and card, then one atomic rename."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_anchors.data.export.atomic import atomic_output_dir
from lerobot_anchors.data.export.card import make_card
from lerobot_anchors.data.export.common import (
    LOCAL_PROVENANCE_FILE,
    PROVENANCE_FILE,
    BufferExportError,
    check_repo_id,
)
from lerobot_anchors.data.export.plan import Selection, plan_export
from lerobot_anchors.data.export.provenance import build_provenance
from lerobot_anchors.data.export.write import write_plan
from lerobot_anchors.utils import atomic_write_json

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.samplers.manifest import BufferManifest

logger = logging.getLogger(__name__)


def _as_manifest(manifest: BufferManifest | Mapping[str, Any] | None) -> BufferManifest | None:
    """A typed manifest (a saved manifest's JSON dict is converted)."""
    from lerobot_anchors.samplers.manifest import BufferManifest

    if manifest is None or isinstance(manifest, BufferManifest):
        return manifest
    if isinstance(manifest, Mapping):
        try:
            return BufferManifest.from_dict(dict(manifest))
        except (KeyError, ValueError, TypeError) as exc:
            raise BufferExportError(f"manifest is not a valid BufferManifest: {exc}") from exc
    raise BufferExportError(
        f"manifest must be a lerobot_anchors.samplers.manifest.BufferManifest, not {type(manifest).__name__}."
    )


def export_buffer(
    sources: Sequence[LeRobotDataset] | LeRobotDataset,
    indices: Sequence[int] | np.ndarray | None = None,
    *,
    reasons: Sequence[str] | np.ndarray | None = None,
    scores: Sequence[float] | np.ndarray | None = None,
    repo_id: str,
    root: str | os.PathLike[str],
    provenance: Mapping[str, Any] | None = None,
    manifest: BufferManifest | None = None,
    context_frames: int | tuple[int, int] | None = None,
    delta_timestamps: Mapping[str, Sequence[float]] | None = None,
    offsets: Sequence[int] | None = None,
    license: str | None = "apache-2.0",
    video_backend: str = "pyav",
    progress: bool = False,
) -> LeRobotDataset:
    """Write the selected frames (plus their window context) as a new LeRobot v3 dataset at ``root``.

    Args:
        sources: the source dataset(s), loaded as the trainer loaded them.
        indices: global frame indices (manifest order is kept in ``anchors.order``). With several sources,
            global index ``g`` is frame ``g - offsets[k]`` (its ``index`` column) of source ``k``.
            Defaults to ``manifest.indices``.
        reasons: ``"anchor" | "random" | "episode" | "gss"`` per index (default ``manifest.reasons``).
        scores: miner score per index, NaN when none (default ``manifest.scores`` or all NaN).
        repo_id: the dataset's repo id (``<user>/<name>``), also the default push target.
        root: output folder; must not exist yet. Written as ``.<name>.partial-<pid>`` next to it and
            renamed at the end, so ``root`` exists only once complete (a failure, Ctrl-C or SIGTERM
            leaves nothing; a SIGKILL leaves a partial folder that the next export removes).
        provenance: caller facts to record (:func:`make_provenance`); local paths in it are moved to the
            local-only ``anchors_local.json``.
        manifest: the :class:`~lerobot_anchors.samplers.manifest.BufferManifest` of the boundary, recorded
            in the provenance so :meth:`LoadedBuffer.to_manifest` can rebuild it.
        context_frames: frames kept around each selected frame: an int for both sides or
            ``(before, after)``. ``None``: derived from ``delta_timestamps``, else no context.
        delta_timestamps: the policy's windows (``resolve_delta_timestamps``), used for ``context_frames``.
        offsets: start of each source in the global index space; default cumulative ``total_frames``.
        license: license of the dataset card.
        video_backend: backend used to decode source videos and to reopen the export.
        progress: show a tqdm bar over exported episodes.

    Returns:
        The exported dataset, reopened read-only from ``root``.

    Raises:
        BufferExportError: bad arguments (named in the message), incompatible sources, frames missing.
    """
    from lerobot.datasets import LeRobotDataset

    manifest = _as_manifest(manifest)
    if indices is None and manifest is None:
        raise BufferExportError("indices is missing; pass indices= (global frame indices) or manifest=.")
    if reasons is None and manifest is None:
        raise BufferExportError("reasons is missing; pass one of 'anchor'/'random'/'episode' per index.")
    selection = Selection.from_arrays(
        manifest.indices if indices is None else indices,
        manifest.reasons if reasons is None else reasons,
        (manifest.scores if manifest is not None else None) if scores is None else scores,
    )
    check_repo_id("repo_id", repo_id)
    root = Path(root)
    if root.exists():
        raise BufferExportError(
            f"root={str(root)!r} already exists; LeRobot writes a dataset into a new folder. "
            "Pick a new root or delete the old export."
        )
    plan = plan_export(
        [sources] if not isinstance(sources, list | tuple) else sources,
        selection,
        context_frames=context_frames,
        delta_timestamps=delta_timestamps,
        offsets=offsets,
    )
    if plan.dropped:
        logger.warning("Buffer export drops features it cannot copy: %s", plan.dropped)

    with atomic_output_dir(root) as partial:
        out = write_plan(plan, repo_id, partial, video_backend=video_backend, progress=progress)
        public, local = build_provenance(
            plan, repo_id=repo_id, manifest=manifest, delta_timestamps=delta_timestamps, caller=provenance,
            root=root,
        )  # fmt: skip
        atomic_write_json(partial / PROVENANCE_FILE, public)
        atomic_write_json(partial / LOCAL_PROVENANCE_FILE, local)
        (partial / "README.md").write_text(str(make_card(out, public, repo_id=repo_id, license=license)))
    logger.info(
        "Exported %d selected frames (%d with context) in %d episodes to %s",
        len(selection),
        plan.n_frames,
        len(plan.runs),
        root,
    )
    return LeRobotDataset(repo_id, root=root, video_backend=video_backend)
