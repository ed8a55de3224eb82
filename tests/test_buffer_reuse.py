"""A run's exported anchor buffer, loaded back with --continual.buffer.source, replays exactly those frames.

Integration, in-process: the exported run is tests/test_trainer_e2e.py's three-task AnchorER run (trained
once per session, ``support.fetch_anchor_run``); the export and the second run are ``run_main`` calls.
"""

from __future__ import annotations

import pytest
from support import fetch_anchor_run, fetch_run_flags, read_json, run_main, task_dirs

from lerobot_anchors.data.export import load_buffer
from lerobot_anchors.samplers import BufferManifest


@pytest.mark.integration
def test_exported_buffer_is_replayed_by_a_new_run(fetch_dataset, session_cache, tmp_path):
    first = fetch_anchor_run(session_cache, fetch_dataset)
    original = BufferManifest.load(task_dirs(first)[1] / "buffer_manifest.json")
    assert len(original) > 0

    export_root = tmp_path / "buffer"
    exp = run_main(
        "lerobot-anchors-buffer",
        "--action=export",
        f"--run_dir={first}",
        "--task=1",
        "--repo_id=local/anchor_buffer",
        f"--root={export_root}",
    )
    assert exp.returncode == 0, exp.stderr[-3000:]
    loaded = load_buffer(str(export_root))
    assert sorted(loaded.global_indices([0]).tolist()) == sorted(original.indices.tolist())

    second = tmp_path / "second"
    res2 = run_main(
        "lerobot-continual-train",
        *fetch_run_flags(
            fetch_dataset,
            sampler="random",
            n_tasks=2,
            steps=3,
            extra=["--continual.eval.enable=false", f"--continual.buffer.source={export_root}"],
        ),
        f"--output_dir={second}",
    )
    assert res2.returncode == 0, res2.stderr[-3000:]
    replayed = BufferManifest.load(task_dirs(second)[1] / "buffer_manifest.json")
    assert replayed.indices.tolist() == original.indices.tolist()
    assert replayed.reasons.tolist() == original.reasons.tolist()
    assert read_json(second / "continual" / "config.json")["continual"]["buffer"]["source"] == str(export_root)
