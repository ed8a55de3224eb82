"""Does step 2 localise conflicts when it compares only the first steps of the action chunk? (issue 16)

Mines one boundary with a trained checkpoint (pi^{n-1}) and no training, once per
``--continual.miner.disagreement_steps`` value, and reports for each what step 2 did: overlap and
disagreement set sizes, the held-out mu / sigma / mu + 2 sigma threshold, the pass rate, the episode-frame
positions of the disagreement set and of the top anchors, and the mean disagreement per frame of the new
task's episodes (where in an episode the old policy disagrees).

It uses the trainer's own pieces with the trainer's seeds (as ``lerobot-anchors-forecast`` does): the
task split of :func:`lerobot_anchors.train.sources.build_task_frames`, :func:`encode_frames` with
per-frame noise (old latents seed ``--seed``, new frames ``--seed + 1``, held-out ``--seed + 2``) and
:func:`mine_anchors` with the boundary's miner seed, so ``--steps=0`` is exactly the mining the run did.

    python benchmarks/step2_probe.py \\
        --policy_path=<run>/checkpoints/task_00_<task>/pretrained_model \\
        --repo_id=local/fetch_goals_carry --root=<dataset> \\
        '--old_tasks=place the block on the left shelf' '--new_task=place the block on the right shelf' \\
        --heldout_episodes=2 --seed=1000 --steps=0,8,4,2 --output=docs/results/step2_fetch_goals_carry.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("step2_probe")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy_path", type=Path, help="pretrained_model folder of pi^{n-1}")
    p.add_argument("--repo_id")
    p.add_argument("--root", type=Path, help="local dataset folder (holds meta/info.json)")
    p.add_argument("--old_tasks", action="append", help="an old task string (repeat, in order)")
    p.add_argument("--new_task", help="the task string about to be trained")
    p.add_argument("--heldout_episodes", type=int, default=2, help="the run's --continual.heldout_episodes")
    p.add_argument("--seed", type=int, default=1000, help="the run's --seed")
    p.add_argument("--level", type=float, default=0.2, help="--continual.miner.denoise_level")
    p.add_argument("--k", type=int, default=10, help="--continual.miner.k")
    p.add_argument("--steps", default="0,8,4,2", help="disagreement_steps values (0 = the whole chunk)")
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument(
        "--rule",
        default="heldout",
        choices=("heldout", "top_share"),
        help="step 2's rule (--continual.miner.disagreement_threshold): mu + 2 sigma of the held-out old frames, "
        "or the top --top_share of the overlap set",
    )
    p.add_argument("--top_share", type=float, default=0.1, help="--continual.miner.disagreement_top_share")
    p.add_argument("--output", type=Path, help="write the JSON record here")
    p.add_argument("--plot", type=Path, help="write the per-window figure here (png)")
    p.add_argument("--replot", type=Path, help="only redraw --plot from this JSON record (no mining)")
    args = p.parse_args(argv)
    if args.replot:
        return args
    missing = [f"--{n}" for n in ("policy_path", "repo_id", "root", "old_tasks", "new_task") if not getattr(args, n)]
    if missing:
        p.error(f"{', '.join(missing)} required (or --replot=<json> --plot=<png>)")
    try:
        args.steps = [int(s) for s in str(args.steps).split(",") if s.strip()]
    except ValueError:
        p.error(f"--steps={args.steps!r} must be comma-separated whole numbers >= 0, e.g. 0,8,4,2")
    if not args.steps or any(s < 0 for s in args.steps):
        p.error(f"--steps={args.steps!r} must be comma-separated whole numbers >= 0, e.g. 0,8,4,2")
    if not (args.policy_path / "config.json").is_file():
        p.error(f"--policy_path={args.policy_path} is not a pretrained_model folder (no config.json)")
    if not (args.root / "meta" / "info.json").is_file():
        p.error(f"--root={args.root} holds no LeRobot dataset (no meta/info.json)")
    if args.heldout_episodes < 1:
        p.error("--heldout_episodes must be >= 1 (step 2's mu + 2 sigma needs held-out old-task frames)")
    return args


def frame_positions(meta, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frame index within its episode, that index / (episode length - 1)) of global row indices."""
    lo = np.asarray(meta.episodes["dataset_from_index"], dtype=np.int64)
    hi = np.asarray(meta.episodes["dataset_to_index"], dtype=np.int64)
    ep = np.searchsorted(lo, indices, side="right") - 1
    frame = indices - lo[ep]
    return frame, frame / np.maximum(hi[ep] - lo[ep] - 1, 1)


