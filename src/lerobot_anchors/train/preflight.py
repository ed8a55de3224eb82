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


def preflight(ctx) -> None:
    """The checks that need the task frames (the flag-only ones ran in ``entry.prepare_config``)."""
    check_boundaries(ctx)
