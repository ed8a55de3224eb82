"""Buffer export round trip: real LeRobot datasets written, reopened and compared frame by frame."""

from __future__ import annotations

import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_anchors.data.export import (
    ANCHOR_FEATURES,
    LOCAL_PROVENANCE_FILE,
    PROVENANCE_FILE,
    REASON_CODES,
    BufferExportError,
    context_from_delta_timestamps,
    export_buffer,
    load_buffer,
    source_content_hash,
)

torch.set_num_threads(1)

pytestmark = pytest.mark.unit  # pure functions and small in-process exports (tiny datasets, no run)

FPS = 10
# Diffusion defaults (n_obs_steps=2, horizon=16) at 10 fps.
DELTA = {
    "observation.state": [-0.1, 0.0],
    "observation.environment_state": [-0.1, 0.0],
    "action": [round(-0.1 + 0.1 * i, 1) for i in range(16)],
}
TASKS = ["push the block left", "push the block right"]
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
    "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
}
EP_LEN = 25


def _make_source(root: Path, repo_id: str, n_episodes: int, tasks: list[str], seed: int, features=FEATURES):
    from lerobot.datasets import LeRobotDataset

    rng = np.random.default_rng(seed)
    use_videos = any(ft["dtype"] == "video" for ft in features.values())
    ds = LeRobotDataset.create(repo_id, fps=FPS, features=features, root=root, use_videos=use_videos)
    for ep in range(n_episodes):
        for _ in range(EP_LEN):
            frame = {}
            for key, ft in features.items():
                if ft["dtype"] in ("image", "video"):
                    frame[key] = rng.integers(0, 256, size=ft["shape"], dtype=np.uint8)
                else:
                    frame[key] = rng.normal(size=ft["shape"]).astype(np.float32)
            frame["task"] = tasks[ep * len(tasks) // n_episodes]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """2 tasks x 4 episodes x 25 frames, low-dim."""
    return _make_source(tmp_path_factory.mktemp("src") / "ds", "local/src", 8, TASKS, seed=0)


# Isolated frames, a run at an episode start, a run that crosses the ep2/ep3 boundary (must split), an
# episode end, the last frame of the dataset, and a task-B run.
SELECTION = [3, 30, 50, 51, 52, 53, 54, 72, 73, 74, 75, 76, 77, 78, 99, 120, 121, 140, 160, 199]


def _reasons_scores(n: int):
    reasons = np.array([["anchor", "random", "episode"][i % 3] for i in range(n)])
    scores = np.array([np.nan if i % 4 == 1 else 0.25 * i - 1.0 for i in range(n)])
    return reasons, scores


@pytest.fixture(scope="module")
def exported(source, tmp_path_factory):
    # Manifest order is not sorted: export must keep it.
    rng = np.random.default_rng(1)
    indices = np.array(SELECTION)[rng.permutation(len(SELECTION))]
    reasons, scores = _reasons_scores(len(indices))
    root = tmp_path_factory.mktemp("exp") / "buffer"
    prov = {"policy_checkpoint": {"path": "/runs/x/checkpoints/000100", "step": 100}, "miner": {"k": 10}}
    ds = export_buffer(
        source,
        indices,
        reasons=reasons,
        scores=scores,
        repo_id="me/anchor_buffer",
        root=root,
        provenance=prov,
        delta_timestamps=DELTA,
    )
    return ds, indices, reasons, scores, root


def _col(ds, key: str) -> np.ndarray:
    # datasets 4 returns a lazy Column: materialise it before boolean masking.
    return np.asarray(ds.hf_dataset.with_format("numpy")[key])


def _selected_rows(ds) -> list[int]:
    return np.flatnonzero(_col(ds, "anchors.selected")).tolist()


def test_context_from_delta_timestamps():
    assert context_from_delta_timestamps(DELTA, FPS) == (1, 14)
    assert context_from_delta_timestamps({"a": [0.0]}, FPS) == (0, 0)


def test_selected_frames_equal_source_rows(source, exported):
    ds, indices, reasons, scores, _ = exported
    rows = _selected_rows(ds)
    assert len(rows) == len(SELECTION)
    seen = set()
    for r in rows:
        got = ds[r]
        src_idx = int(got["anchors.source_index"])
        seen.add(src_idx)
        want = source[src_idx]
        for key in FEATURES:
            torch.testing.assert_close(got[key], want[key], rtol=0, atol=0)
        assert got["task"] == want["task"]
        assert int(got["anchors.source_episode"]) == int(want["episode_index"])
        assert int(got["anchors.source_frame"]) == int(want["frame_index"])
        assert int(got["anchors.source_dataset"]) == 0
        m = int(got["anchors.order"])
        assert indices[m] == src_idx
        assert int(got["anchors.reason"]) == REASON_CODES[reasons[m]]
        assert bool(got["anchors.has_score"]) == bool(np.isfinite(scores[m]))
        if np.isfinite(scores[m]):
            assert float(got["anchors.score"]) == pytest.approx(np.float32(scores[m]))
    assert seen == set(SELECTION)
    # Both task strings survive, mapped through the export's own task table.
    assert set(ds.meta.tasks.index) == set(TASKS)


def test_runs_split_at_episode_boundaries_and_context(source, exported):
    ds, *_ = exported
    ep = _col(ds, "episode_index")
    src_ep = _col(ds, "anchors.source_episode")
    src_idx = _col(ds, "anchors.source_index")
    # Every exported episode is one contiguous piece of one source episode.
    for e in np.unique(ep):
        m = ep == e
        assert len(np.unique(src_ep[m])) == 1
        assert np.all(np.diff(src_idx[m]) == 1)
    # The union of [i-1, i+14] clipped to each source episode is exactly what was exported.
    want = set()
    for i in SELECTION:
        lo, hi = (i // EP_LEN) * EP_LEN, (i // EP_LEN + 1) * EP_LEN
        want |= set(range(max(lo, i - 1), min(hi, i + 15)))
    assert sorted(src_idx.tolist()) == sorted(want)
    ctx = ~_col(ds, "anchors.selected").astype(bool)
    assert ctx.sum() == len(want) - len(SELECTION)
    assert np.all(_col(ds, "anchors.reason")[ctx] == REASON_CODES["context"])
    assert np.all(_col(ds, "anchors.order")[ctx] == -1)
    # Source run 72..78 crosses episodes 2/3: its frames are in two exported episodes.
    eps_of_run = {int(ep[np.flatnonzero(src_idx == i)[0]]) for i in range(72, 79)}
    assert len(eps_of_run) == 2


def test_delta_windows_equal_source_windows(source, exported):
    from lerobot.datasets import LeRobotDataset

    _, _, _, _, root = exported
    src = LeRobotDataset(source.repo_id, root=source.root, video_backend="pyav", delta_timestamps=DELTA)
    buf = LeRobotDataset("me/anchor_buffer", root=root, video_backend="pyav", delta_timestamps=DELTA)
    n_pad = 0
    for r in _selected_rows(buf):
        got = buf[r]
        want = src[int(got["anchors.source_index"])]
        for key in DELTA:
            # Full context: identical windows *and* identical padding masks.
            torch.testing.assert_close(got[f"{key}_is_pad"], want[f"{key}_is_pad"], rtol=0, atol=0)
            torch.testing.assert_close(got[key], want[key], rtol=0, atol=0)
            n_pad += int(want[f"{key}_is_pad"].sum())
    assert n_pad > 0  # the selection does exercise windows clipped at source episode ends


def test_without_context_windows_equal_where_not_padded(source, tmp_path):
    from lerobot.datasets import LeRobotDataset

    idx = [3, 30, 31, 32, 72, 73]
    reasons, scores = _reasons_scores(len(idx))
    root = tmp_path / "noctx"
    export_buffer(
        source, idx, reasons=reasons, scores=scores, repo_id="me/noctx", root=root, context_frames=0
    )
    src = LeRobotDataset(source.repo_id, root=source.root, video_backend="pyav", delta_timestamps=DELTA)
    buf = LeRobotDataset("me/noctx", root=root, video_backend="pyav", delta_timestamps=DELTA)
    assert len(buf) == len(idx)  # no context frames
    extra_pad = 0
    for r in range(len(buf)):
        got = buf[r]
        want = src[int(got["anchors.source_index"])]
        for key in DELTA:
            pad, spad = got[f"{key}_is_pad"], want[f"{key}_is_pad"]
            assert bool(torch.all(pad | ~spad))  # source padding is export padding
            valid = ~pad
            torch.testing.assert_close(got[key][valid], want[key][valid], rtol=0, atol=0)
            extra_pad += int((pad & ~spad).sum())
    assert extra_pad > 0


def test_provenance_and_card(source, exported):
    ds, indices, *_ = exported
    src_root = source.root
    root = Path(ds.root)
    prov = json.loads((root / PROVENANCE_FILE).read_text())
    assert prov["format"] == "lerobot-anchors/buffer"
    assert prov["plugin_version"]
    # A caller's absolute path is published as null and kept in the local-only file.
    assert prov["policy_checkpoint"] == {"path": None, "step": 100}
    local = json.loads((root / LOCAL_PROVENANCE_FILE).read_text())
    assert local["moved_from_public"] == {"policy_checkpoint.path": "/runs/x/checkpoints/000100"}
    assert local["sources"][0]["root"] == str(Path(src_root).resolve())
    assert prov["miner"] == {"k": 10}
    assert prov["context"]["before"] == 1 and prov["context"]["after"] == 14
    src = prov["sources"][0]
    assert src["repo_id"] == "local/src" and src["total_frames"] == 200 and src["codebase_version"] == "v3.0"
    # Sources are named by repo id, revision and content hash, never by where they live.
    assert "root" not in src and src["content_hash"] == source_content_hash(src_root)
    assert src["content_hash"].startswith("sha256:")
    assert prov["counts"]["selected"] == len(indices)
    assert prov["counts"]["frames"] == len(ds)
    assert prov["reason_codes"]["-1"] == "context"
    card = (root / "README.md").read_text()
    for tag in ("lerobot-anchors", "memory-anchors", "LeRobot"):
        assert f"- {tag}" in card
    assert "anchors_provenance.json" in card and src["content_hash"] in card
    assert "/runs/x" not in card and str(src_root) not in card and str(root) not in card
    # LeRobot's stats stay finite (missing scores are not NaN on disk).
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert np.all(np.isfinite(stats["anchors.score"]["mean"]))
    assert set(ANCHOR_FEATURES) <= set(ds.meta.features)


def test_load_buffer_returns_manifest_order(exported):
    ds, indices, reasons, scores, root = exported
    loaded = load_buffer(str(root))
    np.testing.assert_array_equal(loaded.indices, indices)
    np.testing.assert_array_equal(loaded.source_index, indices)
    np.testing.assert_array_equal(loaded.source_dataset, np.zeros(len(indices)))
    np.testing.assert_array_equal(loaded.reasons, reasons)
    np.testing.assert_array_equal(loaded.scores, scores.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(loaded.global_indices([1000]), indices + 1000)
    assert loaded.provenance["policy_checkpoint"]["step"] == 100
    # rows point at the selected frames of the export
    np.testing.assert_array_equal(_col(ds, "anchors.source_index")[loaded.rows], indices)
    with pytest.raises(ValueError, match="exported without a manifest"):
        loaded.to_manifest()


def test_multi_source_offsets_and_manifest(source, tmp_path):
    from lerobot_anchors.samplers import BufferManifest
    from lerobot_anchors.samplers.budget import Budget

    second = _make_source(tmp_path / "src2", "local/src2", 2, ["open the drawer"], seed=5)
    # Global space: source (200 frames) then second (50 frames).
    idx = np.array([210, 5, 249, 6])
    manifest = BufferManifest(
        indices=idx,
        reasons=["anchor", "random", "anchor", "random"],
        scores=[0.5, np.nan, 0.1, np.nan],
        episode_ids=[0, 0, 1, 0],
        task_ids=[1, 0, 1, 0],
        sampler="anchor",
        seed=3,
        task_index=2,
        budget=Budget(4, "frames"),
    )
    root = tmp_path / "multi"
    ds = export_buffer(
        [source, second], manifest=manifest, repo_id="me/multi", root=root, context_frames=(0, 2)
    )
    loaded = load_buffer(str(root))
    np.testing.assert_array_equal(loaded.source_dataset, [1, 0, 1, 0])
    np.testing.assert_array_equal(loaded.source_index, [10, 5, 49, 6])
    np.testing.assert_array_equal(loaded.indices, idx)
    # A trainer that puts `second` first: offsets {0: 50, 1: 0}.
    np.testing.assert_array_equal(loaded.global_indices({0: 50, 1: 0}), [10, 55, 49, 56])
    with pytest.raises(ValueError, match="no start for source"):
        loaded.global_indices([0])
    rebuilt = loaded.to_manifest()
    assert rebuilt.equals(manifest)
    assert loaded.provenance["sampler"] == "anchor" and loaded.provenance["budget"] == {
        "value": 4,
        "unit": "frames",
    }
    assert "open the drawer" in set(ds.meta.tasks.index)
    for r in _selected_rows(ds):
        got = ds[r]
        k, i = int(got["anchors.source_dataset"]), int(got["anchors.source_index"])
        want = [source, second][k][i]
        torch.testing.assert_close(got["action"], want["action"], rtol=0, atol=0)
        assert got["task"] == want["task"]


@pytest.mark.parametrize("dtype", ["image", "video"])
def test_visual_features_round_trip(tmp_path, dtype):
    """Image cams are copied; video cams are decoded and stored as images with the decoded pixels."""
    # 48x64: LeRobot's AV1 encoder (SVT-AV1) crashes natively on tiny frames such as 8x16.
    feats = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.images.cam": {
            "dtype": dtype,
            "shape": (48, 64, 3),
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    src = _make_source(tmp_path / "img", "local/img", 2, ["t"], seed=2, features=feats)
    ds = export_buffer(
        src, [4, 30], reasons=["anchor", "random"], repo_id="me/img", root=tmp_path / "out", context_frames=1
    )
    assert ds.meta.features["observation.images.cam"]["dtype"] == "image"
    assert len(ds) == 6
    for r in range(len(ds)):
        got = ds[r]
        want = src[int(got["anchors.source_index"])]
        torch.testing.assert_close(
            got["observation.images.cam"], want["observation.images.cam"], rtol=0, atol=0
        )
        torch.testing.assert_close(got["observation.state"], want["observation.state"], rtol=0, atol=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"indices": [1, 2], "reasons": ["anchor"]}, "reasons has 1"),
        ({"indices": [1, 1], "reasons": ["anchor", "anchor"]}, "duplicates"),
        ({"indices": [1], "reasons": ["best"]}, "unknown values"),
        ({"indices": [500], "reasons": ["anchor"]}, r"\[0, 200\)"),
        ({"indices": [], "reasons": []}, "empty"),
        ({"indices": [1], "reasons": ["anchor"], "repo_id": "noslash"}, "repo_id"),
        ({"indices": [1], "reasons": ["anchor"], "context_frames": -1}, "context_frames"),
    ],
)
def test_bad_arguments(source, tmp_path, kwargs, match):
    kwargs = {"repo_id": "me/bad", "root": tmp_path / "bad", **kwargs}
    with pytest.raises(BufferExportError, match=match):
        export_buffer(source, **kwargs)
    assert not (tmp_path / "bad").exists()


