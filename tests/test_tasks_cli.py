"""``lerobot-anchors-tasks``: the task strings of real LeRobot datasets, with counts a run would see."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import lowdim_dataset

from lerobot_anchors.cli.tasks import main

TASKS = ["pick the red cube", "place it in the bowl"]


@pytest.fixture(scope="module")
def two_datasets(session_cache) -> tuple[Path, Path]:
    """A two-task dataset (3 episodes each, 12 frames) and a one-task dataset with episodes of 9 frames
    (shared by the session: read only)."""
    _, a = lowdim_dataset(session_cache, "local/a", tasks=TASKS, episodes_per_task=3, length=12)
    _, b = lowdim_dataset(session_cache, "local/b", tasks=["open the drawer"], episodes_per_task=2, length=9)
    return a, b


def _run(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_lists_tasks_with_episode_and_frame_counts(two_datasets, capsys):
    a, _ = two_datasets
    code, out, _ = _run(capsys, "--dataset.repo_id=local/a", f"--dataset.root={a}", "--json=true")
    assert code == 0
    listing = json.loads(out)
    from lerobot.datasets import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/a", root=a)
    eps = meta.episodes.to_pandas()
    assert [t["task"] for t in listing["tasks"]] == TASKS
    for t in listing["tasks"]:  # counted from the episodes table of the metadata itself
        mine = eps[[t["task"] in ts for ts in eps["tasks"]]]
        assert t["episodes"] == len(mine) == 3
        assert t["frames"] == int(mine["length"].sum()) == 36
        assert (t["train_episodes"], t["heldout_episodes"]) == (2, 1)  # the default --heldout_episodes=1
        assert t["train_frames"] + t["heldout_frames"] == t["frames"]
    assert listing["datasets"] == [
        {"repo_id": "local/a", "episodes": 6, "frames": 72, "fps": 10, "cameras": []}
    ]

    code, out, _ = _run(capsys, "--dataset.repo_id=local/a", f"--dataset.root={a}")
    assert code == 0
    assert "pick the red cube" in out and "place it in the bowl" in out
    assert "'--continual.tasks=[pick the red cube,place it in the bowl]'" in out  # ready to paste


def test_several_datasets_and_heldout_episodes(two_datasets, capsys):
    a, b = two_datasets
    code, out, _ = _run(
        capsys, "--dataset.repo_id=local/a", f"--dataset.root={a}", f"--datasets=[local/b@{b}]",
        "--heldout_episodes=2", "--json=true",
    )
    assert code == 0, out
    listing = json.loads(out)
    by_task = {t["task"]: t for t in listing["tasks"]}
    assert [t["task"] for t in listing["tasks"]] == [*TASKS, "open the drawer"]
    drawer = by_task["open the drawer"]
    assert (drawer["dataset"], drawer["episodes"], drawer["frames"]) == ("local/b", 2, 18)
    assert drawer["trainable"] is False and drawer["train_episodes"] == 0  # 2 episodes, 2 held out
    assert by_task[TASKS[0]]["train_frames"] == 12 and by_task[TASKS[0]]["trainable"]

    code, out, _ = _run(
        capsys, "--dataset.repo_id=local/a", f"--dataset.root={a}", f"--datasets=[local/b@{b}]",
        "--heldout_episodes=2",
    )
    assert code == 0 and "keep no training episode with --continual.heldout_episodes=2" in out


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--dataset.root=/"], "--dataset.root needs --dataset.repo_id"),
        ([], "no dataset: pass --dataset.repo_id"),
        (["--dataset.repo_id=local/a", "--dataset.root=/"], "is not a LeRobot dataset folder"),
        (["--dataset.repo_id=nonsense"], "'<user>/<name>'"),
        (["--bogus=1"], "unrecognized arguments"),
    ],
)
def test_bad_flags_exit_2_with_the_flag(capsys, args, needle):
    code, _, err = _run(capsys, *args)
    assert code == 2 and needle in err and "Traceback" not in err, err


def test_data_a_run_cannot_split_is_refused(two_datasets, tmp_path, capsys):
    a, _ = two_datasets
    # the same task string in two datasets
    code, _, err = _run(capsys, "--dataset.repo_id=local/a", f"--dataset.root={a}", f"--datasets=[local/a2@{a}]")
    assert code == 2 and "'pick the red cube' is in datasets ['local/a', 'local/a2']" in err

    # an episode recorded with two task strings
    from lerobot.datasets import LeRobotDataset

    features = {"observation.state": {"dtype": "float32", "shape": (2,), "names": None},
                "action": {"dtype": "float32", "shape": (2,), "names": None}}
    ds = LeRobotDataset.create("local/mixed", fps=10, features=features, root=tmp_path / "mixed", use_videos=False)
    for i in range(4):
        ds.add_frame({"observation.state": np.zeros(2, np.float32), "action": np.zeros(2, np.float32),
                      "task": TASKS[i // 2]})
    ds.save_episode()
    ds.finalize()
    code, _, err = _run(capsys, "--dataset.repo_id=local/mixed", f"--dataset.root={tmp_path / 'mixed'}")
    assert code == 2 and "Episode 0 has 2 tasks" in err and "Re-record or split" in err, err


def test_console_script_is_declared():
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "lerobot-anchors-tasks"]
    assert ep.value == "lerobot_anchors.cli.tasks:main"
