"""The paper's replay baselines that need the policy itself: MIR and GSS.

* **MIR** (Maximally Interfered Retrieval, Aljundi et al. 2019): the buffer is a RandER buffer, but at
  every step the replay part of the batch is the ``r`` frames, out of ``C * r`` candidates drawn from the
  buffer, whose loss would rise most after a virtual SGD step on the current-task part of the batch.
* **GSS** (Gradient-based Sample Selection, Aljundi et al. 2019, the greedy variant): the buffer is curated
  for gradient diversity. At each task boundary the frames of the task that just ended stream past the
  buffer in a seeded order; a frame's score ``c`` is 1 + its largest cosine similarity to the gradients
  of ``n_compare`` random buffer frames; a full buffer considers only frames with ``c < 1`` (gradient
  opposed to every compared one) and replaces a frame ``i`` drawn proportionally to the stored scores
  with probability ``c_i / (c_i + c)``.

Both only use the adapter's per-frame loss, so they work for any policy with an adapter. Gradients are
restricted to the last parameter tensors of the policy, up to ``max_grad_params`` values (the head that
maps features to actions), to keep one gradient per buffer frame in memory; documented, and the same
approximation GSS-style coresets commonly use.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
import torch

logger = logging.getLogger(__name__)


def _frame_generators(indices: Sequence[int], seed: int) -> list[torch.Generator]:
    from lerobot_anchors.adapters.encode import frame_generators

    return frame_generators(np.asarray(indices, dtype=np.int64), seed)


def mir_select(
    adapter,
    module: torch.nn.Module,
    current_batch: dict,
    candidate_batch: dict,
    candidate_indices: np.ndarray,
    *,
    n_select: int,
    lr: float,
    seed: int,
) -> np.ndarray:
    """Positions (into the candidates) of the ``n_select`` frames MIR replays at this step.

    The virtual update is plain SGD with the optimizer's current learning rate on the current-task loss;
    the parameters are restored bit-exactly afterwards (copied, not un-stepped).
    """
    if n_select <= 0 or len(candidate_indices) == 0:
        return np.zeros(0, dtype=np.int64)
    if n_select >= len(candidate_indices):
        return np.arange(len(candidate_indices))
    params = [p for p in module.parameters() if p.requires_grad]
    with torch.no_grad():
        before = adapter.loss_per_sample(candidate_batch, _frame_generators(candidate_indices, seed))
    loss, _ = module.forward(current_batch)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    saved = [p.detach().clone() for p in params]
    try:
        with torch.no_grad():
            for p, g in zip(params, grads):
                if g is not None:
                    p.add_(g, alpha=-lr)
            after = adapter.loss_per_sample(candidate_batch, _frame_generators(candidate_indices, seed))
    finally:
        with torch.no_grad():
            for p, s in zip(params, saved):
                p.copy_(s)
    interference = (after - before).float().cpu().numpy()
    # Largest increase first; ties by position so the choice is deterministic.
    order = np.lexsort((np.arange(len(interference)), -interference))
    return np.sort(order[:n_select])


def _head_params(module: torch.nn.Module, max_values: int) -> list[torch.nn.Parameter]:
    chosen, total = [], 0
    for p in reversed([p for p in module.parameters() if p.requires_grad]):
        if total + p.numel() > max_values and chosen:
            break
        chosen.append(p)
        total += p.numel()
    return chosen


def frame_gradients(
    adapter,
    module: torch.nn.Module,
    batch_fn: Callable[[np.ndarray], dict],
    indices: np.ndarray,
    *,
    seed: int,
    max_grad_params: int = 200_000,
) -> np.ndarray:
    """(N, G) unit-norm gradients of each frame's loss w.r.t. the policy's head parameters."""
    params = _head_params(module, max_grad_params)
    out = np.zeros((len(indices), sum(p.numel() for p in params)), dtype=np.float32)
    gens = _frame_generators(indices, seed)
    for i, idx in enumerate(np.asarray(indices, dtype=np.int64)):
        loss = adapter.loss_per_sample(batch_fn(np.array([idx])), [gens[i]])[0]
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        flat = torch.cat(
            [(g if g is not None else torch.zeros_like(p)).reshape(-1) for g, p in zip(grads, params)]
        )
        out[i] = flat.detach().float().cpu().numpy()
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.maximum(norms, 1e-12)


def gss_greedy(
    buffer_grads: np.ndarray,
    buffer_scores: np.ndarray,
    stream_grads: np.ndarray,
    size: int,
    *,
    n_compare: int = 10,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """GSS-Greedy over a stream. Returns (ids, scores): ids < len(buffer) are kept buffer frames, ids >=
    len(buffer) are stream frames (offset by len(buffer)). Pure numpy, seeded."""
    rng = np.random.default_rng(seed)
    n_buf = len(buffer_grads)
    grads = np.concatenate([buffer_grads, stream_grads]) if n_buf else stream_grads
    ids = list(range(n_buf))
    scores = list(np.asarray(buffer_scores, dtype=float))
    for j in range(len(stream_grads)):
        item = n_buf + j
        g = grads[item]
        if not ids:
            ids.append(item)
            scores.append(1.0)
            continue
        compare = rng.choice(len(ids), size=min(n_compare, len(ids)), replace=False)
        c = float(np.max(grads[np.asarray(ids)[compare]] @ g)) + 1.0
        if len(ids) < size:
            ids.append(item)
            scores.append(c)
            continue
        if c >= 1.0:  # a full buffer only takes frames whose gradient opposes all compared ones
            continue
        weights = np.asarray(scores) / np.sum(scores)
        victim = int(rng.choice(len(ids), p=weights))
        if rng.random() < scores[victim] / (scores[victim] + c):
            ids[victim] = item
            scores[victim] = c
    return np.asarray(ids, dtype=np.int64), np.asarray(scores, dtype=float)
