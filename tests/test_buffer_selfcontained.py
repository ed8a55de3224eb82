"""An exported camera buffer replays without its source dataset (``--continual.buffer.source_mode``).

* ``test_auto_picks_provenance_when_the_source_is_present``: a tiny run on a video dataset A exports its
  task-1 buffer; a run on A with ``--continual.buffer.source=<export>`` maps it back (today's behaviour:
  the same manifest indices, replayed from task 1).
* ``test_frames_mode_replays_the_export_without_the_source``: with A moved away, a run on another video
  dataset B (same features) replays the export's own frames from task 0 on, is stopped mid-task and
  resumed; the replayed batches equal the export read with ``LeRobotDataset``, the streamed path serves
  the same frames, and the artifacts say ``frames``.
* Bad input (a mode value, a mode without a source, an export with other features) is refused before
  any training, naming the flag or the key.

Tiers: mode resolution and the checks are unit tests; everything that reads the module's exported run
(trained in-process through ``train.context``/``train.loop``) is integration.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from support import TINY_POLICY, TINY_TASKS, make_lowdim_dataset, parse_continual_config

from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.samplers import BufferManifest

torch.set_num_threads(1)

CAM = "observation.image"
TASKS_A = ["stack the red cube", "stack the blue cube"]
TASKS_B = ["open the drawer", "close the drawer"]
CAMERA_POLICY = [
    *TINY_POLICY,
    "--policy.crop_shape=null",
    "--policy.pretrained_backbone_weights=null",
    "--policy.use_group_norm=true",
    "--policy.spatial_softmax_num_keypoints=8",
]


def make_video_dataset(root: Path, repo_id: str, tasks: list[str], *, seed: int, length: int = 16):
    """A real LeRobot v3 dataset with a 32 px camera stored as video (LeRobot's writer and encoder, as
    ``lerobot-record`` writes it), state (2) and action (2); 2 episodes per task."""
    from lerobot.datasets import LeRobotDataset

    features = {
        CAM: {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(seed)
    for ep in range(2 * len(tasks)):
        k = ep % len(tasks)
        pos = rng.uniform(4, 27, 2)
        for _ in range(length):
            act = rng.normal(0, 1, 2).astype(np.float32)
            img = np.zeros((32, 32, 3), np.uint8)
            img[..., k] = 90 + 60 * (seed % 2)  # the task (and dataset) colours the background
            r, c = np.clip(pos, 3, 28).astype(int)
            img[r - 3 : r + 3, c - 3 : c + 3] = 255
            ds.add_frame({CAM: img, "observation.state": (pos / 32).astype(np.float32), "action": act, "task": tasks[k]})
            pos = np.clip(pos + act, 3, 28)
        ds.save_episode()
    ds.finalize()
    return ds


def run_args(repo_id: str, root: Path, tasks: list[str], out: Path, *extra: str) -> list[str]:
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--dataset.use_imagenet_stats=false",
        *CAMERA_POLICY,
        "--continual.sampler=random",
        f"--continual.tasks=[{','.join(tasks)}]",
        "--continual.eval.enable=false",
        "--continual.buffer.budget=0.3",
        "--continual.steps_per_task=1",
        "--batch_size=4",
        "--log_freq=0",
        "--seed=3",
        f"--output_dir={out}",
        *extra,
    ]


def _context(args: list[str]):
    from lerobot_anchors.train.context import build_context
    from lerobot_anchors.train.entry import prepare_config

    cfg = parse_continual_config(args)
    resuming = prepare_config(cfg)
    return build_context(cfg), resuming


def _run(args: list[str]):
    from lerobot_anchors.train.loop import run_context

    ctx, resuming = _context(args)
    run_context(ctx, resuming)
    return ctx


def _manifests(out: Path) -> list[BufferManifest]:
    return [BufferManifest.load(d / "buffer_manifest.json") for d in sorted((out / "continual" / "tasks").iterdir())]


def _read(path: Path):
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Dataset A (video), a tiny 2-task run on it, and its task-1 buffer exported (camera as images)."""
    from lerobot_anchors.cli.buffer import main as buffer_main

    base = tmp_path_factory.mktemp("selfcontained")
    data_a = base / "a"
    make_video_dataset(data_a, "local/h1_a", TASKS_A, seed=0)
    first = base / "first"
    _run(run_args("local/h1_a", data_a, TASKS_A, first))
    export = base / "buffer"
    assert buffer_main(
        ["--action=export", f"--run_dir={first}", "--task=1", "--repo_id=local/h1_buffer", f"--root={export}"]
    ) == 0
    return SimpleNamespace(base=base, data_a=data_a, first=first, export=export)


