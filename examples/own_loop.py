"""Continual learning with replay inside your own training loop (no accelerate, no lerobot-train).

The loop below is plain PyTorch; :class:`lerobot_anchors.api.ContinualReplay` supplies what the continual
trainer would: each task boundary's replay buffer (``anchor``: Memory Anchors mined with the policy as it
stands before the task) and a DataLoader of mixed current/replay batches of LeRobot dataset items.

::

    # a policy already trained on the first task (e.g. a continual run's task checkpoint), new tasks after it
    python examples/own_loop.py --dataset=me/kitchen@data/kitchen \\
        --policy_path=outputs/run/checkpoints/task_00_pick_the_cup/pretrained_model --first_task=1 \\
        --sampler=anchor --budget=0.05 --steps_per_task=2000 --batch_size=64 --output_dir=outputs/own_loop

    # or from scratch with a small diffusion policy, every task of the dataset in order
    python examples/own_loop.py --dataset=local/tiny@data/tiny --steps_per_task=200 --output_dir=outputs/own

For the same dataset, seed, buffer flags and policy weights at the boundary, the manifests and batches are
those ``lerobot-train --continual.*`` builds (``tests/test_own_data.py`` runs this script against it, on a
low-dim and on a camera video dataset). Camera videos (what ``lerobot-record`` writes) are decoded once into
the CLI's in-memory video cache, in ``--num_workers`` processes.
Outputs under ``--output_dir``: ``continual/tasks/<NN>_<slug>/`` (buffer manifest, mining report, and this
script's ``own_loop.json``: the first batches' frame indices, replay counts, losses, held-out losses) and
``checkpoints/task_<NN>_<slug>/pretrained_model`` (``lerobot-eval --policy.path=`` loads it).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

import numpy as np
import torch

from lerobot_anchors.api import ContinualReplay
from lerobot_anchors.utils import slugify

logger = logging.getLogger("own_loop")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, action="append", help="repo_id@root (repeat for several datasets)")
    p.add_argument("--tasks", default=None, help="task strings in training order, separated by '|' (default: all)")
    p.add_argument("--policy_path", default=None, help="pretrained_model folder to start from (default: a new small diffusion policy)")
    p.add_argument("--first_task", type=int, default=0, help="tasks before this index are the past the policy already learnt")
    p.add_argument("--sampler", default="anchor", help="replay strategy: none, fixed, random, anchor, ...")
    p.add_argument("--budget", type=float, default=0.05, help="buffer size (in --unit)")
    p.add_argument("--unit", default="fraction", help="frames | episodes | fraction")
    p.add_argument("--replay_share", type=float, default=0.5)
    p.add_argument("--heldout_episodes", type=int, default=1)
    p.add_argument("--miner_k", type=int, default=10, help="k of the miner's median-kNN score")
    p.add_argument("--steps_per_task", type=int, default=1000)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num_workers", type=int, default=0, help="processes decoding camera videos (as --num_workers)")
    p.add_argument("--record_batches", type=int, default=3, help="first batches whose frame indices are saved")
    p.add_argument("--output_dir", required=True)
    return p.parse_args(argv)


def small_diffusion_policy(dataset_entry: str):
    """A new, small DiffusionPolicy for the dataset (for trying the script; bring your own for real work)."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies import make_policy
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.train.sources import parse_repo_at_root

    repo_id, root = parse_repo_at_root(dataset_entry, flag="--dataset")
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    # Cameras: a ResNet18 trained from scratch (no download), group norm, no crop (small frames).
    camera = dict(crop_shape=None, pretrained_backbone_weights=None, use_group_norm=True, spatial_softmax_num_keypoints=8)
    cfg = DiffusionConfig(
        device="cpu", push_to_hub=False, horizon=8, n_action_steps=4, drop_n_last_frames=3,
        down_dims=(16, 32), diffusion_step_embed_dim=16, num_inference_steps=4, noise_scheduler_type="DDIM",
        **(camera if meta.camera_keys else {}),
    )
    return make_policy(cfg, ds_meta=meta)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    out = Path(args.output_dir)
    torch.manual_seed(args.seed)
    # A checkpoint path brings its own processors; a new policy gets them from the dataset statistics.
    start = args.policy_path or small_diffusion_policy(args.dataset[0])

    replay = ContinualReplay(
        start,
        args.dataset,
        tasks=args.tasks.split("|") if args.tasks else None,
        sampler=args.sampler,
        budget=args.budget,
        unit=args.unit,
        replay_share=args.replay_share,
        seed=args.seed,
        heldout_episodes=args.heldout_episodes,
        miner={"k": args.miner_k},
        output_dir=out,
        num_workers=args.num_workers,  # camera videos are decoded once into the CLI's video cache
    )
    policy = replay.policy
    logger.info("tasks in order: %s", replay.order)

    for n in range(args.first_task, len(replay.order)):
        task = replay.order[n]
        manifest = replay.build_buffer(n)  # mined with the policy as it is now (pi^{n-1})
        logger.info("task %d %r: buffer of %d frames %s", n, task, len(manifest), manifest.counts())

        torch.manual_seed(replay.train_seed(n))  # the CLI's per-task seed
        optimizer = torch.optim.AdamW(policy.parameters(), lr=args.lr)  # a fresh optimizer per task
        current = set(replay.frames(n).train.tolist())
        first_batches, losses, counts = [], [], {}
        policy.train()
        loader = replay.dataloader(n, batch_size=args.batch_size, num_batches=args.steps_per_task, optimizer=optimizer)
        for b, batch in enumerate(loader):
            index = batch["index"].tolist()
            if b < args.record_batches:
                first_batches.append(index)
            for g in index:  # replay frames are the batch's frames from outside the current task
                if g not in current:
                    counts[g] = counts.get(g, 0) + 1
            loss, _ = policy.forward(replay.preprocess(batch))
            if not math.isfinite(loss.item()):
                raise RuntimeError(f"task {n} batch {b}: the loss is not finite ({loss.item()}).")
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            optimizer.step()
            losses.append(loss.item())

        heldout = replay.heldout_losses(replay.order[: n + 1])  # forgetting, without a simulator
        logger.info("after task %d: held-out losses %s", n, {k[:30]: round(v, 4) for k, v in heldout.items()})
        replayed = np.asarray(manifest.indices, dtype=np.int64)
        record = {
            "task_index": n,
            "task": task,
            "first_batches": first_batches,
            "replay_counts": {"indices": replayed.tolist(), "counts": [counts.get(int(g), 0) for g in replayed]},
            "losses": losses,
            "heldout_losses": heldout,
        }
        (replay.task_dir(n) / "own_loop.json").write_text(json.dumps(record, indent=1))
        replay.save_checkpoint(out / "checkpoints" / f"task_{n:02d}_{slugify(task)}" / "pretrained_model")
    logger.info("done: %s", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
