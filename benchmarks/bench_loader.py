"""Per-batch cost of LeRobot's ``__getitem__`` + ``default_collate`` vs the in-memory window paths.

Builds (or reuses, with ``--root``) a low-dim LeRobot dataset of ~20k frames, loads it with the delta
windows a diffusion policy uses (n_obs_steps=2, horizon=16) and times random batches:

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv/bin/python benchmarks/bench_loader.py

Paths timed: LeRobot ``[ds[i] for i in b]`` + ``default_collate`` (the stock ``num_workers=0`` loader),
``InMemoryWindowDataset.get_batch(b)``, ``__getitems__`` + ``default_collate`` (what a plain
``DataLoader(ds, batch_sampler=...)`` does) and iterating :func:`make_batch_loader`.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
    "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
}
FPS = 10


def build_dataset(root: Path, n_frames: int, episode_length: int, seed: int = 0) -> None:
    """Write a low-dim dataset of ``n_frames`` frames in episodes of ``episode_length`` (3 tasks)."""
    from lerobot.datasets import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        "local/bench", fps=FPS, features=FEATURES, root=root, use_videos=False, video_backend="pyav"
    )
    tasks = ["task a", "task b", "task c"]
    n_eps = max(1, n_frames // episode_length)
    for ep in range(n_eps):
        data = {
            k: rng.normal(size=(episode_length, *ft["shape"])).astype(np.float32)
            for k, ft in FEATURES.items()
        }
        for t in range(episode_length):
            frame = {k: data[k][t] for k in ("observation.state", "observation.environment_state", "action")}
            frame["next.success"] = np.array([t == episode_length - 1])
            frame["task"] = tasks[ep % len(tasks)]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def _time(fn, n: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=None, help="dataset folder (built here if missing)")
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lerobot-batches", type=int, default=10)
    parser.add_argument("--fast-batches", type=int, default=300)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)

    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.data.windows import InMemoryWindowDataset, make_batch_loader

    tmp = None
    root = args.root
    if root is None:
        tmp = Path(tempfile.mkdtemp(prefix="bench_loader_"))
        root = tmp / "ds"
    try:
        if not root.exists():
            t0 = time.perf_counter()
            build_dataset(root, args.frames, args.episode_length)
            print(f"built {args.frames} frames in {time.perf_counter() - t0:.1f} s at {root}")
        delta_timestamps = {
            "observation.state": [-0.1, 0.0],
            "observation.environment_state": [-0.1, 0.0],
            "action": [i / FPS for i in range(-1, 15)],
        }
        ds = LeRobotDataset("local/bench", root=root, delta_timestamps=delta_timestamps, video_backend="pyav")
        t0 = time.perf_counter()
        mem = InMemoryWindowDataset(ds, progress=False)
        load_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)

        def batch() -> np.ndarray:
            return rng.choice(mem.indices, size=args.batch_size, replace=False)

        t_lerobot = _time(lambda: default_collate([ds[int(i)] for i in batch()]), args.lerobot_batches)
        t_get = _time(lambda: mem.get_batch(batch()), args.fast_batches)
        t_items = _time(lambda: default_collate(mem.__getitems__(batch())), args.fast_batches)
        sampler = [batch() for _ in range(args.fast_batches)]
        loader = make_batch_loader(mem, sampler)
        start = time.perf_counter()
        for _ in loader:
            pass
        t_loader = (time.perf_counter() - start) / len(sampler)

        print(f"dataset: {len(ds)} frames, in-memory load {load_s:.2f} s, {mem.nbytes / 1e6:.1f} MB")
        print(f"batch size {args.batch_size}, torch threads 1")
        print(f"LeRobot __getitem__ + default_collate : {t_lerobot * 1e3:8.2f} ms/batch")
        print(
            f"InMemory get_batch                    : {t_get * 1e3:8.3f} ms/batch  ({t_lerobot / t_get:6.0f}x)"
        )
        print(
            f"InMemory __getitems__ + default_collate: {t_items * 1e3:8.3f} ms/batch  ({t_lerobot / t_items:6.0f}x)"
        )
        print(
            f"make_batch_loader iteration           : {t_loader * 1e3:8.3f} ms/batch  ({t_lerobot / t_loader:6.0f}x)"
        )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
