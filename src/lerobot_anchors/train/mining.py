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
    steps = disagreement_steps(ctx)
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
        disagreement_steps=steps or None,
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


def disagreement_steps(ctx: RunContext) -> int:
    """``--continual.miner.disagreement_steps`` (0: the whole chunk; also where the config predates it)."""
    return int(getattr(ctx.cc.miner, "disagreement_steps", 0) or 0)


#: Extra seed-sequence entry of every random choice of the independent mining pass: its streams are
#: ``[seed, n, purpose, INDEPENDENT, ...]``, never those of the building mining ``[seed, n, purpose]``.
INDEPENDENT = 1
INDEPENDENT_FILE = "independent_mining.json"
#: Share of the past that counts as "top anchors" in reports and plots (paper B.5: the top 10 %).
TOP_ANCHOR_SHARE = 0.1


def episode_positions(global_frames, indices) -> np.ndarray:
    """Position of each global frame within its episode, normalised: frame index / (episode length - 1).

    0 is an episode's first frame, 1 its last. Why: with one-hot conditioning step 2 degenerates and the
    anchors become episode-start frames; this makes that visible in every mining report.
    """
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    out = np.zeros(len(idx), dtype=np.float64)
    if not len(idx):
        return out
    pos, ep, frame = global_frames.locate(idx)
    for p in np.unique(pos):
        sel = pos == p
        starts = global_frames.episode_starts[int(p)]
        ends = np.append(starts[1:], global_frames.index.sizes[int(p)])
        length = ends[ep[sel]] - starts[ep[sel]]
        out[sel] = frame[sel] / np.maximum(length - 1, 1)
    return out


def step2_stats(
    result, heldout: np.ndarray | None, new_disagreement: np.ndarray | None, *, steps: int | None = None
) -> dict:
    """What step 2 did at this boundary: the rule, threshold, set sizes and pass rate |D_OD| / |D_SID|.

    A pass rate of 1.0, or 0.0 with the fallback to the overlap set, means step 2 did not discriminate:
    the anchors are then those of the overlap set alone (the issue with one-hot conditioning, where
    pi^{n-1} never saw the new task's code).
    """
    n_ov, n_dis = int(len(result.overlap_indices)), int(len(result.disagreement_indices))
    out = {
        "rule": result.disagreement_rule,
        "n_overlap": n_ov,
        "n_disagreement": n_dis,
        # Share of the overlap set above the threshold: 0 when nothing passed (the miner then fell back to
        # the whole overlap set, see ``fallback``), None without step 2 (the ablation) or without overlap.
        "pass_rate": None
        if result.skip_disagreement or not n_ov
        else (0.0 if result.fallback is not None else n_dis / n_ov),
        "fallback": result.fallback,
        "threshold": result.thresholds.get("threshold"),
        "mu": result.thresholds.get("mu"),
        "sigma": result.thresholds.get("sigma"),
    }
    if steps is not None:
        # chunk steps compared from the current frame's action (0: the whole chunk)
        out["disagreement_steps"] = int(steps)
    if heldout is not None and len(heldout):
        out["heldout"] = {"n": int(len(heldout)), "mean": float(np.mean(heldout)), "std": float(np.std(heldout))}
    if new_disagreement is not None and len(new_disagreement):
        d = np.asarray(new_disagreement, dtype=np.float64)
        ov = d[result.overlap_indices] if n_ov else d[:0]
        out["new"] = {"n": int(len(d)), "mean": float(d.mean()), "std": float(d.std())}
        out["overlap"] = {"n": n_ov, "mean": float(ov.mean()) if n_ov else None}
    return out


def _position_summary(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=np.float64)
    hist = np.histogram(v, bins=10, range=(0.0, 1.0))[0] if len(v) else np.zeros(10, dtype=int)
    return {
        "n": int(len(v)),
        "mean": float(v.mean()) if len(v) else None,
        "median": float(np.median(v)) if len(v) else None,
        "share_first_tenth": float((v < 0.1).mean()) if len(v) else None,
        "histogram_10_bins": [int(c) for c in hist],
    }