@pytest.fixture(scope="module")
def dataset_b(exported):
    root = exported.base / "b"
    make_video_dataset(root, "local/h1_b", TASKS_B, seed=1)
    return root


# ── unit: mode resolution and checks (no data) ─────────────────────────────────────────────────────


def _fake_loaded(sources):
    return SimpleNamespace(provenance={"sources": sources})


def _fake_source(repo_id, total, root=None):
    return SimpleNamespace(repo_id=repo_id, root=root, meta=SimpleNamespace(total_frames=total, root=root))


def test_resolve_mode_auto_and_explicit():
    from lerobot_anchors.data.buffer_source import resolve_mode

    loaded = _fake_loaded([{"repo_id": "me/a", "total_frames": 64, "content_hash": None}])
    assert resolve_mode("auto", loaded, [_fake_source("me/a", 64)])[0] == "provenance"
    mode, why = resolve_mode("auto", loaded, [_fake_source("me/b", 64)])
    assert mode == "frames" and "me/a" in why
    mode, why = resolve_mode("auto", loaded, [_fake_source("me/a", 65)])  # same name, other content
    assert mode == "frames" and "65" in why
    assert resolve_mode("frames", loaded, [_fake_source("me/a", 64)])[0] == "frames"
    assert resolve_mode("provenance", loaded, [_fake_source("me/b", 64)])[0] == "provenance"


def test_feature_and_batch_checks_name_the_key():
    from lerobot_anchors.data.buffer_source import check_batches_match, check_features

    run = {
        CAM: {"dtype": "video", "shape": [32, 32, 3]},
        "observation.state": {"dtype": "float32", "shape": [2]},
        "index": {"dtype": "int64", "shape": [1]},
    }
    buf = {
        CAM: {"dtype": "image", "shape": [32, 32, 3]},
        "observation.state": {"dtype": "float32", "shape": [2]},
        "anchors.order": {"dtype": "int64", "shape": [1]},
    }
    like_video, drop = check_features(run, buf, run_fps=10, buffer_fps=10, source="x")
    assert like_video == [CAM] and drop == ["anchors.order"]
    with pytest.raises(ContinualConfigError, match="'observation.state' has shape"):
        check_features(run, {**buf, "observation.state": {"dtype": "float32", "shape": [3]}},
                       run_fps=10, buffer_fps=10, source="x")  # fmt: skip
    with pytest.raises(ContinualConfigError, match="no feature 'observation.state'"):
        check_features(run, {CAM: buf[CAM]}, run_fps=10, buffer_fps=10, source="x")
    with pytest.raises(ContinualConfigError, match="30 fps"):
        check_features(run, buf, run_fps=30, buffer_fps=10, source="x")
    img = torch.rand(2, 2, 3, 32, 32)
    ok = {CAM: img, "action": torch.zeros(2, 8, 2)}
    check_batches_match(ok, dict(ok), "x")
    with pytest.raises(ContinualConfigError, match=f"key '{CAM}'"):
        check_batches_match(ok, {**ok, CAM: img[:, 0]}, "x")
    with pytest.raises(ContinualConfigError, match="camera 'observation.image'"):
        check_batches_match(ok, {**ok, CAM: img * 255}, "x")
    with pytest.raises(ContinualConfigError, match="key 'action'"):
        check_batches_match(ok, {CAM: img}, "x")


def test_bad_mode_value_is_refused_naming_the_flag(tiny_dataset, tmp_path):
    from lerobot_anchors.train.entry import prepare_config

    repo_id, root = tiny_dataset
    base = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", *TINY_POLICY, "--continual.eval.enable=false",
            f"--continual.tasks=[{','.join(TINY_TASKS[:2])}]", f"--output_dir={tmp_path / 'run'}"]  # fmt: skip
    cfg = parse_continual_config([*base, "--continual.buffer.source=/x", "--continual.buffer.source_mode=foreign"])
    with pytest.raises(ContinualConfigError, match="--continual.buffer.source_mode='foreign'.*auto, frames, provenance"):
        prepare_config(cfg)
    cfg = parse_continual_config([*base, "--continual.buffer.source_mode=frames"])
    with pytest.raises(ContinualConfigError, match="source_mode=frames has no effect without --continual.buffer.source"):
        prepare_config(cfg)
    assert not (tmp_path / "run").exists()


