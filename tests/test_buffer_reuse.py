"""A run's exported anchor buffer, loaded back with --continual.buffer.source, replays exactly those frames."""

from __future__ import annotations

import subprocess

from test_trainer_e2e import BIN, ENV, continual_args, read, task_dirs

from lerobot_anchors.data.export import load_buffer
from lerobot_anchors.samplers import BufferManifest


def test_exported_buffer_is_replayed_by_a_new_run(fetch_dataset, tmp_path):
    first = tmp_path / "first"
    res = subprocess.run(
        [
            str(BIN / "lerobot-continual-train"),
            *continual_args(
                fetch_dataset, first, n_tasks=2, steps=3, extra=["--continual.eval.enable=false"]
            ),
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    original = BufferManifest.load(task_dirs(first)[1] / "buffer_manifest.json")
    assert len(original) > 0

    repo_id, root = fetch_dataset
    export_root = tmp_path / "buffer"
    exp = subprocess.run(
        [
            str(BIN / "lerobot-anchors-buffer"),
            "--action=export",
            f"--run_dir={first}",
            "--task=1",
            "--repo_id=local/anchor_buffer",
            f"--root={export_root}",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert exp.returncode == 0, exp.stderr[-3000:]
    loaded = load_buffer(str(export_root))
    assert sorted(loaded.global_indices([0]).tolist()) == sorted(original.indices.tolist())

    second = tmp_path / "second"
    res2 = subprocess.run(
        [
            str(BIN / "lerobot-continual-train"),
            *continual_args(
                fetch_dataset,
                second,
                sampler="random",
                n_tasks=2,
                steps=3,
                extra=["--continual.eval.enable=false", f"--continual.buffer.source={export_root}"],
            ),
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert res2.returncode == 0, res2.stderr[-3000:]
    replayed = BufferManifest.load(task_dirs(second)[1] / "buffer_manifest.json")
    assert replayed.indices.tolist() == original.indices.tolist()
    assert replayed.reasons.tolist() == original.reasons.tolist()
    assert read(second / "continual" / "config.json")["continual"]["buffer"]["source"] == str(export_root)