def forecast_of(ctx: RunContext, n: int, past, old_latents, new_latents, new_disagreement, result) -> dict:
    """The forgetting forecast of boundary ``n`` (:func:`lerobot_anchors.anchors.forecast.forecast_forgetting`)
    from this mining's latents, disagreement set and held-out baseline."""
    from lerobot_anchors.anchors.forecast import forecast_forgetting

    return forecast_forgetting(
        old_latents,
        past.task_ids,
        new_latents,
        result.disagreement_indices,
        None if result.skip_disagreement else new_disagreement,
        baseline=result.thresholds.get("mu"),
        k=ctx.cc.miner.k,
        task_names=ctx.order[:n],
    )


def mine(ctx: RunContext, n: int, past, *, skip_disagreement: bool, independent: bool = False):
    """Memory Anchors of boundary ``n`` over ``past``, with the policy as it stands before task ``n``.

    ``independent=True`` is the second pass behind ``anchor_concentration_independent``: every random
    choice is drawn from other streams (new-frame subsample, probe noise, held-out resample, reference
    subsample and k-means), step 2 always runs (the paper's anchors, whatever the strategy), and the
    result is written to ``independent_mining.json`` instead of the mining report. The building pass
    (``independent=False``) is exactly the one the buffer is built from.
    """
    from lerobot.utils.random_utils import seeded_context

    from lerobot_anchors.anchors import mine_anchors

    mc = ctx.cc.miner
    extra = (INDEPENDENT,) if independent else ()
    if independent:
        skip_disagreement = False
    t0 = time.perf_counter()
    new = ctx.frames[ctx.order[n]].train
    if mc.max_frames and len(new) > mc.max_frames:
        rng = task_rng(ctx.seed, n, RngPurpose.MINER_NEW_SUBSAMPLE, *extra)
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
    rule = mc.disagreement_threshold
    notes: list[str] = []
    heldout_frames = (
        np.concatenate([ctx.frames[ctx.order[j]].heldout for j in range(n)])
        if not skip_disagreement and rule == "heldout"
        else np.zeros(0, dtype=np.int64)
    )
    if independent and rule == "heldout" and not len(heldout_frames):
        rule = "top_share"
        notes.append("no held-out old-task frames: the independent pass used the top_share rule")
    if independent and len(heldout_frames):
        # The held-out split itself cannot be redrawn without retraining (every other episode was trained
        # on); the independent pass resamples it (a seeded bootstrap over its frames) instead.
        boot = task_rng(ctx.seed, n, RngPurpose.MINER, INDEPENDENT, 2)
        heldout_frames = heldout_frames[boot.integers(0, len(heldout_frames), len(heldout_frames))]
    timings: dict[str, float] = {}
    with seeded_context(task_seed(ctx.seed, n, RngPurpose.ENCODE_CONTEXT, *extra)):
        t = time.perf_counter()
        old_latents, cache_stats = encode_cached(ctx, past.indices, seed=ctx.seed)
        old_enc = {"latents": old_latents}
        timings["encode_old_s"] = time.perf_counter() - t
        t = time.perf_counter()
        probe_seed = task_seed(ctx.seed, n, RngPurpose.MINER, INDEPENDENT, 1) if independent else ctx.seed + 1
        new_enc = encode(ctx, new, level=level, seed=probe_seed)
        heldout, n_heldout = None, 0
        if not skip_disagreement and rule == "heldout":
            ho_seed = task_seed(ctx.seed, n, RngPurpose.MINER, INDEPENDENT, 3) if independent else ctx.seed + 2
            uniq, inverse = np.unique(heldout_frames, return_inverse=True) if independent else (heldout_frames, None)
            heldout = encode(ctx, uniq, level=mc.denoise_level, seed=ho_seed)["disagreement"]
            heldout = heldout[inverse] if inverse is not None else heldout
            n_heldout = len(uniq)
        timings["probe_s"] = time.perf_counter() - t
    rates = {
        "encode_frames_per_s": len(past.indices) / max(timings["encode_old_s"], 1e-9),
        "probe_frames_per_s": (len(new) + n_heldout) / max(timings["probe_s"], 1e-9),
        "latent_cache": cache_stats,
        **timings,
    }
    device = ctx.accelerator.device
    miner_seed = task_seed(ctx.seed, n, RngPurpose.MINER, *extra)
    result = mine_anchors(
        old_enc["latents"],
        new_enc["latents"],
        None if skip_disagreement else new_enc["disagreement"],
        heldout_disagreement=heldout,
        top_share=mc.disagreement_top_share,
        skip_disagreement=skip_disagreement,
        k=mc.k,
        reference_size=mc.reference_size,
        seed=miner_seed,
        progress=ctx.show_progress,
        index=mc.index,
        recall_target=mc.recall_target,
        recall_rtol=mc.recall_rtol,
        probe_size=mc.probe_size,
        device=device if getattr(device, "type", "cpu") == "cuda" else None,
        memory_limit_gb=mc.memory_limit_gb or None,
    )
    if ctx.is_main:
        seconds = time.perf_counter() - t0
        if independent:
            write_independent_report(ctx, n, past, new, old_enc, new_enc, result, heldout, seconds, notes, miner_seed)
        else:
            write_mining_report(ctx, n, past, new, old_enc, new_enc, result, seconds, rates, heldout=heldout)
    return result


