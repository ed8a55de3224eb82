"""A task boundary's replay buffer inside a run: the strategy's manifest, exported sources, pushes, stats.

:func:`build_buffer` is the only entry point: it gives the configured strategy exactly what it declared
it needs (a mining result, the policy) and returns ``(manifest, mining)``; it never branches on which
strategy it is.

With ``--continual.buffer.source`` the strategy is not run: the manifest is the export's selection,
either in frames mode (:func:`manifest_from_frames`: the export's own frames, an extra data source,
replayed at every task from task 0 on) or in provenance mode (:func:`manifest_from_source`: mapped back to
this run's source datasets, replayed once past); :mod:`lerobot_anchors.data.buffer_source` decides which.
"""

from __future__ import annotations

import hashlib
import logging

import numpy as np

from lerobot_anchors.errors import ContinualConfigError, RunStateError
from lerobot_anchors.samplers import Budget, BufferManifest, build_boundary
from lerobot_anchors.samplers.strategies.base import Boundary
from lerobot_anchors.train.context import RunContext
from lerobot_anchors.train.state import maybe_crash
from lerobot_anchors.train.tracking import log_mining
from lerobot_anchors.utils import atomic_write_json

logger = logging.getLogger(__name__)

MANIFEST_FILE = "buffer_manifest.json"
PUSHED_FILE = "buffer_pushed.json"  # written after a successful hub push


def manifest_path(ctx: RunContext, n: int):
    return ctx.task_dir(n) / MANIFEST_FILE


def load_manifest(ctx: RunContext, n: int) -> BufferManifest | None:
    """Boundary ``n``'s saved manifest, or None when it was not built yet; a corrupt one is a
    :class:`~lerobot_anchors.errors.RunStateError` naming the file (``BufferManifest.load``)."""
    path = manifest_path(ctx, n)
    if not path.exists():
        return None
    return BufferManifest.load(path)


def build_buffer(ctx: RunContext, n: int, previous: BufferManifest | None):
    """The replay manifest for task ``n`` (identical on every rank) and the mining result behind it.

    A manifest already on disk (a resumed run) is read back, not rebuilt: the buffer pi^{n-1} built.
    """
    from lerobot_anchors.samplers.registry import get_strategy

    cc, strategy = ctx.cc, ctx.strategy
    existing = load_manifest(ctx, n)
    if existing is not None:
        if ctx.is_main and cc.buffer.push_to_hub and len(existing) and not _pushed(ctx, n):
            push_buffer(ctx, n, existing)  # a push that failed (or was killed) is retried on resume
        return existing, None
    mining = None
    replay = ctx.buffer_replay
    if ctx.buffer_source is not None and replay is not None and replay.frames:
        manifest = manifest_from_frames(ctx, n)  # knowledge from elsewhere: replayed from task 0 on
    elif n == 0 or not strategy.replays:
        manifest = build_boundary(
            get_strategy("none")(), Boundary(ctx.past_data(n), Budget(0, "frames"), ctx.seed, n)
        )
    elif ctx.buffer_source is not None:
        manifest = manifest_from_source(ctx, n)
    else:
        from lerobot_anchors.train.mining import mine

        past = ctx.past_data(n)
        if strategy.needs_mining or cc.miner.measure_concentration:
            mining = mine(ctx, n, past, skip_disagreement=strategy.mining_skips_disagreement)
        boundary = Boundary(
            past=past,
            budget=Budget(cc.buffer.budget, cc.buffer.unit),
            seed=ctx.seed,
            task_index=n,
            total_tasks=ctx.n_tasks,
            previous=strategy.own(previous),
            mining=mining if strategy.needs_mining else None,
            tools=ctx.policy_tools() if strategy.needs_adapter else None,
            batch_size=ctx.cfg.batch_size,
            replay_share=cc.replay_share,
        )
        manifest = build_boundary(strategy, boundary)
        maybe_crash("mining", n)
        if mining is not None and ctx.is_main:
            write_buffer_stats(ctx, n, manifest, past, mining)
            log_mining(ctx, n)  # the boundary's mining statistics to wandb / trackio
    if ctx.is_main:
        manifest.save(manifest_path(ctx, n))
        if cc.buffer.push_to_hub and len(manifest) > 0:
            push_buffer(ctx, n, manifest)
    record_rank_digest(ctx, n, manifest)
    return manifest, mining


