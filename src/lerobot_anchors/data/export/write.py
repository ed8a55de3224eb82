"""Writing a planned buffer export with LeRobot's own writer (``create`` / ``add_frame`` / ``save_episode``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_anchors.data.export.common import ANCHOR_FEATURES, REASON_CODES
from lerobot_anchors.data.export.plan import ExportPlan
from lerobot_anchors.reasons import Reason

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset


def _to_frame_value(value: Any, ft: dict) -> Any:
    """A raw (python-format) source cell as what ``add_frame`` validates against ``ft``."""
    if ft["dtype"] == "image":
        return value  # PIL image (or ndarray from a decoded video)
    arr = np.asarray(value, dtype=np.dtype(ft["dtype"]))
    return arr.reshape(tuple(ft["shape"]))


def _video_frames_uint8(item: Mapping[str, Any], video_keys: list[str]) -> dict[str, np.ndarray]:
    """Decoded video frames (float CHW in [0, 1]) as uint8 HWC, i.e. the decoded pixels exactly."""
    out = {}
    for key in video_keys:
        chw = item[key].detach().cpu().numpy()
        out[key] = np.clip(np.rint(chw * 255.0), 0, 255).astype(np.uint8).transpose(1, 2, 0)
    return out


def write_plan(
    plan: ExportPlan,
    repo_id: str,
    root: Path,
    *,
    video_backend: str = "pyav",
    progress: bool = False,
) -> LeRobotDataset:
    """Write every run of ``plan`` as one episode of a new dataset at ``root`` (which must not exist).

    Returns the (finalized) writer. Selected frames get their manifest position, reason and score;
    context frames get ``order = -1`` and reason ``context``.
    """
    from lerobot.datasets import LeRobotDataset
    from tqdm.auto import tqdm

    sel = plan.selection
    sources = plan.sources
    raw_sources = [ds.hf_dataset.with_format(None) for ds in sources]
    decoders: dict[int, LeRobotDataset] = {}
    task_names = [list(ds.meta.tasks.index) for ds in sources]
    out = LeRobotDataset.create(
        repo_id,
        fps=plan.fps,
        features={**plan.features, **ANCHOR_FEATURES},
        root=root,
        use_videos=False,
        video_backend=video_backend,
    )
    try:
        for run in tqdm(plan.runs, desc="export buffer", unit="episode", disable=not progress):
            k, view = run.source, plan.views[run.source]
            lo_row, hi_row = view.rows_of(np.array([run.start, run.stop - 1]), k, sources[k].repo_id)
            batch = raw_sources[k][int(lo_row) : int(hi_row) + 1]
            for j in range(len(run)):
                row = int(lo_row) + j
                src_index = run.start + j
                frame = {
                    key: _to_frame_value(batch[key][j], ft)
                    for key, ft in plan.features.items()
                    if key in batch
                }
                if plan.video_keys:
                    if k not in decoders:
                        decoders[k] = LeRobotDataset(
                            sources[k].repo_id,
                            root=sources[k].root,
                            episodes=sources[k].episodes,
                            video_backend=video_backend,
                        )
                    frame.update(_video_frames_uint8(decoders[k][row], plan.video_keys))
                m = plan.selected_at.get((k, src_index))
                has_score = m is not None and math.isfinite(sel.scores[m])
                reason = str(Reason.CONTEXT) if m is None else str(sel.reasons[m])
                frame.update(
                    {
                        "anchors.source_index": np.array([src_index], dtype=np.int64),
                        "anchors.source_dataset": np.array([k], dtype=np.int64),
                        "anchors.source_episode": np.array([run.episode], dtype=np.int64),
                        "anchors.source_frame": np.array([view.frame[row]], dtype=np.int64),
                        "anchors.order": np.array([-1 if m is None else m], dtype=np.int64),
                        "anchors.reason": np.array([REASON_CODES[reason]], dtype=np.int64),
                        "anchors.score": np.array([sel.scores[m] if has_score else 0.0], dtype=np.float32),
                        "anchors.has_score": np.array([has_score], dtype=bool),
                        "anchors.selected": np.array([m is not None], dtype=bool),
                        "task": task_names[k][int(view.task_index[row])],
                    }
                )
                out.add_frame(frame)
            out.save_episode()
    finally:
        out.finalize()  # closes the parquet writers, also when interrupted (the folder is then dropped)
    return out