def _forecast_safe(ctx, n, past, old_enc, new_enc, result) -> dict | None:
    try:
        return forecast_of(ctx, n, past, old_enc["latents"], new_enc["latents"], new_enc.get("disagreement"), result)
    except Exception:  # noqa: BLE001 - a diagnostic must never kill a training run
        logger.exception("forgetting forecast failed for task %d", n)
        return None


def write_mining_report(
    ctx: RunContext, n, past, new, old_enc, new_enc, result, seconds, rates=None, *, heldout=None
) -> None:
    """``mining_report.json`` (sets, thresholds, step-2 pass rate, episode positions, forecast, top
    anchors), ``latent_pca.png`` and ``step2_diagnostics.png`` of boundary ``n``."""
    from lerobot_anchors.eval.plots import plot_latent_pca

    tdir = ctx.task_dir(n)
    top = result.anchor_indices[:50]
    frame_in_episode = ctx.global_frames.locate(past.indices[top])[2] if len(top) else []
    n_top = max(1, int(TOP_ANCHOR_SHARE * len(past.indices)))
    anchor_pos = episode_positions(ctx.global_frames, past.indices[result.anchor_indices[:n_top]])
    dis_pos = episode_positions(ctx.global_frames, np.asarray(new)[result.disagreement_indices])
    step2 = step2_stats(result, heldout, new_enc.get("disagreement"), steps=disagreement_steps(ctx))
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
        "step2": step2,
        "episode_positions": {
            "disagreement_set": _position_summary(dis_pos),
            "top_anchors": {**_position_summary(anchor_pos), "share_of_past": TOP_ANCHOR_SHARE},
        },
        "forecast": _forecast_safe(ctx, n, past, old_enc, new_enc, result),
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
    plot_step2(tdir / "step2_diagnostics.png", n, ctx.order[n], result, new_enc, heldout, dis_pos, anchor_pos)


def plot_step2(path, n, task, result, new_enc, heldout, dis_pos, anchor_pos) -> None:
    from lerobot_anchors.eval.plots import plot_step2_diagnostics

    try:
        plot_step2_diagnostics(
            path,
            new_disagreement=new_enc.get("disagreement"),
            overlap_idx=result.overlap_indices,
            disagreement_idx=result.disagreement_indices,
            threshold=result.thresholds.get("threshold"),
            rule=result.disagreement_rule,
            heldout_disagreement=heldout,
            disagreement_positions=dis_pos,
            anchor_positions=anchor_pos,
            fallback=result.fallback,
            title=f"boundary {n}: before training '{task[:50]}'",
        )
    except Exception:  # noqa: BLE001 - a plot must never kill a training run
        logger.exception("step-2 diagnostics plot failed for task %d", n)


