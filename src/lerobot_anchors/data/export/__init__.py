"""Shareable anchor buffers: a replay manifest written as a LeRobot v3 dataset, pushed, and loaded back.

A :class:`~lerobot_anchors.samplers.manifest.BufferManifest` is a list of global frame indices into the
source dataset(s). That is cheap but only useful next to the exact same source data. Exporting turns it
into a self-contained LeRobot dataset, written with LeRobot's own writer (``LeRobotDataset.create`` /
``add_frame`` / ``save_episode`` / ``finalize``), so it can be pushed with LeRobot's own ``push_to_hub``,
browsed with LeRobot's tools and trained on like any other dataset.

Layout of an exported buffer (see ``docs/buffers.md``):

* Runs of selected frames that are consecutive in the *same source dataset and episode* become one
  exported episode. A run never spans two source episodes.
* **Context frames.** A policy trains on delta-timestamp windows (diffusion: observations ``[-0.1, 0]``,
  actions ``[-0.1 .. 1.4]`` at 10 fps, i.e. 1 frame before and 14 after). Each selected frame is exported
  together with the ``before`` / ``after`` neighbours of its source episode that such a window reads,
  clipped to the source episode. Those neighbours are flagged ``anchors.selected = False``. Because a
  window is clipped to the source episode exactly where the exported run is, loading the export with the
  same ``delta_timestamps`` gives every selected frame *the same* window and the same ``*_is_pad`` mask as
  the source. With less context than the window needs, LeRobot pads at the run's edge (repeats the edge
  frame) and flags those steps in ``<key>_is_pad``; values are still equal wherever ``_is_pad`` is False.
* Per-frame provenance features, all shape ``(1,)``: ``anchors.source_index`` (int64, the ``index``
  column of the source frame), ``anchors.source_dataset`` (int64, position in the provenance's source
  list), ``anchors.source_episode`` / ``anchors.source_frame`` (int64), ``anchors.order`` (int64, position
  in the manifest, -1 for context frames), ``anchors.reason`` (int64, table :data:`REASON_CODES`,
  ``-1`` = context), ``anchors.score`` (float32) with ``anchors.has_score`` (bool) and
  ``anchors.selected`` (bool). Scores are not stored as NaN: LeRobot's per-episode stats would turn into
  NaN (and ``stats.json`` into non-standard JSON), so a missing score is stored as ``0.0`` with
  ``anchors.has_score = False``, and :func:`load_buffer` gives NaN back.
* ``meta/anchors_provenance.json``: sources (repo id, revision, content hash), policy checkpoint (name,
  step, weights hash), miner settings, sampler, seed, task index, budget, plugin version, creation time,
  reason table, context, the full manifest. It holds no local path: those (source roots, run dir,
  manifest and checkpoint paths) go to ``anchors_local.json`` at the dataset root, which is never
  uploaded. The published facts are rendered into ``README.md`` (LeRobot's dataset card, tags
  ``lerobot-anchors``, ``memory-anchors``).
* ``meta/stats.json`` holds the *buffer's* statistics; train with the source dataset's statistics (the
  continual trainer does), not these.
* Video features of the source are decoded and stored as ``image`` features (lossless PNG of the decoded
  frame), so the export needs no video encoder and reads back the same pixels. Depth maps and LeRobot's
  language columns are not exported (listed under ``dropped_features``).


Modules (one step each): :mod:`~lerobot_anchors.data.export.plan` (which source frames go where),
:mod:`~lerobot_anchors.data.export.write` (LeRobot's writer), :mod:`~lerobot_anchors.data.export.provenance`
(published vs local-only facts), :mod:`~lerobot_anchors.data.export.card`, :mod:`~lerobot_anchors.data.export.build`
(``export_buffer``: the four in order, into a partial folder renamed at the end,
:mod:`~lerobot_anchors.data.export.atomic`), :mod:`~lerobot_anchors.data.export.load` and
:mod:`~lerobot_anchors.data.export.push`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public name -> submodule. Loaded on first use (PEP 562), so importing one part (e.g. ``atomic`` from the
# dataset generator) does not import the samplers and LeRobot's config machinery.
_EXPORTS: dict[str, str] = {
    "Terminated": "atomic",
    "atomic_output_dir": "atomic",
    "export_buffer": "build",
    "make_card": "card",
    "provenance_markdown": "card",
    "ANCHOR_FEATURES": "common",
    "CARD_TAGS": "common",
    "LOCAL_PROVENANCE_FILE": "common",
    "PROVENANCE_FILE": "common",
    "PROVENANCE_FORMAT": "common",
    "PROVENANCE_VERSION": "common",
    "REASON_CODES": "common",
    "REASON_NAMES": "common",
    "SELECTABLE_REASONS": "common",
    "UPLOAD_PATTERNS": "common",
    "BufferExportError": "common",
    "BufferPushError": "common",
    "LoadedBuffer": "load",
    "load_buffer": "load",
    "ExportPlan": "plan",
    "Selection": "plan",
    "context_from_delta_timestamps": "plan",
    "plan_export": "plan",
    "checkpoint_info": "provenance",
    "make_provenance": "provenance",
    "source_content_hash": "provenance",
    "split_local": "provenance",
    "check_nothing_local": "push",
    "files_to_upload": "push",
    "push_buffer": "push",
}
__all__ = [
    "ANCHOR_FEATURES",
    "BufferExportError",
    "BufferPushError",
    "CARD_TAGS",
    "ExportPlan",
    "LOCAL_PROVENANCE_FILE",
    "LoadedBuffer",
    "PROVENANCE_FILE",
    "PROVENANCE_FORMAT",
    "PROVENANCE_VERSION",
    "REASON_CODES",
    "REASON_NAMES",
    "SELECTABLE_REASONS",
    "Selection",
    "Terminated",
    "UPLOAD_PATTERNS",
    "atomic_output_dir",
    "check_nothing_local",
    "checkpoint_info",
    "context_from_delta_timestamps",
    "export_buffer",
    "files_to_upload",
    "load_buffer",
    "make_card",
    "make_provenance",
    "plan_export",
    "provenance_markdown",
    "push_buffer",
    "source_content_hash",
    "split_local",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:
    from lerobot_anchors.data.export.atomic import Terminated, atomic_output_dir
    from lerobot_anchors.data.export.build import export_buffer
    from lerobot_anchors.data.export.card import make_card, provenance_markdown
    from lerobot_anchors.data.export.common import (
        ANCHOR_FEATURES,
        CARD_TAGS,
        LOCAL_PROVENANCE_FILE,
        PROVENANCE_FILE,
        PROVENANCE_FORMAT,
        PROVENANCE_VERSION,
        REASON_CODES,
        REASON_NAMES,
        SELECTABLE_REASONS,
        UPLOAD_PATTERNS,
        BufferExportError,
        BufferPushError,
    )
    from lerobot_anchors.data.export.load import LoadedBuffer, load_buffer
    from lerobot_anchors.data.export.plan import (
        ExportPlan,
        Selection,
        context_from_delta_timestamps,
        plan_export,
    )
    from lerobot_anchors.data.export.provenance import (
        checkpoint_info,
        make_provenance,
        source_content_hash,
        split_local,
    )
    from lerobot_anchors.data.export.push import check_nothing_local, files_to_upload, push_buffer
