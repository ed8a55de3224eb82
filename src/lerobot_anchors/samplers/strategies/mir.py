"""``mir``: Maximally Interfered Retrieval (Aljundi et al. 2019) over a RandER buffer.

The buffer is RandER's; what changes is what each step replays: the sampler draws ``candidates x r``
buffer frames per batch, and the step keeps the ``r`` whose loss would rise most after a virtual SGD step
on the current-task part of the batch. The virtual update uses the optimizer's current learning rate and
the parameters are restored bit-exactly afterwards (copied, not un-stepped). Losses come from the
adapter's ``loss_per_sample`` with per-frame noise, so "before" and "after" differ only by the update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


@dataclass
class MIROptions:
    """Options of MIR (``--continual.mir.*``)."""

    # Candidates drawn from the buffer per replay slot (C in the MIR paper); the step keeps 1 in C.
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
        if buffer_size == 0:
            return super().replay_plan(batch_size, replay_share, buffer_size)
        n_replay = int(math.floor(replay_share * batch_size + 0.5))
        n_current = batch_size - n_replay
        n_cand = min(n_replay * self.options.candidates, buffer_size)
        return ReplayPlan(n_current + n_cand, n_cand / (n_current + n_cand), n_current, n_replay, selects=True)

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