def write_independent_report(ctx, n, past, new, old_enc, new_enc, result, heldout, seconds, notes, seed) -> None:
    """``independent_mining.json``: the second pass's per-frame scores (aligned with the past frames'
    global ``indices``), its step-2 stats and its own forecast. Read back by
    :func:`record_independent_concentration` (also after a resume)."""
    atomic_write_json(
        ctx.task_dir(n) / INDEPENDENT_FILE,
        {
            "task_index": n,
            "task": ctx.order[n],
            "seconds": seconds,
            "miner_seed": int(seed),
            "seed_streams": f"[seed, {n}, purpose, {INDEPENDENT}, ...]",
            "heldout": "seeded bootstrap resample of the held-out old-task frames" if heldout is not None else None,
            "notes": notes,
            "summary": result.summary(),
            "step2": step2_stats(result, heldout, new_enc.get("disagreement"), steps=disagreement_steps(ctx)),
            "forecast": _forecast_safe(ctx, n, past, old_enc, new_enc, result),
            "indices": past.indices,
            "scores": result.scores,
        },
        indent=None,
    )


def independent_enabled(ctx: RunContext) -> bool:
    """``--continual.miner.independent_concentration`` (False where the config predates the flag)."""
    return bool(ctx.cc.miner.independent_concentration)


def record_independent_concentration(
    ctx: RunContext, n: int, manifest, past, *, building=None, after_training: bool = False
) -> None:
    """Mine boundary ``n`` a second time (once: the result is kept on disk) and add the buffer's anchor
    concentration against it to ``buffer_stats.json``, next to the building mining's.

    Call it before training task ``n`` (``after_training=False``: the weights are pi^{n-1}, the pass
    runs if its file is missing; ``building`` is the building :class:`MiningResult` where there is one,
    for the overlap of the two top-anchor sets) and, for strategies measured over their replay counts
    (MIR), again after training (``after_training=True``: the most-replayed 40 % from
    ``replay_counts.json``).
    """
    from lerobot_anchors.eval.metrics import concentrations, top_anchor_overlap
    from lerobot_anchors.utils import read_json

    if not len(manifest):
        return
    tdir = ctx.task_dir(n)
    path = tdir / INDEPENDENT_FILE
    if not path.exists():
        if after_training:
            logger.warning("task %d: no %s (the run resumed inside the task); independent concentration skipped",
                           n, INDEPENDENT_FILE)  # fmt: skip
            return
        result = mine(ctx, n, past, skip_disagreement=False, independent=True)
        if ctx.is_main and building is not None:
            ind = read_json(path)
            ind["top_anchor_overlap"] = top_anchor_overlap(
                past.indices,
                building.scores,
                result.scores,
                top_anchor_share=TOP_ANCHOR_SHARE,
                tie_seed_a=building.seed,
                tie_seed_b=result.seed,
            )
            atomic_write_json(path, ind, indent=None)
        ctx.accelerator.wait_for_everyone()
    if not ctx.is_main:
        return
    counts_path = tdir / "replay_counts.json"
    sample_counts = None
    if ctx.strategy.concentration_from_replay_counts:
        if not after_training or not counts_path.exists():
            return  # measured over the replay counts once task n has trained
        rc = read_json(counts_path)
        by_index = dict(zip(rc["indices"], rc["counts"]))
        sample_counts = np.array([by_index.get(int(g), 0) for g in manifest.indices], dtype=np.float64)
    ind = read_json(path)
    ind_scores = np.array([np.nan if v is None else v for v in ind["scores"]], dtype=np.float64)
    if not np.array_equal(np.asarray(ind["indices"], dtype=np.int64), past.indices):
        logger.warning("task %d: %s does not match this boundary's past frames; skipped", n, INDEPENDENT_FILE)
        return
    stats_path = tdir / "buffer_stats.json"
    stats = read_json(stats_path) if stats_path.exists() else {
        "task_index": n, "size": len(manifest), "counts": manifest.counts()
    }  # fmt: skip
    conc = concentrations(
        manifest.indices,
        past.indices,
        None,
        ind_scores,
        sample_counts=sample_counts,
        independent_tie_seed=int(ind.get("miner_seed", 0)),
        # equal replay counts are ordered as the building mining's buffer_stats orders them
        count_tie_seed=task_seed(ctx.seed, n, RngPurpose.MINER),
    )
    stats["anchor_concentration_independent"] = conc["anchor_concentration_independent"]
    stats["top_anchor_overlap"] = ind.get("top_anchor_overlap")
    stats["independent_concentration_over"] = "most-replayed 40 %" if sample_counts is not None else "whole buffer"
    atomic_write_json(stats_path, stats)
