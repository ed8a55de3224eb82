"""Mining Memory Anchors inside a run: encode frames with pi^{n-1}, probe action disagreement, mine, report.

The miner itself (:func:`lerobot_anchors.anchors.mine_anchors`) knows nothing of training; this is the glue
that feeds it the run's latents (sharded over ranks, gathered) and writes the per-task mining report and
latent PCA plot.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from lerobot_anchors.train.context import RunContext
from lerobot_anchors.utils import RngPurpose, atomic_write_json, task_rng, task_seed

logger = logging.getLogger(__name__)


def encode_cached(ctx: RunContext, indices: np.ndarray, *, seed: int) -> tuple[np.ndarray, dict]:
    """Latents of ``indices`` (no probe), read from the run's latent cache where this checkpoint already
    encoded them (a resumed boundary), encoded and stored otherwise. Returns (latents, cache stats)."""
    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.anchors.latent_cache import LatentCache, policy_fingerprint

    if not ctx.cc.miner.latent_cache:
        return encode(ctx, indices, level=None, seed=seed)["latents"], {"enabled": False}
    adapter = make_adapter(ctx.unwrapped)
    data_id = "|".join(f"{s.repo_id}:{s.meta.total_frames}:{s.revision}" for s in ctx.sources)
    cache = LatentCache(
        ctx.out / "latent_cache",
        policy_fingerprint(ctx.unwrapped, extra=f"{type(adapter).__name__}|{data_id}|seed={seed}"),
        dim=adapter.latent_dim,
    )
    latents = cache.encode(
        np.asarray(indices, dtype=np.int64),
        lambda missing: encode(ctx, missing, level=None, seed=seed)["latents"],
        write=ctx.is_main,
    )
    ctx.accelerator.wait_for_everyone()
    return latents, {"enabled": True, "hits": cache.hits, "misses": cache.misses}


def encode(ctx: RunContext, indices: np.ndarray, *, level: float | None, seed: int) -> dict[str, np.ndarray]:
    """Latents (and disagreement) for ``indices``, sharded over ranks and gathered (same everywhere).

    Each frame's denoise noise is seeded by (seed, frame index), so the result does not depend on the
    batch size or the number of processes.
    """
    from accelerate.utils import gather_object

    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.adapters.encode import encode_frames

    world, rank = ctx.accelerator.num_processes, ctx.accelerator.process_index
    local = encode_frames(
        make_adapter(ctx.unwrapped),
        ctx.data,
        np.asarray(indices, dtype=np.int64),
        preprocessor=ctx.preprocessor,
        batch_size=ctx.cc.miner.batch_size,
        level=level,
        generator_seed=seed,
        shard=(rank, world),
        progress=ctx.show_progress,
    )
    parts = gather_object([local]) if world > 1 else [local]
    out: dict[str, np.ndarray] = {}
    for key in ("latents", "disagreement") if level is not None else ("latents",):
        rows = [p for p in parts if len(p["positions"])]
        full = np.empty((len(indices), *rows[0][key].shape[1:]), dtype=rows[0][key].dtype)
        for p in rows:
            full[p["positions"]] = p[key]
        out[key] = full
    return out


def mine(ctx: RunContext, n: int, past, *, skip_disagreement: bool):
    """Memory Anchors of boundary ``n`` over ``past``, with the policy as it stands before task ``n``."""
    from lerobot.utils.random_utils import seeded_context

    from lerobot_anchors.anchors import mine_anchors

    mc = ctx.cc.miner
    t0 = time.perf_counter()
    new = ctx.frames[ctx.order[n]].train
    if mc.max_frames and len(new) > mc.max_frames:
        rng = task_rng(ctx.seed, n, RngPurpose.MINER_NEW_SUBSAMPLE)
        new = np.sort(rng.choice(new, mc.max_frames, replace=False))
    level = None if skip_disagreement else mc.denoise_level
    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.anchors.memory import check_memory_limit

    check_memory_limit(  # before any encoding: the latents must fit the limit the user set
        len(past.indices),
        len(new),
        make_adapter(ctx.unwrapped).latent_dim,
        mc.memory_limit_gb or None,
        reference_size=mc.reference_size,
        k=mc.k,
    )
    timings: dict[str, float] = {}
    with seeded_context(task_seed(ctx.seed, n, RngPurpose.ENCODE_CONTEXT)):
        t = time.perf_counter()
        old_latents, cache_stats = encode_cached(ctx, past.indices, seed=ctx.seed)
        old_enc = {"latents": old_latents}
        timings["encode_old_s"] = time.perf_counter() - t
        t = time.perf_counter()
        new_enc = encode(ctx, new, level=level, seed=ctx.seed + 1)
        heldout, n_heldout = None, 0
        if not skip_disagreement and mc.disagreement_threshold == "heldout":
            ho = np.concatenate([ctx.frames[ctx.order[j]].heldout for j in range(n)])
            heldout, n_heldout = encode(ctx, ho, level=mc.denoise_level, seed=ctx.seed + 2)["disagreement"], len(ho)
        timings["probe_s"] = time.perf_counter() - t
    rates = {
        "encode_frames_per_s": len(past.indices) / max(timings["encode_old_s"], 1e-9),
        "probe_frames_per_s": (len(new) + n_heldout) / max(timings["probe_s"], 1e-9),
        "latent_cache": cache_stats,
        **timings,
    }
    device = ctx.accelerator.device
    result = mine_anchors(
        old_enc["latents"],
        new_enc["latents"],
        None if skip_disagreement else new_enc["disagreement"],
        heldout_disagreement=heldout,
        top_share=mc.disagreement_top_share,
        skip_disagreement=skip_disagreement,
        k=mc.k,
        reference_size=mc.reference_size,
        seed=task_seed(ctx.seed, n, RngPurpose.MINER),
        progress=ctx.show_progress,
        index=mc.index,
        recall_target=mc.recall_target,
        recall_rtol=mc.recall_rtol,
        probe_size=mc.probe_size,
        device=device if getattr(device, "type", "cpu") == "cuda" else None,
        memory_limit_gb=mc.memory_limit_gb or None,
    )
    if ctx.is_main:
        write_mining_report(ctx, n, past, new, old_enc, new_enc, result, time.perf_counter() - t0, rates)
    return result


def write_mining_report(ctx: RunContext, n, past, new, old_enc, new_enc, result, seconds, rates=None) -> None:
    from lerobot_anchors.eval.plots import plot_latent_pca

    tdir = ctx.task_dir(n)
    top = result.anchor_indices[:50]
    frame_in_episode = ctx.global_frames.locate(past.indices[top])[2] if len(top) else []
    report = {
        "task_index": n,
        "task": ctx.order[n],
        "sampler": ctx.cc.sampler,
        "seconds": seconds,
        "encoding": rates or {},
        "n_old": len(past.indices),
        "n_new": len(new),
        "summary": result.summary(),
        "thresholds": result.thresholds,
        "fallback": result.fallback,
        "overlap_new_indices": np.asarray(new)[result.overlap_indices],
        "disagreement_new_indices": np.asarray(new)[result.disagreement_indices],
        "new_disagreement": new_enc.get("disagreement"),
        "top_anchors": [
            {
                "index": int(past.indices[i]),
                "episode": int(past.episode_ids[i]),
                "task": ctx.order[int(past.task_ids[i])],
                "score": float(result.scores[i]),
                "frame_index": int(f),
            }
            for i, f in zip(top, frame_in_episode)
        ],
    }
    atomic_write_json(tdir / "mining_report.json", report)
    try:
        plot_latent_pca(
            old_enc["latents"],
            new_enc["latents"],
            tdir / "latent_pca.png",
            overlap_idx=result.overlap_indices,
            disagreement_idx=result.disagreement_indices,
            anchor_idx=result.anchor_indices[: max(1, len(result.anchor_indices) // 10)],
            old_task_ids=past.task_ids,
            seed=ctx.seed,
        )
    except Exception:  # noqa: BLE001 - a plot must never kill a training run
        logger.exception("latent PCA plot failed for task %d", n)
