"""InMemoryWindowDataset must return exactly what LeRobotDataset returns, frame by frame and batched."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from torch.utils.data import BatchSampler, DataLoader, SequentialSampler, default_collate

from lerobot_anchors.data.windows import (
    ConcatWindowDataset,
    InMemoryWindowDataset,
    fits_in_memory,
    frames_in_memory_bytes,
    make_batch_loader,
)

torch.set_num_threads(1)

FPS = 10
TASKS = ["push the red block", "push the green block", "push the blue block"]
LOW_DIM = {
    "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
    "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": ["ax", "ay"]},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
}
# 3 tasks x 4 episodes, lengths 20-35; task of episode e is TASKS[e % 3].
LENGTHS = [20, 35, 27, 22, 31, 24, 33, 21, 29, 26, 35, 23]
SUBSET = [7, 0, 11, 4, 5]  # unsorted on purpose: LeRobot keeps the parquet (episode) order


def _write(root, features, lengths, tasks, seed=0, repo_id="local/test", use_videos=False) -> None:
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        repo_id, fps=FPS, features=features, root=root, use_videos=use_videos, video_backend="pyav"
    )
    for ep, length in enumerate(lengths):
        for t in range(length):
            frame = {}
            for key, ft in features.items():
                if ft["dtype"] == "bool":
                    frame[key] = np.array([t == length - 1])
                elif ft["dtype"] in ("image", "video"):
                    frame[key] = rng.integers(0, 256, size=ft["shape"], dtype=np.uint8)
                else:
                    frame[key] = rng.normal(size=ft["shape"]).astype(np.float32)
            frame["task"] = tasks[ep % len(tasks)]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("windows") / "lowdim"
    _write(path, LOW_DIM, LENGTHS, TASKS)
    return path


@pytest.fixture(scope="module")
def delta_timestamps(root):
    """The windows a diffusion policy with n_obs_steps=2, horizon=16 asks LeRobot for."""
    meta = LeRobotDataset("local/test", root=root, video_backend="pyav").meta
    dt = resolve_delta_timestamps(DiffusionConfig(n_obs_steps=2, horizon=16), meta)
    assert dt["observation.state"] == pytest.approx([-0.1, 0.0])
    assert dt["observation.environment_state"] == pytest.approx([-0.1, 0.0])
    assert dt["action"] == pytest.approx([i / 10 for i in range(-1, 15)])
    return dt


def _load(root, delta_timestamps, episodes=None, repo_id="local/test"):
    return LeRobotDataset(
        repo_id, root=root, delta_timestamps=delta_timestamps, episodes=episodes, video_backend="pyav"
    )


def _assert_same_item(expected: dict, got: dict, where: str) -> None:
    assert list(got) == list(expected), f"{where}: keys {list(got)} != {list(expected)}"
    for key, value in expected.items():
        if isinstance(value, str):
            assert got[key] == value, f"{where}: {key}"
            continue
        assert isinstance(got[key], torch.Tensor), f"{where}: {key} is {type(got[key])}"
        assert got[key].dtype == value.dtype, f"{where}: {key} dtype {got[key].dtype} != {value.dtype}"
        assert got[key].shape == value.shape, f"{where}: {key} shape {got[key].shape} != {value.shape}"
        assert torch.equal(got[key], value), f"{where}: {key} values differ"


def _assert_same_batch(expected: dict, got: dict) -> None:
    assert list(got) == list(expected)
    for key, value in expected.items():
        if isinstance(value, list):
            assert got[key] == value, key
        else:
            assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
            assert torch.equal(got[key], value), key


@pytest.mark.parametrize("episodes", [None, SUBSET], ids=["all", "subset"])
def test_every_frame_matches_lerobot(root, delta_timestamps, episodes):
    ds = _load(root, delta_timestamps, episodes)
    mem = InMemoryWindowDataset(ds)
    assert len(mem) == len(ds)
    to_row = ds.absolute_to_relative_idx
    pads_seen = 0
    for row in range(len(ds)):
        expected = ds[row]
        g = int(expected["index"])
        assert (to_row[g] if to_row is not None else g) == row
        got = mem[g]
        _assert_same_item(expected, got, f"frame {g}")
        pads_seen += int(got["action_is_pad"].sum()) + int(got["observation.state_is_pad"].sum())
    # Every episode starts with one padded obs step and ends with 15 padded action steps at least.
    assert pads_seen > 0
    if episodes is None:
        assert sorted(mem.indices.tolist()) == list(range(sum(LENGTHS)))


def test_padding_repeats_episode_boundary_frames(root, delta_timestamps):
    """LeRobot clamps the query index into the episode: padded steps repeat the first / last frame."""
    ds = _load(root, delta_timestamps)
    mem = InMemoryWindowDataset(ds)
    start, end = int(ds.meta.episodes[1]["dataset_from_index"]), int(ds.meta.episodes[1]["dataset_to_index"])
    first = mem[start]
    assert first["observation.state_is_pad"].tolist() == [True, False]
    assert torch.equal(first["observation.state"][0], first["observation.state"][1])
    last = mem[end - 1]
    assert last["action_is_pad"].tolist() == [False, False] + [True] * 14
    raw_last_action = ds.hf_dataset[end - 1]["action"]
    assert torch.equal(last["action"][-1], raw_last_action)
    assert torch.equal(last["action"][1], raw_last_action)
    assert int(last["episode_index"]) == 1 and int(last["frame_index"]) == LENGTHS[1] - 1


@pytest.mark.parametrize("episodes", [None, SUBSET], ids=["all", "subset"])
def test_batched_paths_equal_default_collate(root, delta_timestamps, episodes):
    ds = _load(root, delta_timestamps, episodes)
    mem = InMemoryWindowDataset(ds)
    rng = np.random.default_rng(1)
    starts = ds.meta.episodes["dataset_from_index"]
    ends = ds.meta.episodes["dataset_to_index"]
    boundaries = [i for i in [*starts, *(e - 1 for e in ends)] if i in set(mem.indices.tolist())]
    indices = np.concatenate([boundaries, rng.choice(mem.indices, size=40)]).astype(np.int64)
    rng.shuffle(indices)
    expected = default_collate([mem[int(i)] for i in indices])
    to_row = ds.absolute_to_relative_idx
    lerobot = default_collate([ds[to_row[int(i)] if to_row else int(i)] for i in indices])
    _assert_same_batch(lerobot, expected)

    _assert_same_batch(expected, mem.get_batch(indices))
    _assert_same_batch(expected, mem.get_batch(torch.as_tensor(indices)))
    _assert_same_batch(expected, default_collate(mem.__getitems__(indices.tolist())))
    # A plain DataLoader with a batch_sampler (it calls __getitems__, then default_collate) ...
    sampler = [indices[:17].tolist(), indices[17:].tolist()]
    via_loader = list(DataLoader(mem, batch_sampler=sampler))
    # ... and the no-collation loader give the same batches.
    via_fast = list(make_batch_loader(mem, sampler))
    for got_a, got_b, part in zip(via_loader, via_fast, sampler):
        want = default_collate([mem[i] for i in part])
        _assert_same_batch(want, got_a)
        _assert_same_batch(want, got_b)


def test_index_errors_name_the_frame(root, delta_timestamps):
    mem = InMemoryWindowDataset(_load(root, delta_timestamps, SUBSET))
    outside = next(i for i in range(sum(LENGTHS)) if i not in set(mem.indices.tolist()))
    with pytest.raises(IndexError, match=rf"Frame index {outside} .*episodes= subset"):
        mem[outside]
    with pytest.raises(IndexError, match="Frame index -1"):
        mem.get_batch([int(mem.indices[0]), -1])
    with pytest.raises(IndexError, match=f"Frame index {sum(LENGTHS)}"):
        mem[sum(LENGTHS)]
    with pytest.raises(TypeError, match="get_batch"):
        mem[[1, 2]]


def test_delta_indices_default_and_override(root, delta_timestamps):
    ds = _load(root, delta_timestamps)
    assert InMemoryWindowDataset(ds).delta_indices == ds.reader.delta_indices
    plain = _load(root, None)
    no_windows = InMemoryWindowDataset(ds, delta_indices={})
    for g in (0, 19, 20, 100):
        _assert_same_item(plain[g], no_windows[g], f"frame {g}")
    with pytest.raises(KeyError, match="observation.nope"):
        InMemoryWindowDataset(ds, delta_indices={"observation.nope": [0]})


def test_memory_estimate(root, delta_timestamps):
    ds = _load(root, delta_timestamps)
    mem = InMemoryWindowDataset(ds)
    assert frames_in_memory_bytes(ds.meta) == mem.nbytes
    sub = InMemoryWindowDataset(_load(root, delta_timestamps, SUBSET))
    assert frames_in_memory_bytes(ds.meta, episodes=SUBSET) == sub.nbytes
    assert fits_in_memory(ds.meta, limit_bytes=mem.nbytes)
    assert not fits_in_memory(ds.meta, limit_bytes=mem.nbytes - 1)


def test_parquet_images_match_lerobot(tmp_path):
    features = {
        **LOW_DIM,
        "observation.images.top": {
            "dtype": "image",
            "shape": (12, 10, 3),
            "names": ["height", "width", "channels"],
        },
    }
    _write(tmp_path / "img", features, [6, 9], TASKS[:2], repo_id="local/img")
    dt = {"observation.images.top": [-0.1, 0.0], "observation.state": [-0.1, 0.0], "action": [0.0, 0.1, 0.2]}
    ds = _load(tmp_path / "img", dt, repo_id="local/img")
    mem = InMemoryWindowDataset(ds)
    assert mem._columns["observation.images.top"].dtype == torch.uint8
    for row in range(len(ds)):
        _assert_same_item(ds[row], mem[row], f"frame {row}")
    expected = default_collate([ds[i] for i in [0, 5, 6, 14]])
    _assert_same_batch(expected, mem.get_batch([0, 5, 6, 14]))
    assert frames_in_memory_bytes(ds.meta) == mem.nbytes


def test_video_features_are_served_and_sized_like_images(tmp_path):
    """Video cameras are decoded once (data/video_cache.py) and counted as uint8 in the estimate; the
    frame-by-frame comparison with LeRobot on a generated video dataset is in tests/test_video.py."""
    features = {
        "observation.state": LOW_DIM["observation.state"],
        "action": LOW_DIM["action"],
        "observation.images.cam": {
            "dtype": "video",
            "shape": (48, 64, 3),
            "names": ["height", "width", "channels"],
        },
    }
    # SVT-AV1 dies (SIGFPE) on tiny frames such as 16x16; 48x64 encodes fine.
    _write(tmp_path / "vid", features, [4, 3], TASKS[:1], repo_id="local/vid", use_videos=True)
    ds = _load(tmp_path / "vid", None, repo_id="local/vid")
    mem = InMemoryWindowDataset(ds, progress=False)
    assert frames_in_memory_bytes(ds.meta) == mem.nbytes
    assert fits_in_memory(ds.meta, limit_bytes=mem.nbytes)
    assert not fits_in_memory(ds.meta, limit_bytes=mem.nbytes - 1)
    _assert_same_batch(default_collate([ds[i] for i in range(7)]), mem.get_batch(list(range(7))))


def test_concat_offsets_tasks_and_mismatch(root, delta_timestamps, tmp_path):
    other_tasks = ["push the green block", "open the drawer"]
    _write(tmp_path / "b", LOW_DIM, [12, 15, 11], other_tasks, seed=3, repo_id="local/b")
    a = _load(root, delta_timestamps)
    b = _load(tmp_path / "b", delta_timestamps, repo_id="local/b")
    cat = ConcatWindowDataset([a, InMemoryWindowDataset(b)])
    n_a = sum(LENGTHS)
    assert cat.index.sizes == (n_a, 38) and len(cat) == n_a + 38
    assert cat.tasks == TASKS + ["open the drawer"]

    indices = [n_a + 0, 3, n_a + 37, 0, n_a + 12, n_a - 1, 50]
    batch = cat.get_batch(indices)
    assert batch["index"].tolist() == indices
    assert batch["dataset_index"].tolist() == [1, 0, 1, 0, 1, 0, 0]
    for pos, g in enumerate(indices):
        dataset_pos, local = cat.index.to_local(g)
        want = (a if dataset_pos == 0 else b)[local]
        for key, value in want.items():
            if key in ("index", "task_index"):
                continue
            got = batch[key][pos]
            assert got == value if key == "task" else torch.equal(got, value), (g, key)
        assert cat.tasks[int(batch["task_index"][pos])] == want["task"]
    single = cat[n_a + 5]  # episode 0 of b
    assert int(single["index"]) == n_a + 5 and single["task"] == "push the green block"
    assert int(single["task_index"]) == 1  # "push the green block" is task 1 of dataset a, task 0 of b
    _assert_same_batch(default_collate([cat[i] for i in indices]), batch)

    # A dataset whose action has another shape cannot be concatenated.
    wide = {**LOW_DIM, "action": {"dtype": "float32", "shape": (3,), "names": None}}
    _write(tmp_path / "c", wide, [5], TASKS[:1], repo_id="local/c")
    c = _load(tmp_path / "c", None, repo_id="local/c")
    with pytest.raises(ValueError, match=r"'action' differs in shape.*0:local/test.*2:local/c"):
        ConcatWindowDataset([a, b, c], delta_indices={})


def test_plain_dataloader_sequential_batches(root, delta_timestamps):
    """The stock DataLoader pattern over global indices (a BatchSampler over .indices)."""
    ds = _load(root, delta_timestamps, SUBSET)
    mem = InMemoryWindowDataset(ds)
    sampler = BatchSampler(SequentialSampler(mem.indices.tolist()), batch_size=32, drop_last=False)
    batches = list(DataLoader(mem, batch_sampler=[[int(mem.indices[i]) for i in b] for b in sampler]))
    assert sum(len(b["task"]) for b in batches) == len(ds)
    first = batches[0]
    lerobot = default_collate([ds[i] for i in range(32)])
    _assert_same_batch(lerobot, first)
