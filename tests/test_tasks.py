"""Task splits, task orders, feature checks and multi-dataset offsets on real LeRobot metadata."""

from __future__ import annotations

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

from lerobot_anchors.data.tasks import (
    GlobalFrames,
    MultiDatasetIndex,
    check_same_features,
    split_by_task,
    task_order,
)

TASKS = ["open the drawer", "close the drawer", "press the button"]
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": ["ax", "ay"]},
}
# 3 tasks x 4 episodes; episode e has task TASKS[e % 3] and length LENGTHS[e].
LENGTHS = [5, 7, 6, 8, 5, 9, 6, 5, 7, 8, 6, 5]


def _write(root, lengths, tasks_of_episode, features=FEATURES, repo_id="local/tasks"):
    """``tasks_of_episode[e]`` is a task string, or a list of per-frame strings (a multi-task episode)."""
    ds = LeRobotDataset.create(
        repo_id, fps=10, features=features, root=root, use_videos=False, video_backend="pyav"
    )
    for ep, length in enumerate(lengths):
        task = tasks_of_episode[ep]
        for t in range(length):
            frame = {k: np.full(ft["shape"], ep + t / 100, dtype=np.float32) for k, ft in features.items()}
            frame["task"] = task[t % len(task)] if isinstance(task, list) else task
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return LeRobotDatasetMetadata(repo_id, root=root)


@pytest.fixture(scope="module")
def meta(tmp_path_factory):
    return _write(
        tmp_path_factory.mktemp("tasks") / "ds", LENGTHS, [TASKS[e % 3] for e in range(len(LENGTHS))]
    )


def _starts():
    return np.concatenate([[0], np.cumsum(LENGTHS)])


def test_episodes_frames_and_heldout(meta):
    split = split_by_task(meta, ["press the button", "open the drawer"], heldout_episodes=1)
    assert split.tasks == ["press the button", "open the drawer"]
    assert split.available_tasks == TASKS
    starts = _starts()
    for pos, task in enumerate(TASKS):
        if task not in split.tasks:
            continue
        eps = [e for e in range(12) if e % 3 == pos]
        assert split.episodes(task).tolist() == eps
        assert split.train_episodes(task).tolist() == eps[:-1]
        assert split.heldout_episodes(task).tolist() == eps[-1:]
        assert split.frame_ranges(task) == [(starts[e], starts[e + 1]) for e in eps]
        train = np.concatenate([np.arange(starts[e], starts[e + 1]) for e in eps[:-1]])
        np.testing.assert_array_equal(split.train_frames(task), train)
        held = np.arange(starts[eps[-1]], starts[eps[-1] + 1])
        np.testing.assert_array_equal(split.heldout_frames(task), held)
        assert len(np.intersect1d(split.train_frames(task), split.heldout_frames(task))) == 0
    assert split.episode_of_frame.shape == (sum(LENGTHS),)
    np.testing.assert_array_equal(split.episode_of_frame, np.repeat(np.arange(12), LENGTHS))
    with pytest.raises(KeyError, match="close the drawer"):
        split.train_frames("close the drawer")


def test_frames_agree_with_the_index_column(meta, tmp_path):
    """Global frames of each task are exactly the rows whose `task` is that task (LeRobot's own view)."""
    ds = LeRobotDataset("local/tasks", root=meta.root, video_backend="pyav")
    split = split_by_task(ds, None, heldout_episodes=0)
    assert split.tasks == TASKS
    hf = ds.hf_dataset.with_format("numpy", columns=["index", "task_index"])[:]
    for task in TASKS:
        task_index = int(ds.meta.tasks.loc[task, "task_index"])
        want = np.sort(hf["index"][hf["task_index"] == task_index])
        np.testing.assert_array_equal(split.train_frames(task), want)
        assert len(split.heldout_frames(task)) == 0


def test_heldout_errors(meta):
    with pytest.raises(ValueError, match=r"'open the drawer' has 4 episode.*--continual.heldout_episodes"):
        split_by_task(meta, TASKS, heldout_episodes=4)
    split = split_by_task(meta, TASKS, heldout_episodes=3)
    assert all(len(split.train_episodes(t)) == 1 for t in TASKS)
    with pytest.raises(ValueError, match="--continual.heldout_episodes must be >= 0"):
        split_by_task(meta, TASKS, heldout_episodes=-1)
    with pytest.raises(ValueError, match=r"\['stack the cups'\] are not in the dataset"):
        split_by_task(meta, ["open the drawer", "stack the cups"], heldout_episodes=1)


def test_multi_task_episode_is_named(tmp_path):
    tasks_of_episode = ["open the drawer", ["open the drawer", "close the drawer"], "close the drawer"]
    meta = _write(tmp_path / "mixed", [4, 4, 4], tasks_of_episode, repo_id="local/mixed")
    with pytest.raises(ValueError, match="Episode 1 has 2 tasks"):
        split_by_task(meta, None, heldout_episodes=0)


