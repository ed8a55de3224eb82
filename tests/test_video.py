"""Camera (video) datasets: generation with real video, the decoded-frame cache, training-data flags.

The dataset is written by the fetch_goals suite in camera mode through LeRobot's own writer (MP4), so
the cache is compared with LeRobot's own decoding of a real video, frame by frame.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from torch.utils.data import default_collate

from lerobot_anchors.data.loading import (
    BatchPrefetcher,
    apply_image_transforms,
    check_in_memory_budget,
    make_image_transforms,
    used_episodes,
    with_imagenet_stats,
)
from lerobot_anchors.data.tasks import split_by_task
from lerobot_anchors.data.video_cache import decode_video_cache
from lerobot_anchors.data.windows import ConcatWindowDataset, InMemoryWindowDataset
from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.samplers import ReplayBatchSampler

torch.set_num_threads(1)

REPO = "local/fetch_video"
CAM = "observation.image"
SUBSET = [3, 0]  # an episodes= subset, unsorted on purpose


@pytest.fixture(scope="module")
def video_root(tmp_path_factory):
    from lerobot_anchors.data.generate import generate_dataset, load_report
    from lerobot_anchors.envs.common import make_suite

    tasks = ["push_left", "push_right"]
    suite = make_suite("fetch_goals", tasks=tasks, obs_type="pixels_agent_pos", image_size=32)
    root = tmp_path_factory.mktemp("video") / "fetch_video"
    generate_dataset(suite, tasks, episodes_per_task=2, repo_id=REPO, root=root, progress=False, video=True)
    assert load_report(root)["video"] is True
    return root


def _open(root, delta_timestamps=None, episodes=None, **kw):
    return LeRobotDataset(
        REPO, root=root, delta_timestamps=delta_timestamps, episodes=episodes, video_backend="pyav", **kw
    )


def _delta(root, n_obs_steps=2):
    return resolve_delta_timestamps(DiffusionConfig(n_obs_steps=n_obs_steps, horizon=8), _open(root).meta)


def _assert_same_item(a: dict, b: dict, where: str) -> None:
    assert set(a) == set(b), (where, set(a) ^ set(b))
    for k, v in a.items():
        if k == "task":
            assert v == b[k], where
            continue
        assert v.shape == b[k].shape and v.dtype == b[k].dtype, (where, k, v.shape, b[k].shape)
        assert torch.equal(v, b[k]), (where, k, float((v.float() - b[k].float()).abs().max()))


def test_generator_writes_camera_as_video(video_root):
    meta = _open(video_root).meta
    assert meta.video_keys == [CAM] and meta.features[CAM]["dtype"] == "video"
    assert (video_root / "videos" / CAM).is_dir()
    assert CAM not in _open(video_root).hf_dataset.column_names  # not a parquet image column


@pytest.mark.parametrize("n_obs_steps", [2, 1])
def test_cache_equals_lerobot_frame_by_frame(video_root, n_obs_steps):
    """Every window, pad mask and camera frame of the in-memory path equals LeRobotDataset.__getitem__
    (bit-identical: same decoder, same timestamps), also for an episodes= subset decoded in 2 processes."""
    dt = _delta(video_root, n_obs_steps)
    for episodes, workers in ((None, 0), (SUBSET, 2)):
        ds = _open(video_root, dt, episodes)
        win = InMemoryWindowDataset(ds, progress=False, num_workers=workers)
        assert len(win) == len(ds)
        pads = 0
        for row in range(len(ds)):
            ref = ds[row]
            got = win[int(ref["index"])]
            _assert_same_item(ref, got, f"episodes={episodes} row {row}")
            pads += int(ref[f"{CAM}_is_pad"].any()) if f"{CAM}_is_pad" in ref else 0
        if n_obs_steps == 2:
            assert pads > 0  # the windows at episode starts are padded and were compared
        batch = win.get_batch(win.indices[:7])
        _assert_same_item(batch, default_collate([ds[r] for r in range(7)]), "batch")


def test_memmap_cache_equals_memory_cache(video_root, tmp_path):
    ds = _open(video_root)
    mem = decode_video_cache(ds, progress=False)
    mm = decode_video_cache(ds, progress=False, memmap_dir=tmp_path / "cache")
    assert (tmp_path / "cache" / f"{CAM}.npy").exists()
    assert mem[CAM].dtype == torch.uint8 and mem[CAM].shape == (len(ds), 3, 32, 32)
    assert torch.equal(mem[CAM], mm[CAM])


def _budget_cfg(limit_gb, video_cache="memory"):
    return SimpleNamespace(continual=SimpleNamespace(in_memory_limit_gb=limit_gb, video_cache=video_cache))


def test_budget_too_small_names_the_flag_and_fallback(video_root, tmp_path):
    meta = _open(video_root).meta
    src = [SimpleNamespace(meta=meta, repo_id=REPO)]
    eps = [np.arange(meta.total_episodes)]
    with pytest.raises(ContinualConfigError) as e:
        check_in_memory_budget(_budget_cfg(1e-6), src, eps, tmp_path)
    msg = str(e.value)
    assert "--continual.in_memory_limit_gb=1e-06" in msg and "--continual.in_memory=false" in msg
    assert REPO in msg
    check_in_memory_budget(_budget_cfg(1.0), src, eps, tmp_path)  # fits: no error
    # memmap keeps the camera frames out of the memory budget (the low-dim columns still count)
    need = meta.total_frames * 3 * 32 * 32
    check_in_memory_budget(_budget_cfg(need / 2 / 1e9, "memmap"), src, eps, tmp_path)


def test_image_transforms_on_training_batches_equal_lerobot(video_root):
    from lerobot.transforms import ImageTransformsConfig

    tcfg = ImageTransformsConfig(enable=True, max_num_transforms=2, random_order=True)
    transforms = make_image_transforms(SimpleNamespace(dataset=SimpleNamespace(image_transforms=tcfg)))
    assert transforms is not None
    dt = _delta(video_root)
    win = ConcatWindowDataset([_open(video_root, dt)], progress=False)
    idx = [5, 0, 17, 30]
    plain = win.get_batch(idx)
    torch.manual_seed(3)
    ours = apply_image_transforms(win.get_batch(idx), transforms, [CAM])
    assert not torch.equal(ours[CAM], plain[CAM])  # augmented
    assert torch.equal(ours["action"], plain["action"])  # only cameras
    ref_ds = _open(video_root, dt, image_transforms=transforms)
    torch.manual_seed(3)
    ref = default_collate([ref_ds[i] for i in idx])
    torch.testing.assert_close(ours[CAM], ref[CAM], rtol=0, atol=1e-6)


def test_use_imagenet_stats_replaces_camera_stats(video_root):
    from lerobot.utils.constants import IMAGENET_STATS

    meta = _open(video_root).meta
    stats = with_imagenet_stats(meta.stats, meta)
    np.testing.assert_allclose(np.asarray(stats[CAM]["mean"]), IMAGENET_STATS["mean"])
    np.testing.assert_allclose(np.asarray(stats[CAM]["std"]), IMAGENET_STATS["std"])
    np.testing.assert_array_equal(stats["observation.state"]["mean"], meta.stats["observation.state"]["mean"])
    assert not np.allclose(
        np.asarray(meta.stats[CAM]["mean"]).reshape(-1), np.asarray(IMAGENET_STATS["mean"]).reshape(-1)
    )


def test_dataset_episodes_restrict_task_frames(video_root):
    meta = _open(video_root).meta
    full = split_by_task(meta, None, 0)
    split = split_by_task(meta, None, 0, episodes=[0, 2, 3])
    assert [e for t in split.tasks for e in split.episodes(t)] == [0, 2, 3]
    assert len(split.train_frames(split.tasks[0])) < len(full.train_frames(full.tasks[0]))
    with pytest.raises(ValueError, match="--dataset.episodes"):
        split_by_task(meta, None, 1, episodes=[0, 2, 3])  # task 0 keeps 1 episode, 1 held out
    with pytest.raises(ValueError, match="--dataset.episodes names episode"):
        split_by_task(meta, None, 0, episodes=[9])
    # the in-memory path loads just the episodes of the run's frames
    frames = {
        "t": SimpleNamespace(source=0, train_all=split.train_frames(split.tasks[1]), heldout=np.zeros(0, int))
    }
    src = SimpleNamespace(meta=meta, frame_offset=0)
    assert used_episodes(0, src, frames, everything=False).tolist() == [2, 3]


def test_streamed_loader_with_workers_returns_the_same_batches(video_root):
    dt = _delta(video_root)
    data = torch.utils.data.ConcatDataset([_open(video_root, dt)])
    frames = np.arange(len(data))
    sampler = ReplayBatchSampler(frames[:40], frames[40:], 6, 0.5, seed=0, task_index=1, num_batches=3)
    batches = list(sampler)
    got = {}
    for workers in (0, 2):
        cfg = SimpleNamespace(
            num_workers=workers,
            prefetch_factor=2,
            persistent_workers=True,
            dataloader_multiprocessing_context=None,
        )
        pf = BatchPrefetcher(data, cfg, None, [CAM])
        pf.start(batches, seed=0)
        assert pf.take([999]) is None  # not the next batch: the caller fetches it itself
        got[workers] = [pf.take(b) for b in batches]
        assert pf.take(batches[0]) is None  # exhausted
    for a, b, idx in zip(got[0], got[2], batches):
        _assert_same_item(a, b, "workers")
        _assert_same_item(a, default_collate([data[i] for i in idx]), "sync")


def _ctx(data, tmp_path, *, in_memory, workers, transforms=None):
    from lerobot_anchors.train.context import RunContext

    cfg = SimpleNamespace(
        continual=SimpleNamespace(in_memory=in_memory),
        num_workers=workers,
        prefetch_factor=2,
        persistent_workers=True,
        dataloader_multiprocessing_context=None,
    )
    ctx = RunContext(
        cfg=cfg, strategy=None, order=[], sources=[], global_frames=None, frames={}, steps_per_task=3, seed=0,
        out=tmp_path, accelerator=SimpleNamespace(num_processes=1, process_index=0), show_progress=False,
    )  # fmt: skip
    ctx.data, ctx.preprocessor = data, (lambda b: b)
    ctx.image_transforms, ctx.camera_keys = transforms, [CAM]
    return ctx


def test_run_context_hook_prefetches_and_augments_training_batches_only(video_root, tmp_path):
    """``sampler = ctx.start_batches(sampler, plan, n)`` (the one line the step loop needs): the streamed path
    reads the batches ahead in 2 workers and gives what the synchronous path gives; with transforms, only
    the training batches (the hook's items) are augmented, any other fetch (mining, held-out) is not."""
    from lerobot.transforms import ImageTransformsConfig

    dt = _delta(video_root)
    frames = np.arange(_open(video_root).meta.total_frames)
    sampler = ReplayBatchSampler(frames[:40], frames[40:], 4, 0.5, seed=0, task_index=0, num_batches=3)
    ctx = _ctx(torch.utils.data.ConcatDataset([_open(video_root, dt)]), tmp_path, in_memory=False, workers=2)
    for indices in ctx.start_batches(sampler, SimpleNamespace(selects=False), 0):
        _assert_same_item(ctx.batch_from_indices(list(indices)), ctx.batch_from_indices(indices), "hook")
    assert ctx.prefetcher is not None and ctx.prefetcher.take(sampler.batch(0)) is None  # all consumed

    tcfg = ImageTransformsConfig(enable=True, max_num_transforms=1)
    transforms = make_image_transforms(SimpleNamespace(dataset=SimpleNamespace(image_transforms=tcfg)))
    win = ConcatWindowDataset([_open(video_root, dt)], progress=False)
    ctx = _ctx(win, tmp_path, in_memory=True, workers=0, transforms=transforms)
    for indices in ctx.start_batches(sampler, SimpleNamespace(selects=False), 0):
        plain = ctx.batch_from_indices(list(indices))
        _assert_same_item(plain, win.get_batch(list(indices)), "unaugmented")
        assert not torch.equal(ctx.batch_from_indices(indices)[CAM], plain[CAM])


# ── a camera run killed mid-task resumes to the uninterrupted result ──────────────────────────────────

# A camera diffusion policy for the 32 px frames: ResNet18 from scratch (offline), group norm, no crop.
CAMERA_POLICY_FLAGS = [
    "--policy.crop_shape=null",
    "--policy.pretrained_backbone_weights=null",
    "--policy.use_group_norm=true",
    "--policy.spatial_softmax_num_keypoints=8",
]


@pytest.mark.integration
def test_camera_run_killed_mid_task_1_resumes_to_the_uninterrupted_result(video_root, tmp_path):
    """A two-task ``anchor`` run on the video dataset, killed (``os._exit``, nothing cleaned up) inside task 1
    one step after its ``--continual.save_freq`` checkpoint, then resumed: manifests, loss matrix, the
    weights of every checkpoint and of the end equal an uninterrupted run's. The memory-mapped video cache
    is rebuilt by the resumed process (decoded again into the same file, bit-identical). Each run is
    ``lerobot-continual-train``'s ``main()`` in a forked child of the test process (a real process the
    crash hook ends, no interpreter start)."""
    from reliability_helpers import CRASH_RC, outcome, run_train_forked
    from support import TINY_POLICY, cli_env

    from lerobot_anchors.train.state import CRASH_ENV

    meta = _open(video_root).meta
    tasks = list(meta.tasks.index)

    def args(out):
        return [
            f"--dataset.repo_id={REPO}", f"--dataset.root={video_root}", "--dataset.use_imagenet_stats=false",
            "--dataset.video_backend=pyav", *TINY_POLICY, *CAMERA_POLICY_FLAGS,
            "--continual.sampler=anchor", f"--continual.tasks=[{','.join(tasks)}]", "--continual.eval.enable=false",
            "--continual.buffer.budget=0.3", "--continual.miner.k=2", "--continual.steps_per_task=4",
            "--continual.save_freq=2", "--continual.video_cache=memmap",
            "--batch_size=4", "--log_freq=0", "--seed=5", f"--output_dir={out}",
        ]  # fmt: skip

    def check(res, rc):
        assert res.returncode == rc, f"exit {res.returncode}, expected {rc}:\n{res.stderr[-4000:]}"

    ref, run = tmp_path / "ref", tmp_path / "run"
    check(run_train_forked(args(ref), cli_env()), 0)
    # Task 1 is global steps 5..8; its save_freq checkpoint is 000006; the kill comes after step 7.
    check(run_train_forked(args(run), cli_env(**{CRASH_ENV: "step:7"})), CRASH_RC)
    state = json.loads((run / "continual" / "state.json").read_text())
    assert state["trained"] == [True, False]
    assert sorted(p.name for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == ["000002", "000004", "000006"]
    cache = run / "continual" / "video_cache" / "00" / f"{CAM}.npy"
    killed_mtime = cache.stat().st_mtime_ns
    check(run_train_forked([*args(run), "--resume=true"], cli_env(**{CRASH_ENV: None})), 0)

    got, want = outcome(run), outcome(ref)
    assert got["metrics_complete"] is True
    assert len(want["manifests"]) == 2 and "anchor" in set(want["manifests"][1].reasons.tolist())
    for a, b in zip(want["manifests"], got["manifests"]):
        assert a.equals(b)
    np.testing.assert_allclose(got["loss"], want["loss"], rtol=1e-6)  # NaN (not trained yet) where both are
    assert got["checkpoints"] == want["checkpoints"] and set(got["checkpoints"]) >= {"000006", "000008"}
    assert got["weights"] == want["weights"]
    # the video cache was decoded again by the resumed process, into the same bytes as the reference's
    assert cache.stat().st_mtime_ns > killed_mtime
    ref_cache = ref / "continual" / "video_cache" / "00" / f"{CAM}.npy"
    assert np.array_equal(np.load(cache, mmap_mode="r"), np.load(ref_cache, mmap_mode="r"))