def write_buffer_stats(ctx: RunContext, n: int, manifest, past, mining, sample_counts=None) -> None:
    """Anchor concentration of the buffer (Appendix B.5) against pi^{n-1}'s own anchors.

    With ``sample_counts`` (strategies that select per step, e.g. MIR), over the 40 percent of the buffer
    replayed most during training.
    """
    from lerobot_anchors.eval.metrics import anchor_concentration

    conc = (
        anchor_concentration(
            manifest.indices,
            past.indices,
            mining.scores,
            sample_counts=sample_counts,
            tie_seed=mining.seed,  # equal scores are ranked as the mining that built the buffer ranks them
            count_tie_seed=mining.seed,
        )
        if len(manifest)
        else float("nan")
    )
    atomic_write_json(
        ctx.task_dir(n) / "buffer_stats.json",
        {"task_index": n, "size": len(manifest), "counts": manifest.counts(), "anchor_concentration": conc},
    )


def record_rank_digest(ctx: RunContext, n: int, manifest) -> None:
    digest = hashlib.sha256(np.asarray(manifest.indices, dtype=np.int64).tobytes()).hexdigest()
    rank = ctx.accelerator.process_index
    atomic_write_json(
        ctx.task_dir(n) / "ranks" / f"rank{rank}.json", {"rank": rank, "n": len(manifest), "sha256": digest}
    )


def _source_offsets(ctx: RunContext, loaded) -> list[int]:
    """Where each of the buffer's source datasets starts in this run's global index space."""
    starts = ctx.global_frames.frame_offsets
    by_repo = {s.repo_id: int(starts[p]) for p, s in enumerate(ctx.sources)}
    offsets = []
    for src in loaded.provenance.get("sources", []):
        if src.get("repo_id") not in by_repo:
            raise ContinualConfigError(
                f"--continual.buffer.source={ctx.cc.buffer.source} was exported from dataset "
                f"'{src.get('repo_id')}', which this run does not train on ({sorted(by_repo)}); pass that "
                "dataset with --dataset.repo_id or --continual.datasets."
            )
        offsets.append(by_repo[src["repo_id"]])
    return offsets or [0]


def manifest_from_source(ctx: RunContext, n: int) -> BufferManifest:
    """Replay exactly the frames of an exported buffer (those of them that are past at task n)."""
    source, loaded = ctx.cc.buffer.source, ctx.buffer_source
    indices = np.asarray(loaded.global_indices(_source_offsets(ctx, loaded)), dtype=np.int64)
    every_train = np.concatenate([ctx.frames[t].train for t in ctx.order])
    unknown = indices[~np.isin(indices, every_train)]
    if len(unknown):
        raise ContinualConfigError(
            f"--continual.buffer.source={source}: {len(unknown)} of its frames are not training frames of "
            f"this run (e.g. {unknown[:5].tolist()}); use a buffer exported from a run on the same dataset "
            "with the same --continual.heldout_episodes and policy windows."
        )
    past = ctx.past_data(n)
    keep = past.contains(indices)
    if not keep.all():
        logger.info(
            "task %d: %d of the source buffer's %d frames are not past frames yet; replaying the rest",
            n,
            int((~keep).sum()),
            len(indices),
        )
    sel = past.positions_of(indices[keep])
    return BufferManifest(
        indices=indices[keep],
        reasons=np.asarray(loaded.reasons)[keep],
        scores=np.asarray(loaded.scores, dtype=float)[keep],
        episode_ids=past.episode_ids[sel],
        task_ids=past.task_ids[sel],
        sampler=f"source:{source}",
        seed=ctx.seed,
        task_index=n,
        budget=Budget(int(keep.sum()), "frames"),
        meta={"source_mode": "provenance", "buffer_source": source},
    )