def test_task_order():
    assert task_order(TASKS, None) == TASKS
    orders = {seed: task_order(TASKS, seed) for seed in (0, 1, 2)}
    for seed, order in orders.items():
        assert sorted(order) == sorted(TASKS)
        assert task_order(TASKS, seed) == order  # deterministic
        perm = np.random.default_rng(seed).permutation(3)
        assert order == [TASKS[i] for i in perm]
    assert orders[0] != TASKS  # seed 0 draws a permutation, it is not "keep the order"
    ten = [f"task {i}" for i in range(10)]
    assert len({tuple(task_order(ten, s)) for s in (0, 1, 2)}) == 3
    with pytest.raises(ValueError, match="duplicate"):
        task_order(["a", "a"], 0)


def test_check_same_features(meta, tmp_path):
    same = _write(tmp_path / "same", [3, 4], TASKS[:2], repo_id="local/same")
    check_same_features({"a": meta, "b": same})
    wide = {**FEATURES, "action": {"dtype": "float32", "shape": (3,), "names": None}}
    other = _write(tmp_path / "wide", [3], TASKS[:1], features=wide, repo_id="local/wide")
    with pytest.raises(
        ValueError,
        match=r"Feature 'action' differs in shape: \[2\] in dataset 'a' vs \[3\] in dataset 'wide'",
    ):
        check_same_features({"a": meta, "b": same, "wide": other})
    renamed = {**FEATURES, "action": {"dtype": "float32", "shape": (2,), "names": ["vx", "vy"]}}
    other = _write(tmp_path / "renamed", [3], TASKS[:1], features=renamed, repo_id="local/renamed")
    with pytest.raises(ValueError, match=r"'action' differs in names.*'a'.*'renamed'"):
        check_same_features({"a": meta, "renamed": other})
    extra = {**FEATURES, "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None}}
    other = _write(tmp_path / "extra", [3], TASKS[:1], features=extra, repo_id="local/extra")
    with pytest.raises(
        ValueError,
        match=r"'observation.environment_state' is in dataset 'extra' but missing from dataset 'a'",
    ):
        check_same_features({"a": meta, "extra": other})


def test_multi_dataset_index_round_trip(meta, tmp_path):
    second = _write(
        tmp_path / "second",
        [3, 4, 5],
        ["close the drawer", "wipe the table", "close the drawer"],
        repo_id="local/second",
    )
    index = MultiDatasetIndex.from_metas([meta, second])
    n = sum(LENGTHS)
    assert index.sizes == (n, 12) and index.total == n + 12
    assert (
        index.to_global(1, 0) == n
        and index.to_local(n + 11) == (1, 11)
        and index.to_local(n - 1) == (0, n - 1)
    )
    rng = np.random.default_rng(0)
    g = rng.integers(0, index.total, size=200)
    pos, local = index.to_local(g)
    np.testing.assert_array_equal(index.to_global(pos, local), g)
    for bad in (-1, index.total):
        with pytest.raises(IndexError):
            index.to_local(bad)
    with pytest.raises(IndexError):
        index.to_global(0, n)

    split = split_by_task([meta, second], ["close the drawer"], heldout_episodes=1)
    assert split.available_tasks == TASKS + ["wipe the table"]
    # close the drawer: episodes 1, 4, 7, 10 of the first dataset and 0, 2 of the second (ids 12 and 14).
    assert split.episodes("close the drawer").tolist() == [1, 4, 7, 10, 12, 14]
    assert split.heldout_episodes("close the drawer").tolist() == [14]
    np.testing.assert_array_equal(split.heldout_frames("close the drawer"), np.arange(n + 7, n + 12))
    # One episode offset per dataset, as GlobalFrames.episode_offsets (no trailing total).
    assert split.episode_of_frame[n + 3] == 13 and split.episode_offsets.tolist() == [0, 12]
    frames = GlobalFrames.from_metas([meta, second])
    np.testing.assert_array_equal(split.episode_offsets, frames.episode_offsets)
    np.testing.assert_array_equal(split.index.offsets, frames.frame_offsets)
    assert frames.frame_offsets.tolist() == [0, n]
    assert split.dataset_of_episode(np.arange(15)).tolist() == [0] * 12 + [1] * 3
    with pytest.raises(ValueError, match="'wipe the table' has 1 episode"):
        split_by_task([meta, second], ["wipe the table"], heldout_episodes=1)
    split = split_by_task([meta, second], ["wipe the table"], heldout_episodes=0)
    np.testing.assert_array_equal(split.train_frames("wipe the table"), np.arange(n + 3, n + 7))
