"""``gss``: Gradient-based Sample Selection (Aljundi et al. 2019), the greedy variant.

The buffer is curated for gradient diversity. At each task boundary the frames of the task that just
ended stream past the previous GSS buffer in a seeded order; a frame's score ``c`` is 1 + its largest
cosine similarity to the gradients of ``n_compare`` random buffer frames; a full buffer considers only
frames with ``c < 1`` (gradient opposed to every compared one) and replaces a frame ``i`` drawn
proportionally to the stored scores with probability ``c_i / (c_i + c)``.

Gradients are restricted to the last parameter tensors of the policy, up to ``max_grad_params`` values
(the head that maps features to actions), to keep one gradient per candidate in memory; the same
approximation GSS-style coresets commonly use.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lerobot_anchors.checks import check_int
from lerobot_anchors.samplers.manifest import BufferManifest, Reason
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy, make_manifest
from lerobot_anchors.utils import RngPurpose, task_rng, task_seed

logger = logging.getLogger(__name__)


@dataclass
class GSSOptions:
    """Options of GSS-Greedy (``--continual.gss.*``)."""

    # Frames of the task that just ended that stream past the buffer at each boundary (a seeded
    # subsample; the gradient of each one is computed).
    pool: int = 2000
    # Buffer frames each candidate's gradient is compared with.
    n_compare: int = 10
    # Gradient values kept per frame (the last parameter tensors of the policy).
    max_grad_params: int = 200_000

    def validate(self, prefix: str) -> None:
        check_int(f"{prefix}.pool", self.pool)
        check_int(f"{prefix}.n_compare", self.n_compare)
        check_int(f"{prefix}.max_grad_params", self.max_grad_params)


def _head_params(module, max_values: int) -> list:
    chosen, total = [], 0
    for p in reversed([p for p in module.parameters() if p.requires_grad]):
        if total + p.numel() > max_values and chosen:
            break
        chosen.append(p)
        total += p.numel()
    return chosen


def frame_gradients(
    adapter,
    module,
    batch_fn: Callable[[np.ndarray], dict],
    indices: np.ndarray,
    *,
    seed: int,
    max_grad_params: int = 200_000,
) -> np.ndarray:
    """(N, G) unit-norm gradients of each frame's loss w.r.t. the policy's head parameters."""
    import torch

    from lerobot_anchors.adapters.encode import frame_generators

    params = _head_params(module, max_grad_params)
    out = np.zeros((len(indices), sum(p.numel() for p in params)), dtype=np.float32)
    gens = frame_generators(np.asarray(indices, dtype=np.int64), seed)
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


class GSS(ReplayStrategy):
    name = "gss"
    summary = "GSS-Greedy: a buffer curated for gradient diversity as each task's frames stream past it"
    Options = GSSOptions
    needs_adapter = True

    def build(self, b: Boundary) -> BufferManifest:
        if b.tools is None:
            raise ValueError(
                "sampler 'gss' selects by per-frame gradients, which need the policy: pass "
                "Boundary.tools (the trainer does)."
            )
        opts, past, n = self.options, b.past, b.task_index
        size = b.budget.resolve_frames(len(past), past.n_episodes)
        prev = b.previous
        kept = np.asarray(prev.indices, dtype=np.int64) if prev is not None else np.zeros(0, np.int64)
        kept_scores = np.asarray(prev.scores, dtype=float) if prev is not None else np.zeros(0)
        just_ended = past.indices[past.task_ids == n - 1]  # the frames of task n-1, in training order
        rng = task_rng(b.seed, n, RngPurpose.GSS_STREAM)
        stream = rng.permutation(just_ended)[: opts.pool]
        candidates = np.concatenate([kept, stream])
        t0 = time.perf_counter()
        grads = frame_gradients(
            b.tools.adapter,
            b.tools.module,
            b.tools.batch_fn,
            candidates,
            seed=task_seed(b.seed, n, RngPurpose.GSS_GRADIENTS),
            max_grad_params=opts.max_grad_params,
        )
        ids, scores = gss_greedy(
            grads[: len(kept)],
            kept_scores,
            grads[len(kept) :],
            size,
            n_compare=opts.n_compare,
            seed=task_seed(b.seed, n, RngPurpose.GSS_GREEDY),
        )
        positions = past.positions_of(candidates[ids])
        logger.info(
            "GSS buffer at boundary %d: %d frames from %d candidates in %.1f s",
            n,
            len(ids),
            len(candidates),
            time.perf_counter() - t0,
        )
        manifest = make_manifest(
            b,
            self.name,
            positions,
            [Reason.GSS] * len(ids),
            scores,
            per_frame_scores=True,
            meta={"n_candidates": len(candidates), "n_frames_budget": size},
        )
        return manifest
