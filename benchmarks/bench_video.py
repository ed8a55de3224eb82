"""Data-time share of a training step on a camera (video) dataset: stock ``lerobot-train`` vs a continual run.

Generates (or reuses, ``--root``) a fetch_goals dataset in camera mode whose camera is stored as MP4 video
through LeRobot's writer, then trains the same camera diffusion policy (ResNet-18 image encoder, no
pretrained weights, group norm, small crop) for the same number of steps, batch size and workers:

1. stock ``lerobot-train`` (LeRobot's DataLoader, frames decoded per item in its workers);
2. ``lerobot-continual-train`` with one task (``--continual.sampler=none``, no evaluation): frames decoded
   once into the in-memory cache (``data/video_cache.py``), batches gathered from it.

Each runs in its own process, one after the other. The data-time share of a step is
``data_s / (data_s + updt_s)`` from the trainers' own log lines (LeRobot's ``MetricsTracker``), averaged
over every logging window but the first (warm-up: worker start-up, first decode). The continual run's
setup time (decode + cache) is read from its log and reported separately::

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv/bin/python benchmarks/bench_video.py --steps=60

Target (issue #15): the continual run's data-time share is at most 10 %.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
REPO = "local/fetch_video_bench"
TASK = "push_left"
LINE = re.compile(r"updt_s:([0-9.]+).*?data_s:([0-9.]+)")
SETUP = re.compile(r"In-memory frames ready in ([0-9.]+) s")


def policy_flags(crop: int) -> list[str]:
    return [
        "--policy.type=diffusion",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.n_obs_steps=2",
        "--policy.horizon=8",
        "--policy.n_action_steps=4",
        "--policy.drop_n_last_frames=3",
        "--policy.vision_backbone=resnet18",
        "--policy.pretrained_backbone_weights=null",
        "--policy.use_group_norm=true",
        f"--policy.crop_shape=[{crop},{crop}]",
        "--policy.down_dims=[64,128]",
        "--policy.diffusion_step_embed_dim=32",
        "--policy.num_inference_steps=4",
        "--policy.noise_scheduler_type=DDIM",
    ]


def generate(root: Path, episodes: int, image_size: int) -> float:
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite("fetch_goals", tasks=[TASK], obs_type="pixels_agent_pos", image_size=image_size)
    t0 = time.perf_counter()
    generate_dataset(
        suite, [TASK], episodes_per_task=episodes, repo_id=REPO, root=root, progress=False, video=True
    )
    return time.perf_counter() - t0


def run(cmd: list[str], log: Path) -> tuple[str, float]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "TQDM_DISABLE": "1"}
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    log.write_text(res.stdout + res.stderr)
    if res.returncode != 0:
        raise SystemExit(
            f"{cmd[0]} failed ({res.returncode}); log: {log}\n{(res.stdout + res.stderr)[-3000:]}"
        )
    return res.stdout + res.stderr, wall


def share(text: str) -> tuple[float, float, float, int]:
    """(data share, mean data_s, mean updt_s, windows used) over every log window but the first."""
    rows = [(float(u), float(d)) for u, d in LINE.findall(text)]
    rows = rows[1:] if len(rows) > 1 else rows
    if not rows:
        raise SystemExit("no 'updt_s: ... data_s: ...' log lines found")
    upd = sum(u for u, _ in rows) / len(rows)
    dat = sum(d for _, d in rows) / len(rows)
    return dat / (dat + upd), dat, upd, len(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=None, help="dataset folder (generated if missing)")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--image_size", type=int, default=64)
    ap.add_argument("--crop", type=int, default=56)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--log_freq", type=int, default=10)
    ap.add_argument("--batch_size", type=int, default=16)
    ap.add_argument("--num_workers", type=int, default=4, help="stock lerobot-train's default")
    ap.add_argument("--keep", action="store_true", help="keep the run folders")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench_video_"))
    root = args.root or work / "data"
    gen_s = 0.0
    if not (root / "meta" / "info.json").exists():
        gen_s = generate(root, args.episodes, args.image_size)
    from lerobot.datasets import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(REPO, root=root)
    task = str(meta.tasks.index[0])
    common = [
        f"--dataset.repo_id={REPO}",
        f"--dataset.root={root}",
        "--dataset.video_backend=pyav",
        # Same normalisation in both runs; the continual trainer honours ImageNet stats once
        # stock_fields.py classifies --dataset.use_imagenet_stats as honoured (data/loading.py applies it).
        "--dataset.use_imagenet_stats=false",
        *policy_flags(args.crop),
        f"--batch_size={args.batch_size}",
        f"--num_workers={args.num_workers}",
        f"--log_freq={args.log_freq}",
        "--seed=0",
    ]
    stock_out, cont_out = work / "stock", work / "continual"
    stock_text, stock_wall = run(
        [str(BIN / "lerobot-train"), *common, f"--steps={args.steps}", "--save_checkpoint=false",
         f"--output_dir={stock_out}"],
        work / "stock.log",
    )  # fmt: skip
    cont_text, cont_wall = run(
        [str(BIN / "lerobot-continual-train"), *common, "--continual.sampler=none", f"--continual.tasks=[{task}]",
         f"--continual.steps_per_task={args.steps}", "--continual.eval.enable=false",
         "--continual.heldout_episodes=1", f"--output_dir={cont_out}"],
        work / "continual.log",
    )  # fmt: skip
    s_share, s_dat, s_upd, s_n = share(stock_text)
    c_share, c_dat, c_upd, c_n = share(cont_text)
    setup = SETUP.findall(cont_text)
    import lerobot

    print(f"LeRobot {lerobot.__version__}; dataset {root}: {meta.total_episodes} episodes, {meta.total_frames} frames, "
          f"{args.image_size}x{args.image_size} video (generated in {gen_s:.1f} s)")  # fmt: skip
    print(f"steps={args.steps} batch_size={args.batch_size} num_workers={args.num_workers} crop={args.crop}; "
          f"averages over {s_n} / {c_n} log windows of {args.log_freq} steps (first window dropped)")  # fmt: skip
    print(f"stock lerobot-train : data {s_dat * 1e3:7.1f} ms  update {s_upd * 1e3:7.1f} ms  "
          f"data share {100 * s_share:5.1f} %   (process wall {stock_wall:.0f} s)")  # fmt: skip
    print(f"continual (1 task)  : data {c_dat * 1e3:7.1f} ms  update {c_upd * 1e3:7.1f} ms  "
          f"data share {100 * c_share:5.1f} %   (process wall {cont_wall:.0f} s)")  # fmt: skip
    print(f"continual setup (decode + cache): {float(setup[-1]) if setup else float('nan'):.1f} s")
    print(f"target: continual data share <= 10 %: {'met' if c_share <= 0.10 else 'NOT met'}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"runs kept in {work}")


if __name__ == "__main__":
    main()