def test_existing_root_is_refused(source, exported):
    *_, root = exported
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    with pytest.raises(BufferExportError, match="already exists"):
        export_buffer(source, [1], reasons=["anchor"], repo_id="me/x", root=root)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


def test_load_buffer_rejects_plain_dataset(source):
    with pytest.raises(ValueError, match="not a lerobot-anchors buffer"):
        load_buffer(str(source.root))
    with pytest.raises(FileNotFoundError, match="neither a local dataset"):
        load_buffer("/nonexistent/folder/x")


# ---- CLI -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(source, tmp_path_factory):
    """A continual run's output dir as the trainer leaves it: task folders, manifest, last checkpoint."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.samplers import BufferManifest
    from lerobot_anchors.samplers.budget import Budget

    run = tmp_path_factory.mktemp("run")
    (run / "continual/tasks/00_push_the_block_left").mkdir(parents=True)
    task1 = run / "continual/tasks/01_push_the_block_right"
    manifest = BufferManifest(
        indices=[40, 3, 41, 90],
        reasons=["anchor", "random", "anchor", "random"],
        scores=[0.3, np.nan, 0.7, np.nan],
        episode_ids=[1, 0, 1, 3],
        task_ids=[0, 0, 0, 0],
        sampler="anchor",
        seed=7,
        task_index=1,
        budget=Budget(0.04, "fraction"),
    )
    manifest.save(task1 / "buffer_manifest.json")
    ckpt = run / "checkpoints/000100"
    pretrained = ckpt / "pretrained_model"
    DiffusionConfig(
        horizon=16, n_action_steps=8, n_obs_steps=2, device="cpu", push_to_hub=False
    ).save_pretrained(pretrained)
    train_cfg = {
        "dataset": {"repo_id": source.repo_id, "root": str(source.root), "revision": None},
        "continual": {"sampler": "anchor", "tasks": TASKS, "miner": {"k": 10, "anchor_share": 0.2}},
    }
    (pretrained / "train_config.json").write_text(json.dumps(train_cfg))
    (ckpt / "training_state").mkdir()
    (ckpt / "training_state/training_step.json").write_text(json.dumps({"step": 100}))
    (run / "checkpoints/last").symlink_to("000100")
    return run, manifest


def test_cli_export_from_run_dir_then_inspect(run_dir, tmp_path, capsys):
    from lerobot_anchors.cli.buffer import main

    run, manifest = run_dir
    root = tmp_path / "cli_buffer"
    rc = main(
        ["--action=export", f"--run_dir={run}", "--task=1", "--repo_id=me/cli_buffer", f"--root={root}"]
    )
    assert rc == 0, capsys.readouterr().err
    loaded = load_buffer(str(root))
    np.testing.assert_array_equal(loaded.indices, manifest.indices)
    assert loaded.to_manifest().equals(manifest)
    prov = loaded.provenance
    # The checkpoint is published by name, step and weights hash; its path stays in the local file.
    assert prov["policy_checkpoint"]["step"] == 100 and prov["policy_checkpoint"]["name"] == "000100"
    assert "path" not in prov["policy_checkpoint"]
    assert loaded.local["policy_checkpoint"] == str((run / "checkpoints/000100/pretrained_model").resolve())
    assert loaded.local["run_dir"] == str(run.resolve())
    assert "run_dir" not in prov and "manifest_path" not in prov
    assert str(run) not in json.dumps(prov) and str(run) not in (root / "README.md").read_text()
    assert (prov["context"]["before"], prov["context"]["after"]) == (1, 14)  # from the policy's config
    assert prov["miner"] == {"k": 10, "anchor_share": 0.2}
    assert prov["task_dir"] == "01_push_the_block_right" and prov["sampler"] == "anchor" and prov["seed"] == 7
    capsys.readouterr()
    assert main(["--action=inspect", f"--source={root}"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["selected_frames"] == 4 and summary["by_reason"] == {"anchor": 2, "random": 2}
    assert summary["budget"] == {"value": 0.04, "unit": "fraction"}


def test_cli_export_with_manifest_and_dataset_flags(run_dir, source, tmp_path, capsys):
    from lerobot_anchors.cli.buffer import main

    run, manifest = run_dir
    root = tmp_path / "m"
    args = [
        "--action=export",
        f"--manifest={run}/continual/tasks/01_push_the_block_right/buffer_manifest.json",
        f"--dataset.repo_id={source.repo_id}",
        f"--dataset.root={source.root}",
        "--context_before=0",
        "--context_after=0",
        "--repo_id=me/m",
        f"--root={root}",
    ]
    assert main(args) == 0, capsys.readouterr().err
    loaded = load_buffer(str(root))
    np.testing.assert_array_equal(loaded.indices, manifest.indices)
    assert loaded.provenance["counts"]["context"] == 0


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["--action=exprt"], "--action"),
        (["--action=export", "--root=/tmp/x_nonexistent_root"], "--repo_id"),
        (["--action=export", "--repo_id=me/x"], "--root"),
        (["--action=export", "--repo_id=me/x", "--root=/tmp/x_nonexistent_root"], "--run_dir"),
        (
            ["--action=export", "--repo_id=me/x", "--root=/tmp/x_nonexistent_root", "--task=9", "RUN"],
            "--task",
        ),
        (
            [
                "--action=export",
                "--repo_id=me/x",
                "--root=/tmp/x_nonexistent_root",
                "--task=1",
                "RUN",
                "--context_before=1",
            ],
            "--context_after",
        ),
        (
            ["--action=export", "--repo_id=me/x", "--root=/tmp/x_nonexistent_root", "--manifest=/nope.json"],
            "--manifest",
        ),
        (["--action=push"], "--root"),
        (["--action=inspect"], "--source"),
    ],
)
def test_cli_flags_validated_before_work(run_dir, capsys, args, flag):
    from lerobot_anchors.cli.buffer import main

    run, _ = run_dir
    args = [f"--run_dir={run}" if a == "RUN" else a for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert flag in err, err
    assert not Path("/tmp/x_nonexistent_root").exists()


def test_cli_task_by_name(run_dir):
    from lerobot_anchors.cli.buffer import find_task_dir

    run, _ = run_dir
    assert find_task_dir(run, "push the block right").name == "01_push_the_block_right"
    assert find_task_dir(run, "0").name == "00_push_the_block_left"


# ---- atomic output: SIGTERM mid-export leaves nothing; a stale partial folder does not block ------------


def test_sigterm_mid_export_leaves_nothing_and_the_rerun_works(source, tmp_path, monkeypatch):
    import os
    import signal

    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.data.export import Terminated

    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        pytest.skip("another SIGTERM handler is installed in this test process")
    root = tmp_path / "exports" / "buf"
    # A partial folder left by a SIGKILLed export (its pid is not alive): removed by the next export.
    stale = root.parent / ".buf.partial-999999999"
    (stale / "meta").mkdir(parents=True)
    original = LeRobotDataset.save_episode
    calls = []

    def save_then_sigterm(self, *args, **kwargs):  # the real writer, then the signal, mid-export
        out = original(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(LeRobotDataset, "save_episode", save_then_sigterm)
    with pytest.raises(Terminated):
        export_buffer(source, SELECTION, reasons=["anchor"] * len(SELECTION), repo_id="me/t", root=root)
    assert len(calls) == 1
    assert sorted(p.name for p in root.parent.iterdir()) == [], "SIGTERM left a partial export behind"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the default handler is back
    monkeypatch.setattr(LeRobotDataset, "save_episode", original)

    (stale / "meta").mkdir(parents=True)
    ds = export_buffer(source, SELECTION, reasons=["anchor"] * len(SELECTION), repo_id="me/t", root=root)
    assert sorted(p.name for p in root.parent.iterdir()) == ["buf"]
    assert int(np.sum(_col(ds, "anchors.selected"))) == len(SELECTION)


def test_split_local_moves_every_local_path(tmp_path, monkeypatch):
    """Caller facts: paths go to the local-only side whatever their key, repo ids and URLs stay public."""
    from lerobot_anchors.data.export import split_local

    monkeypatch.chdir(tmp_path)
    (tmp_path / "exports" / "old").mkdir(parents=True)
    facts = {
        "local": {"run_dir": "/home/alice/run"},
        "policy_checkpoint": {"path": "/home/alice/run/checkpoints/last", "step": 5},
        "datasets": ["local/a@/home/alice/data/a", "local/b"],
        "buffer": {"source": "exports/old", "push_repo_prefix": "alice/buf"},
        "home_rel": "~/data",
        "note": "copied from /home/alice/data/a to the cluster",
        "sampler": "source:/home/alice/exports/buf",
        "url": "https://huggingface.co/datasets/alice/buf",
        "repo": "alice/buf",
        "odd": "a\0b",
    }
    public, local = split_local(facts)
    assert public["policy_checkpoint"] == {"path": None, "step": 5}
    assert public["datasets"] == ["local/a", "local/b"]
    assert public["buffer"] == {"source": None, "push_repo_prefix": "alice/buf"}
    assert public["home_rel"] is None
    assert public["note"] == "copied from <local path> to the cluster"
    assert public["sampler"] == "source:<local path>"
    assert public["url"] == facts["url"] and public["repo"] == "alice/buf" and public["odd"] == "a\0b"
    assert "alice/run" not in json.dumps(public) and "/home/alice" not in json.dumps(public)
    assert local["run_dir"] == "/home/alice/run"
    moved = local["moved_from_public"]
    assert moved["policy_checkpoint.path"] == "/home/alice/run/checkpoints/last"
    assert moved["datasets[0]"] == "local/a@/home/alice/data/a" and moved["buffer.source"] == "exports/old"