def _lengths(meta, episodes: np.ndarray) -> dict:
    """min / median / max length of those episodes (frames)."""
    lo = np.asarray(meta.episodes["dataset_from_index"], dtype=np.int64)[episodes]
    hi = np.asarray(meta.episodes["dataset_to_index"], dtype=np.int64)[episodes]
    n = hi - lo
    return {"min": int(n.min()), "median": float(np.median(n)), "max": int(n.max())}


def _hist(frames: np.ndarray, n_bins: int) -> list[int]:
    return np.bincount(np.asarray(frames, dtype=np.int64), minlength=n_bins)[:n_bins].tolist()


def run(args) -> dict:
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import seeded_context

    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.adapters.encode import encode_frames
    from lerobot_anchors.anchors import mine_anchors
    from lerobot_anchors.data.windows import ConcatWindowDataset
    from lerobot_anchors.train.mining import TOP_ANCHOR_SHARE, step2_stats
    from lerobot_anchors.train.sources import Source, build_task_frames
    from lerobot_anchors.utils import RngPurpose, task_seed

    t_start = time.perf_counter()
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    available = list(meta.tasks.index)
    for t in [*args.old_tasks, args.new_task]:
        if t not in available:
            raise SystemExit(f"task {t!r} is not in {args.repo_id}; its tasks are {available}")
    pcfg = PreTrainedConfig.from_pretrained(args.policy_path)
    pcfg.pretrained_path = args.policy_path
    pcfg.device = "cpu"
    order = [*args.old_tasks, args.new_task]
    n = len(args.old_tasks)
    source = Source(args.repo_id, args.root, None, meta, 0, 0)
    drop_last = getattr(pcfg, "drop_n_last_frames", 0) or 0
    frames = build_task_frames(order, {t: 0 for t in order}, [source], args.heldout_episodes, drop_last)
    policy = make_policy(cfg=pcfg, ds_meta=meta)
    policy.eval()
    pre, _ = make_pre_post_processors(
        policy_cfg=pcfg, pretrained_path=str(args.policy_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )  # fmt: skip
    ds = LeRobotDataset(
        args.repo_id, root=args.root, delta_timestamps=resolve_delta_timestamps(pcfg, meta), video_backend="pyav"
    )
    data = ConcatWindowDataset([ds], progress=False)
    adapter = make_adapter(policy)
    old_idx = np.concatenate([frames[t].train for t in args.old_tasks])
    new_idx = frames[args.new_task].train
    ho_idx = np.concatenate([frames[t].heldout for t in args.old_tasks])

    def enc(indices, level, seed, steps=None):
        return encode_frames(
            adapter, data, indices, preprocessor=pre, batch_size=args.batch_size, level=level,
            generator_seed=seed, disagreement_steps=steps,
        )  # fmt: skip

    with seeded_context(task_seed(args.seed, n, RngPurpose.ENCODE_CONTEXT)), torch.no_grad():
        old_lat = enc(old_idx, None, args.seed)["latents"]
        per_k = {}
        for k in args.steps:
            t0 = time.perf_counter()
            new_enc = enc(new_idx, args.level, args.seed + 1, k)
            heldout = enc(ho_idx, args.level, args.seed + 2, k)["disagreement"]
            per_k[k] = (new_enc, heldout, time.perf_counter() - t0)
    new_frame, new_pos = frame_positions(meta, new_idx)
    old_frame, old_pos = frame_positions(meta, old_idx)
    max_len = int(new_frame.max()) + 1
    out_k = []
    for k, (new_enc, heldout, probe_s) in per_k.items():
        res = mine_anchors(
            old_lat, new_enc["latents"], new_enc["disagreement"],
            heldout_disagreement=heldout if args.rule == "heldout" else None, top_share=args.top_share,
            k=args.k, seed=task_seed(args.seed, n, RngPurpose.MINER),
        )  # fmt: skip
        d = new_enc["disagreement"].astype(np.float64)
        dis = res.disagreement_indices
        n_top = max(1, int(TOP_ANCHOR_SHARE * len(old_idx)))
        top = res.anchor_indices[:n_top]
        profile = [
            float(d[new_frame == f].mean()) if np.any(new_frame == f) else None for f in range(max_len)
        ]
        ov_profile = [
            int(np.sum(new_frame[res.overlap_indices] == f)) for f in range(max_len)
        ]
        out_k.append(
            {
                "disagreement_steps": k,
                "window": "whole chunk" if k == 0 else f"chunk steps [{adapter.first_action_step}, "
                f"{min(adapter.horizon, adapter.first_action_step + k)}) (from the current frame's action)",
                "step2": step2_stats(res, heldout, d, steps=k),
                "fallback": res.fallback,
                "probe_s": probe_s,
                "new_disagreement_quantiles": {
                    q: float(np.quantile(d, float(q))) for q in ("0", "0.1", "0.5", "0.9", "1")
                },
                "disagreement_set": {
                    "frame_in_episode_histogram": _hist(new_frame[dis], max_len),
                    "mean_position": float(new_pos[dis].mean()) if len(dis) else None,
                    "min_frame": int(new_frame[dis].min()) if len(dis) else None,
                    "share_first_third": float((new_pos[dis] < 1 / 3).mean()) if len(dis) else None,
                },
                "overlap_set_frame_histogram": ov_profile,
                "top_anchors": {
                    "share_of_past": TOP_ANCHOR_SHARE,
                    "n": int(len(top)),
                    "frame_in_episode_histogram": _hist(old_frame[top], max_len),
                    "mean_position": float(old_pos[top].mean()),
                    "share_frame_0": float((old_frame[top] == 0).mean()),
                },
                "mean_disagreement_by_new_frame": profile,
                # per-frame arrays (aligned with new_frame_in_episode) for plots
                "new_disagreement": [round(float(x), 5) for x in d],
                "heldout_disagreement": [round(float(x), 5) for x in heldout],
                "overlap_positions": res.overlap_indices.astype(int).tolist(),
                "disagreement_positions": dis.astype(int).tolist(),
            }
        )
    return {
        "checkpoint": str(args.policy_path),
        "dataset": args.repo_id,
        "old_tasks": args.old_tasks,
        "new_task": args.new_task,
        "boundary": n,
        "seed": args.seed,
        "denoise_level": args.level,
        "rule": args.rule,
        "top_share": args.top_share if args.rule == "top_share" else None,
        "horizon": adapter.horizon,
        "first_action_step": adapter.first_action_step,
        "n_action_steps": getattr(pcfg, "n_action_steps", None),
        "n_old": int(len(old_idx)),
        "n_new": int(len(new_idx)),
        "n_heldout": int(len(ho_idx)),
        "new_episode_lengths": _lengths(meta, np.unique(frames[args.new_task].episodes)),
        "new_frame_in_episode": new_frame.astype(int).tolist(),
        "per_k": out_k,
        "wall_s": time.perf_counter() - t_start,
        "command": " ".join(["python", "benchmarks/step2_probe.py", *sys.argv[1:]]),
    }


def format_table(rec: dict) -> str:
    lines = [
        f"boundary {rec['boundary']}: {rec['old_tasks']} -> {rec['new_task']!r}; horizon {rec['horizon']}, "
        f"n_new {rec['n_new']}, n_old {rec['n_old']}, held-out {rec['n_heldout']}",
        f"{'k':>3} {'overlap':>8} {'disagr':>7} {'pass':>6} {'mu':>8} {'sigma':>8} {'thresh':>8} "
        f"{'min fr':>6} {'mean pos':>8} {'anchor fr0':>10}",
    ]
    for r in rec["per_k"]:
        s = r["step2"]
        ds, ta = r["disagreement_set"], r["top_anchors"]
        lines.append(
            f"{r['disagreement_steps']:>3} {s['n_overlap']:>8} {s['n_disagreement']:>7} "
            f"{(s['pass_rate'] or 0):>6.2f} {s['mu'] or float('nan'):>8.4f} {s['sigma'] or float('nan'):>8.4f} "
            f"{s['threshold']:>8.4f} "
            f"{str(ds['min_frame']):>6} {(ds['mean_position'] or 0):>8.2f} {ta['share_frame_0']:>10.2f}"
        )
    return "\n".join(lines)


def plot(rec: dict, path: Path) -> None:
    """One panel per window: each new frame's disagreement against its frame in the episode (grey: outside
    the overlap set, blue: overlap, red: passes step 2), the mu + 2 sigma line, and the top anchors' frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = np.asarray(rec["new_frame_in_episode"])
    ks = rec["per_k"]
    fig, axes = plt.subplots(1, len(ks), figsize=(3.3 * len(ks), 3.6), squeeze=False, sharex=True)
    rng = np.random.default_rng(0)
    jitter = rng.uniform(-0.25, 0.25, len(frames))
    for ax, r in zip(axes[0], ks):
        d = np.asarray(r["new_disagreement"])
        ov = np.zeros(len(d), bool)
        ov[r["overlap_positions"]] = True
        dis = np.zeros(len(d), bool)
        dis[r["disagreement_positions"]] = True
        ax.scatter(frames[~ov] + jitter[~ov], d[~ov], s=3, color="#bbbbbb", label="not in overlap")
        ax.scatter(frames[ov & ~dis] + jitter[ov & ~dis], d[ov & ~dis], s=3, color="#3182bd", label="overlap")
        ax.scatter(frames[dis] + jitter[dis], d[dis], s=3, color="#d62728", label="passes step 2")
        s2 = r["step2"]
        line = "mu + 2 sigma (held-out)" if rec.get("rule", "heldout") == "heldout" else "top-share cut-off"
        ax.axhline(s2["threshold"], color="black", lw=1, ls="--", label=line)
        k = r["disagreement_steps"]
        ax.set_title(
            f"{'whole chunk' if k == 0 else f'k = {k} steps'}: {s2['n_disagreement']}/{s2['n_overlap']} pass",
            fontsize=9,
        )
        ax.set_xlabel("frame in the new task's episode")
        ax2 = ax.twinx()
        hist = r["top_anchors"]["frame_in_episode_histogram"]
        ax2.bar(range(len(hist)), hist, color="#31a354", alpha=0.25, width=0.8)
        ax2.set_yticks([])
    axes[0][0].set_ylabel("action disagreement (RMS, normalised)")
    axes[0][0].legend(fontsize=6, loc="upper right")
    fig.suptitle(
        f"boundary {rec['boundary']}: {rec['old_tasks'][-1][:40]} -> {rec['new_task'][:40]} "
        "(green bars: frames of the top-10 % anchors in the old episodes)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    if args.replot:
        if not args.plot:
            raise SystemExit("--replot needs --plot=<png>")
        plot(json.loads(args.replot.read_text()), args.plot)
        return 0
    rec = run(args)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(rec, indent=1, default=float))
    if args.plot:
        plot(rec, args.plot)
    print(format_table(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
