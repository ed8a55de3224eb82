"""``random``: RandER, transitions drawn uniformly without replacement from the whole past, redrawn at
every boundary (the paper's main baseline).

RandER's draw is the head of one seeded permutation of the past frames, :func:`rander_order`. The
strategies compared with it read the same permutation (common random numbers): AnchorER's random fill
is the first non-anchor frames of it and the removal study's buffer the first frames that were not
removed, so for one (seed, task) their buffers differ from RandER's only where the method differs, and
paired differences between them carry no extra sampling noise from independent draws.
"""

from __future__ import annotations

import numpy as np

from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy, make_manifest
from lerobot_anchors.utils import RngPurpose, task_rng


def rander_order(seed: int, task_index: int, n_past: int) -> np.ndarray:
    """RandER's stream at boundary ``task_index``: a seeded permutation of the past positions ``0..n_past-1``.

    RandER keeps its first ``M``; :func:`first_of_order` reads it past excluded frames for the strategies
    that share it. A pure function of (seed, task_index, n_past).
    """
    return task_rng(seed, task_index, RngPurpose.RANDOM_DRAW).permutation(int(n_past)).astype(np.int64)


def first_of_order(order: np.ndarray, m: int, exclude: np.ndarray | None = None) -> np.ndarray:
    """The first ``m`` positions of ``order`` that are not in ``exclude``, in ascending order.

    With ``exclude`` empty this is RandER's buffer; since at most ``len(exclude)`` of RandER's ``M``
    frames are excluded, the first ``M - len(exclude)`` kept ones are all in RandER's buffer.

    Raises:
        ValueError: fewer than ``m`` positions are left.
    """
    order = np.asarray(order, dtype=np.int64)
    if exclude is not None and len(exclude):
        order = order[~np.isin(order, np.asarray(exclude, dtype=np.int64))]
    if m > len(order):
        raise ValueError(f"{m} frames asked of a pool of {len(order)}.")
    return np.sort(order[:m])


def random_buffer(b: Boundary, name: str) -> BufferManifest:
    """The RandER buffer of a boundary (also what MIR stores)."""
    n_past = len(b.past)
    m = b.budget.resolve_frames(n_past, b.past.n_episodes)
    positions = first_of_order(rander_order(b.seed, b.task_index, n_past), m)
    return make_manifest(b, name, positions, [Reason.RANDOM] * m, meta={"n_frames_budget": m})


class RandER(ReplayStrategy):
    name = "random"
    summary = "RandER: uniform over all past training frames, redrawn at every task boundary"

    def build(self, b: Boundary) -> BufferManifest:
        return random_buffer(b, self.name)