# ── end to end ─────────────────────────────────────────────────────────────────────────────────────


@pytest.mark.integration
def test_auto_picks_provenance_when_the_source_is_present(exported, tmp_path):
    out = tmp_path / "provenance"
    _run(run_args("local/h1_a", exported.data_a, TASKS_A, out, f"--continual.buffer.source={exported.export}"))
    original, replayed = _manifests(exported.first)[1], _manifests(out)
    assert len(replayed[0]) == 0  # provenance: nothing is past at task 0
    assert replayed[1].indices.tolist() == original.indices.tolist()
    assert replayed[1].reasons.tolist() == original.reasons.tolist()
    assert replayed[1].task_ids.tolist() == original.task_ids.tolist()
    assert replayed[1].sampler == f"source:{exported.export}"
    record = _read(out / "continual" / "buffer_source.json")
    assert record["mode"] == "provenance" and record["requested_mode"] == "auto"


@pytest.mark.integration
def test_frames_mode_replays_the_export_without_the_source(exported, dataset_b, monkeypatch, tmp_path):
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_anchors.data.export import load_buffer
    from lerobot_anchors.data.loading import build_training_data
    from lerobot_anchors.train.state import SIGNAL_ENV, StopRequested

    away = exported.base / "a_moved_away"
    shutil.move(str(exported.data_a), away)  # the source dataset is not on this machine
    try:
        out = tmp_path / "frames"
        args = run_args("local/h1_b", dataset_b, TASKS_B, out, f"--continual.buffer.source={exported.export}",
                        "--continual.steps_per_task=2", "--save_freq=1")  # fmt: skip
        monkeypatch.setenv(SIGNAL_ENV, "step:1")  # a SIGTERM inside task 0: safe stop with a checkpoint
        with pytest.raises(StopRequested):
            _run(args)
        monkeypatch.delenv(SIGNAL_ENV)
        ctx = _run([*args, "--resume=true"])  # the export is re-opened as the same extra source
    finally:
        shutil.move(str(away), exported.data_a)

    loaded = load_buffer(str(exported.export))
    n_b = int(LeRobotDataset("local/h1_b", root=dataset_b).meta.total_frames)
    manifests = _manifests(out)
    assert len(manifests) == 2
    for n, m in enumerate(manifests):  # the same foreign frames at every task, task 0 included
        assert m.sampler == f"source-frames:{exported.export}" and m.task_index == n
        assert m.indices.tolist() == (n_b + loaded.rows).tolist()
        assert m.reasons.tolist() == loaded.reasons.tolist() and set(m.task_ids.tolist()) == {-1}
        counts = _read(out / "continual" / "tasks" / sorted(p.name for p in (out / "continual" / "tasks").iterdir())[n]
                       / "replay_counts.json")  # fmt: skip
        assert sum(counts["counts"]) > 0  # replayed while training task n
    record = _read(out / "continual" / "buffer_source.json")
    assert record["mode"] == "frames" and record["offset"] == n_b and record["selected_frames"] == len(loaded)
    assert _read(out / "continual" / "state.json")["trained"] == [True, True]
    loss = _read(out / "continual" / "loss_matrix.json")
    assert np.isfinite(np.array([[np.nan if v is None else v for v in r] for r in loss["matrix"]], float)[0, 0])

    # the replayed rows are the export's frames, as LeRobotDataset reads them with the run's windows
    delta = resolve_delta_timestamps(ctx.cfg.policy, ctx.sources[0].meta)
    ref_ds = LeRobotDataset(loaded.repo_id, root=exported.export, delta_timestamps=delta)
    rows = loaded.rows.tolist()
    assert len(rows) >= 2
    ref = torch.utils.data.default_collate([ref_ds[r] for r in rows])
    got = ctx.batch_from_raw(manifests[0].indices)
    own = ctx.batch_from_raw(ctx.frames[ctx.order[0]].train[: len(rows)])
    assert set(got) == set(own) and not any(k.startswith("anchors.") for k in got)
    for key, value in got.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == own[key].dtype and value.shape == own[key].shape, key
        if key in ("index", "task_index", "dataset_index"):
            continue  # indices of the run's concatenation
        if key == "task":
            assert value == ref[key]
        else:
            assert torch.equal(value, ref[key]), key
    assert got[CAM].shape[1:] == (2, 3, 32, 32) and 0.0 <= float(got[CAM].min()) and float(got[CAM].max()) <= 1.0
    assert torch.equal(got["index"], torch.as_tensor(n_b + np.asarray(rows)))
    assert set(got["task"]) <= set(TASKS_A)  # the export's own task strings travel with its frames

    # the streamed path (--continual.in_memory=false) serves the same frames through LeRobot's items
    ctx.cfg.continual.in_memory = False
    td = build_training_data(ctx.cfg, ctx.sources, ctx.frames, out_dir=tmp_path / "streamed", progress=False,
                             buffer=ctx.buffer_replay)  # fmt: skip
    streamed = torch.utils.data.default_collate([td.data[int(i)] for i in manifests[0].indices])
    assert set(streamed) == set(got) - {"dataset_index"}
    for key in set(streamed) - {"index", "task_index", "task"}:  # LeRobot's items number them per dataset
        assert streamed[key].shape == got[key].shape and torch.equal(streamed[key], got[key]), key


