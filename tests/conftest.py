"""Shared fixtures: tiny real LeRobot datasets built locally (no hub)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")

TINY_TASKS = ["reach the left target", "reach the right target", "reach the far target"]


def make_lowdim_dataset(
    root: Path,
    repo_id: str = "local/tiny",
    tasks=TINY_TASKS,
    episodes_per_task: int = 4,
    length: int = 30,
    seed=0,
):
    """A real LeRobot v3 dataset: state (4), env state (6), action (2); each task pushes the action one way."""
    from lerobot.datasets import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    directions = {
        t: np.array([np.cos(a), np.sin(a)], np.float32)
        for t, a in zip(tasks, np.linspace(0, np.pi, len(tasks)))
    }
    for ep in range(episodes_per_task * len(tasks)):
        task = tasks[ep % len(tasks)]
        pos = rng.normal(size=2).astype(np.float32) * 0.1
        for _ in range(length):
            act = directions[task] * 0.1 + rng.normal(size=2).astype(np.float32) * 0.01
            ds.add_frame(
                {
                    "observation.state": np.concatenate([pos, act]).astype(np.float32),
                    "observation.environment_state": np.concatenate([pos, -pos, [0.0, 1.0]]).astype(
                        np.float32
                    ),
                    "action": act,
                    "task": task,
                }
            )
            pos = pos + act
        ds.save_episode()
    ds.finalize()
    return ds


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> tuple[str, Path]:
    root = tmp_path_factory.mktemp("data") / "tiny"
    make_lowdim_dataset(root)
    return "local/tiny", root
