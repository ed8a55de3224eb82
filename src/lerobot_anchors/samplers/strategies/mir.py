"""``mir``: Maximally Interfered Retrieval (Aljundi et al. 2019) over a RandER buffer.

The buffer is RandER's; what changes is what each step replays: the sampler draws ``candidates x r``
buffer frames per batch, and the step keeps the ``r`` whose loss would rise most after a virtual SGD step
on the current-task part of the batch. The virtual update uses the optimizer's current learning rate and
the parameters are restored bit-exactly afterwards (copied, not un-stepped). Losses come from the
adapter's ``loss_per_sample`` with per-frame noise, so "before" and "after" differ only by the update.

Every batch replays as many frames as RandER's (``round(replay_share * batch_size)``, the same share for
every baseline). What MIR can select depends on the buffer, and the plan says which case a run is in
(:attr:`ReplayPlan.selection`, logged and recorded in the manifest's ``meta["replay_plan"]``):

* ``mir_selects``: ``candidates x r`` distinct buffer frames per batch, the ``r`` most interfered kept.
* ``mir_candidates_capped``: the buffer has fewer than ``candidates x r`` frames but more than ``r``:
  each batch's candidates are the whole buffer and MIR keeps ``r`` of them (fewer than ``candidates``
  per slot).
* ``mir_no_selection``: the buffer holds at most ``r`` frames (e.g. 8-15 frames at a 1 % budget against
  32 replay slots of a 64-frame batch), or ``candidates`` is 1: there is nothing to choose, so MIR
  replays ``r`` buffer frames per batch exactly as RandER does (the same batches, no virtual update). A
  MIR result at such a budget is RandER's, and is reported as such.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from lerobot_anchors.checks import check_int
from lerobot_anchors.samplers.manifest import BufferManifest
from lerobot_anchors.samplers.strategies.base import (
    Boundary,
    ReplayPlan,
    ReplayStrategy,
    StepReplay,
)
from lerobot_anchors.samplers.strategies.random import random_buffer
from lerobot_anchors.utils import RngPurpose, task_seed

logger = logging.getLogger(__name__)

#: :attr:`ReplayPlan.selection` codes of MIR (see the module docstring).
MIR_SELECTS = "mir_selects"
MIR_CANDIDATES_CAPPED = "mir_candidates_capped"
MIR_NO_SELECTION = "mir_no_selection"


@dataclass
class MIROptions:
    """Options of MIR (``--continual.mir.*``)."""

    # Candidates drawn from the buffer per replay slot (C in the MIR paper); the step keeps 1 in C. At
    # most the whole buffer is drawn; a buffer no larger than the replay part of a batch leaves nothing to
    # select, and MIR then replays as RandER does (recorded as replay_plan.selection=mir_no_selection).
    candidates: int = 4

    def validate(self, prefix: str) -> None:
        check_int(f"{prefix}.candidates", self.candidates)


def mir_select(
    adapter,
    module,
    current_batch: dict,
    candidate_batch: dict,
    candidate_indices: np.ndarray,
    *,
    n_select: int,
    lr: float,
    seed: int,
    current_indices: np.ndarray | None = None,
) -> np.ndarray:
    """Positions (into the candidates) of the ``n_select`` frames MIR replays at this step.

    With ``current_indices`` the virtual update's loss uses per-frame noise too (the adapter's
    ``loss_per_sample``), so the choice does not depend on the global RNG; without it the policy's own
    ``forward`` draws its noise from the global RNG (seeded per task by the trainer).
    """
    import torch

    from lerobot_anchors.adapters.encode import frame_generators

    if n_select <= 0 or len(candidate_indices) == 0:
        return np.zeros(0, dtype=np.int64)
    if n_select >= len(candidate_indices):
        return np.arange(len(candidate_indices))
    cand = np.asarray(candidate_indices, dtype=np.int64)
    params = [p for p in module.parameters() if p.requires_grad]
    with torch.no_grad():
        before = adapter.loss_per_sample(candidate_batch, frame_generators(cand, seed))
    if current_indices is not None:
        cur = np.asarray(current_indices, dtype=np.int64)
        loss = adapter.loss_per_sample(current_batch, frame_generators(cur, seed + 1)).mean()
    else:
        loss, _ = module.forward(current_batch)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    saved = [p.detach().clone() for p in params]
    try:
        with torch.no_grad():
            for p, g in zip(params, grads):
                if g is not None:
                    p.add_(g, alpha=-lr)
            after = adapter.loss_per_sample(candidate_batch, frame_generators(cand, seed))
    finally:
        with torch.no_grad():
            for p, s in zip(params, saved):
                p.copy_(s)
    interference = (after - before).float().cpu().numpy()
    # Largest increase first; ties by position so the choice is deterministic.
    order = np.lexsort((np.arange(len(interference)), -interference))
    return np.sort(order[:n_select])


class MIR(ReplayStrategy):
    name = "mir"
    summary = "MIR: RandER buffer; each step replays the most interfered of candidates x r buffer frames"
    Options = MIROptions
    needs_adapter = True
    concentration_from_replay_counts = True

    def build(self, b: Boundary) -> BufferManifest:
        return random_buffer(b, self.name)

    def replay_plan(self, batch_size: int, replay_share: float, buffer_size: int) -> ReplayPlan:
        plan = super().replay_plan(batch_size, replay_share, buffer_size)  # RandER's replay count
        r, c = plan.n_replay, int(self.options.candidates)
        if r == 0:
            return plan
        n_cand = min(r * c, buffer_size)
        if n_cand <= r:
            note = (
                f"MIR selects nothing: {r} replay slots x candidates={c} = {r * c} candidates >= the "
                f"{buffer_size}-frame buffer, which is no larger than the {r} frames a batch replays; "
                f"each batch replays {r} buffer frames as RandER does"
            )
            logger.warning("%s.", note)
            return replace(plan, selection=MIR_NO_SELECTION, note=note)
        if n_cand < r * c:
            selection = MIR_CANDIDATES_CAPPED
            note = (
                f"MIR candidates capped at the {buffer_size}-frame buffer ({r} x {c} = {r * c} asked): each "
                f"batch keeps the {r} most interfered of the whole buffer ({n_cand / r:.2f} per slot)"
            )
        else:
            selection = MIR_SELECTS
            note = f"MIR keeps the {r} most interfered of {n_cand} candidates per batch ({c} per slot)"
        logger.info("%s.", note)
        n_current = plan.n_current
        return ReplayPlan(
            n_current + n_cand,
            n_cand / (n_current + n_cand),
            n_current,
            r,
            selects=True,
            selection=selection,
            note=note,
        )

    def select_replay(self, step: StepReplay) -> np.ndarray:
        t = step.tools
        pos = mir_select(
            t.adapter,
            t.module,
            t.batch_fn(step.current),
            t.batch_fn(step.candidates),
            step.candidates,
            n_select=step.n_select,
            lr=step.lr,
            seed=task_seed(step.seed, step.task_index, RngPurpose.MIR_BATCH, step.batch_index),
            current_indices=step.current,
        )
        return step.candidates[pos]