@pytest.mark.integration
def test_an_export_with_other_features_is_refused_before_training(exported, tmp_path):
    root = tmp_path / "lowdim"
    make_lowdim_dataset(root, "local/h1_lowdim", tasks=TASKS_B, episodes_per_task=2, length=12)
    out = tmp_path / "run"
    args = run_args("local/h1_lowdim", root, TASKS_B, out, f"--continual.buffer.source={exported.export}")
    args = [a for a in args if not a.startswith(("--policy.crop_shape", "--policy.pretrained", "--policy.use_group",
                                                 "--policy.spatial", "--dataset.use_imagenet"))]  # fmt: skip
    with pytest.raises(ContinualConfigError, match=r"feature 'observation\.state' has shape \[2\] in the export but \[4\]"):
        _context(args)
    assert not (out / "checkpoints").exists()


@pytest.mark.integration
def test_one_frame_camera_windows_take_the_video_layout(exported, dataset_b):
    """With ``n_obs_steps=1`` LeRobot gives a video camera as ``(C, H, W)`` but an image one as
    ``(1, C, H, W)``: the export's frames (images) are served in the run's (video) layout, in memory and
    streamed."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.data.buffer_source import BufferItems, check_batches_match, check_features
    from lerobot_anchors.data.export import load_buffer
    from lerobot_anchors.data.windows import ConcatWindowDataset, InMemoryWindowDataset

    run_meta = LeRobotDataset("local/h1_b", root=dataset_b).meta
    delta = resolve_delta_timestamps(DiffusionConfig(n_obs_steps=1, horizon=8), run_meta)
    run_ds = LeRobotDataset("local/h1_b", root=dataset_b, delta_timestamps=delta)
    loaded = load_buffer(str(exported.export))
    like_video, drop = check_features(run_meta.features, loaded.features, run_fps=10, buffer_fps=loaded.fps, source="e")
    buf_ds = LeRobotDataset(loaded.repo_id, root=exported.export, delta_timestamps=delta)
    assert buf_ds[int(loaded.rows[0])][CAM].shape == (1, 3, 32, 32)  # LeRobot's image layout
    run_win = InMemoryWindowDataset(run_ds, progress=False)
    key_order = list(run_win.get_batch(run_win.indices[:1]))
    buf_win = InMemoryWindowDataset(buf_ds, progress=False, drop_columns=drop, like_video=like_video, key_order=key_order)
    data = ConcatWindowDataset([run_win, buf_win], foreign=[1])
    g = run_meta.total_frames + loaded.rows
    own, theirs = data.get_batch(run_win.indices[:3]), data.get_batch(g)
    check_batches_match(own, theirs, "e")
    assert theirs[CAM].shape == (len(g), 3, 32, 32) and list(theirs) == list(own)
    items = BufferItems(buf_ds, drop_keys=drop, like_video=like_video, key_order=list(run_ds[0]))
    streamed = torch.utils.data.default_collate([items[int(r)] for r in loaded.rows])
    assert set(streamed) == set(run_ds[0]) and torch.equal(streamed[CAM], theirs[CAM])
    with pytest.raises(ValueError, match="Feature"):  # without foreign=, the usual same-features rule
        ConcatWindowDataset([run_win, buf_win])