def manifest_from_frames(ctx: RunContext, n: int) -> BufferManifest:
    """Replay every selected frame of an exported buffer by its own frames (no source dataset needed).

    Indices are global indices of the export, the run's last data source (``offset + row``); episode ids
    continue the run's (``episode_offset +`` the export's episode); task ids are ``-1`` (the frames are not
    a task of this run's order). The same manifest at every task, task 0 included.
    """
    from lerobot_anchors.data.buffer_source import FOREIGN_TASK_ID

    replay, loaded = ctx.buffer_replay, ctx.buffer_source
    indices = replay.global_indices()
    logger.info(
        "task %d: replaying the %d frames of %s=%s by its own frames (source_mode=frames)",
        n,
        len(indices),
        "--continual.buffer.source",
        replay.source,
    )
    return BufferManifest(
        indices=indices,
        reasons=np.asarray(loaded.reasons),
        scores=np.asarray(loaded.scores, dtype=float),
        episode_ids=replay.global_episodes(),
        task_ids=np.full(len(indices), FOREIGN_TASK_ID, dtype=np.int64),
        sampler=replay.sampler,
        seed=ctx.seed,
        task_index=n,
        budget=Budget(len(indices), "frames"),
        meta={
            "source_mode": "frames",
            "buffer_source": replay.source,
            "buffer_repo_id": loaded.repo_id,
            "offset": int(replay.offset),
            "episode_offset": int(replay.episode_offset),
        },
    )


def provenance(ctx: RunContext, n: int) -> dict:
    """What an exported buffer says about where it came from: repo ids, revisions and content hashes
    (safe to publish); local paths go to the export's local-only file."""
    import dataclasses

    import lerobot_anchors
    from lerobot_anchors.data.export import make_provenance

    cc = ctx.cc
    return make_provenance(
        [(s.repo_id, s.root, s.revision) for s in ctx.sources],
        task_index=n,
        task=ctx.order[n],
        sampler=cc.sampler,
        seed=ctx.seed,
        budget=dataclasses.asdict(cc.buffer),
        miner=dataclasses.asdict(cc.miner),
        checkpoint=ctx.out / "checkpoints" / "last",
        local={"run_dir": str(ctx.out)},
        strategy_options=dataclasses.asdict(ctx.strategy.options),
        plugin_version=lerobot_anchors.__version__,
    )


def push_buffer(ctx: RunContext, n: int, manifest) -> None:
    """Export boundary ``n``'s buffer (once) and push it to ``<push_repo_prefix>_task<n>``.

    Resumable at every point: the export is atomic (``export_buffer`` renames a complete folder into
    place), every hub call is create-or-update, and ``buffer_pushed.json`` is written only after the hub
    accepted the commit. So a run killed here, or whose push failed (hub down, refused), redoes only what
    is missing when it is resumed (:func:`build_buffer` retries an unpushed manifest). A failed push stops
    the run (exit 1) after the manifest is saved, naming the repo and ``--resume=true``.
    """
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_anchors.data.export import BufferPushError, export_buffer
    from lerobot_anchors.data.export import push_buffer as _push

    cc = ctx.cc
    repo_id = f"{cc.buffer.push_repo_prefix}_task{n:02d}"
    root = ctx.task_dir(n) / "buffer_dataset"
    if not (root / "meta" / "info.json").exists():
        export_buffer(
            ctx.lerobot_datasets,
            manifest=manifest,
            delta_timestamps=resolve_delta_timestamps(ctx.cfg.policy, ctx.sources[0].meta),
            offsets=ctx.global_frames.frame_offsets.tolist(),
            repo_id=repo_id,
            root=root,
            provenance=provenance(ctx, n),
        )
    maybe_crash("push", n)  # fault injection: exported, not yet uploaded
    try:
        _push(root, repo_id)
    except BufferPushError as exc:
        raise RunStateError(
            f"task {n}'s replay buffer could not be pushed: {exc} The run stopped before training task {n} "
            "(its buffer manifest is saved); once the hub is reachable, continue with the same command and "
            "--resume=true, which retries the push (or resume with --continual.buffer.push_to_hub=false to "
            "train without pushing)."
        ) from exc
    atomic_write_json(ctx.task_dir(n) / PUSHED_FILE, {"repo_id": repo_id})


def _pushed(ctx: RunContext, n: int) -> bool:
    return (ctx.task_dir(n) / PUSHED_FILE).exists()
