"""Everything a run will need, checked once the task frames are known and before any weight is built.

A wrong budget, share or combination of flags must fail in seconds with the flag to fix, not after task
0 has trained for hours.
"""

from __future__ import annotations

import logging

from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.samplers import Budget

logger = logging.getLogger(__name__)


def check_flags_apply(cc) -> None:
    """Flags that have no effect with the chosen strategy are errors, not silent no-ops."""
    strategy = cc.strategy()
    if not strategy.replays:
        for flag, set_ in (
            ("--continual.buffer.source", cc.buffer.source is not None),
            ("--continual.buffer.push_to_hub", cc.buffer.push_to_hub),
        ):
            if set_:
                raise ContinualConfigError(
                    f"{flag} has no effect with --continual.sampler={cc.sampler} (no replay); remove it or pick a "
                    "replay sampler."
                )
    elif cc.buffer.source is None and cc.buffer.budget == 0:
        raise ContinualConfigError(
            f"--continual.buffer.budget=0 with --continual.sampler={cc.sampler} replays nothing; use "
            "--continual.sampler=none for sequential fine-tuning, or pass a budget > 0."
        )
    if cc.order_seed is not None and cc.order_seed < 0:
        raise ContinualConfigError(f"--continual.order_seed={cc.order_seed} must be >= 0 (or unset).")
    for flag in flags_without_effect(cc):
        logger.warning("%s has no effect with --continual.sampler=%s; it is ignored.", flag, cc.sampler)


# Resolved by the entry point from the policy type when left unset: not a user's choice.
_RESOLVED_FIELDS = {"disagreement_threshold"}


def _changed(section, default, prefix: str) -> list[str]:
    """``--<prefix>.<field>=<value>`` for each field of ``section`` that differs from its default."""
    import dataclasses

    return [
        f"--{prefix}.{f.name}={getattr(section, f.name)}"
        for f in dataclasses.fields(section)
        if f.name not in _RESOLVED_FIELDS and getattr(section, f.name) != getattr(default, f.name)
    ]


def flags_without_effect(cc) -> list[str]:
    """Flags set away from their defaults that the chosen strategy never reads: logged, not refused.

    The decision per flag (docs/reliability.md): a flag that would make the user believe replay happens
    (``buffer.source``, ``buffer.push_to_hub`` without replay, ``budget=0`` with replay) is an error in
    :func:`check_flags_apply`; the sizes below only waste nothing, and study scripts share one flag list
    across samplers, so they are a warning. Without replay (``none``, ``joint``): ``--continual.buffer.*``
    (budget, unit), ``--continual.replay_share`` and ``--continual.miner.*``; with a replay sampler that
    needs no policy internals (``fixed``, ``random``) and measures no concentration: ``--continual.miner.*``;
    with evaluation off:
    ``--continual.eval.*`` (its episodes, batch size, seed, ``all_tasks``; the held-out loss still runs).
    """
    import dataclasses

    from lerobot_anchors.config import BufferConfig, ContinualEvalConfig, MinerConfig

    strategy = cc.strategy()
    flags: list[str] = []
    if not strategy.replays:
        default = BufferConfig()
        flags += [
            f"--continual.buffer.{name}={getattr(cc.buffer, name)}"
            for name in ("budget", "unit")
            if getattr(cc.buffer, name) != getattr(default, name)
        ]
        share_default = next(f.default for f in dataclasses.fields(cc) if f.name == "replay_share")
        if cc.replay_share != share_default:
            flags.append(f"--continual.replay_share={cc.replay_share}")
    # A replay sampler without policy internals still mines when it measures its anchor concentration.
    mines = cc.miner.measure_concentration or cc.miner.independent_concentration
    if not strategy.replays or not (strategy.needs_adapter or mines):
        flags += _changed(cc.miner, MinerConfig(), "continual.miner")
    if not cc.eval.enable:
        eval_default = ContinualEvalConfig()
        flags += [
            f"--continual.eval.{name}={getattr(cc.eval, name)}"
            for name in ("n_episodes", "batch_size", "seed", "all_tasks")
            if getattr(cc.eval, name) != getattr(eval_default, name)
        ]
    return flags


def check_boundaries(ctx) -> None:
    """Every boundary's budget against the past it will have, through the strategy's own check."""
    cc = ctx.cc
    if not ctx.strategy.replays or cc.buffer.source is not None:
        return
    budget = Budget(cc.buffer.budget, cc.buffer.unit)
    for n in range(1, ctx.n_tasks):
        past = ctx.past_data(n)
        try:
            ctx.strategy.check_boundary(past, budget, ctx.n_tasks)
        except ValueError as e:
            raise ContinualConfigError(
                f"at the boundary before task {n} ('{ctx.order[n]}', {len(past)} past training frames): {e}"
            ) from None


def check_buffer_source(cc) -> None:
    """``--continual.buffer.source``: a local folder must be an exported buffer, anything else a hub repo
    id. A usage error (exit 2) here; a download that fails (offline, refused) stays a runtime error (exit 1)
    of ``load_buffer``, which runs right after."""
    from pathlib import Path

    from lerobot_anchors.data.export.common import PROVENANCE_FILE

    source = cc.buffer.source
    if source is None:
        return
    path = Path(source)
    flag = f"--continual.buffer.source={source}"
    if (path / "meta" / "info.json").is_file():
        if not (path / PROVENANCE_FILE).is_file():
            raise ContinualConfigError(
                f"{flag} is a LeRobot dataset but not a lerobot-anchors buffer (no {PROVENANCE_FILE}); export "
                "one with `lerobot-anchors-buffer --action=export` and pass its root."
            )
        return
    if str(source).count("/") != 1 or path.is_absolute() or path.exists():
        what = "a folder without meta/info.json" if path.is_dir() else "not an existing folder"
        raise ContinualConfigError(
            f"{flag} is {what} and not a hub repo id '<user>/<name>'; pass the root of a buffer exported "
            "with `lerobot-anchors-buffer --action=export`, or its hub repo id."
        )


def check_env_tasks(ctx) -> None:
    """Every task the evaluation will ask for exists in ``--env``: matched once here (it builds one env per
    task) as a usage error, and kept in ``ctx.env_tasks`` for the evaluation."""
    cc, cfg = ctx.cc, ctx.cfg
    if not cc.eval.enable or not ctx.is_main or cfg.env is None:
        return
    from lerobot_anchors.eval.rollout import discover_env_tasks, match_tasks_to_env

    try:
        ctx.env_tasks = match_tasks_to_env(ctx.order, discover_env_tasks(cfg.env), cfg.env.type)
    except ValueError as e:
        raise ContinualConfigError(str(e)) from None


def preflight(ctx) -> None:
    """The checks that need the task frames (the flag-only ones ran in ``entry.prepare_config``)."""
    check_boundaries(ctx)
    check_buffer_source(ctx.cc)
    check_env_tasks(ctx)
