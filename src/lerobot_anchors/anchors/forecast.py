"""A forgetting forecast from the mining alone: which old task will training task ``n`` hurt, and how much.

Why this works (paper §3.2 and §4): forgetting of an old task ``i`` during new-task training comes from
new frames that (1) the old policy ``pi^{n-1}`` places in the latent region of task ``i`` (observation
overlap, step 1) and (2) whose action labels the old policy does not produce there (action
disagreement, step 2). Training fits those labels and drags the action the policy outputs in that region
away from what task ``i`` needs. Step 3 retrieves the Memory Anchors as the old frames nearest to these
disagreeing new frames: so the *anchors* are exactly where the conflict lands, and the task they belong
to is the task at risk.

The forecast therefore sends each disagreeing new frame's *excess* disagreement to its ``k`` nearest old
frames (the same latent space and ``k`` as step 3) and adds it up per old task::

    e(s)          = max(0, d(s) - b) / b           for s in the disagreement set D_OD, 0 elsewhere
    p_i(s)        = |{a in kNN_old(s) : task(a) = i}| / k
    forecast_i    = (1 / N_new) * sum_{s in D_OD} e(s) * p_i(s)

``d(s)`` is the old policy's noise -> denoise disagreement on new frame ``s``; ``b`` is the baseline
disagreement of frames the policy handles well: the mean held-out old-task disagreement (the ``mu`` of
step 2's ``mu + 2 sigma``) when there is one, else the median disagreement over the new frames. Dividing
by ``b`` makes the value unitless (comparable across boundaries, policies and suites), and dividing by
``N_new`` makes it the *average* excess disagreement per new-task frame that lands on task ``i``: a
boundary whose new task hardly conflicts with anything forecasts little forgetting for every old task,
one whose whole new task contradicts task ``i`` forecasts a lot for ``i``. ``sum_i forecast_i`` is the
boundary's total conflict.

Without a disagreement probe (the no-disagreement ablation's mining) every overlap frame counts with
``e(s) = 1``: the forecast falls back to "share of overlap landing on task i".

Everything here is pure numpy (plus FAISS for the exact kNN when it is installed); the trainer calls it
from :mod:`lerobot_anchors.train.mining` and the ``lerobot-anchors-forecast`` CLI from a checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["FORECAST_METHOD", "excess_disagreement", "forecast_forgetting", "knn_old"]

#: Name and version of the formula above, written into every report (change it when the formula changes).
FORECAST_METHOD = "excess_disagreement_knn_v1"


def knn_old(old_latents: np.ndarray, queries: np.ndarray, k: int, *, batch_size: int = 1024) -> np.ndarray:
    """Positions of the ``k`` nearest old latents (squared L2) of each query, shape ``(Q, k)``.

    Exact search. Cost ``Q x N_old``: the queries are the disagreement set, which step 2 keeps small.
    """
    old = np.ascontiguousarray(old_latents, dtype=np.float32)
    q = np.ascontiguousarray(queries, dtype=np.float32)
    k = int(min(k, len(old)))
    if len(q) == 0 or k == 0:
        return np.zeros((len(q), k), dtype=np.int64)
    try:
        import faiss

        index = faiss.IndexFlatL2(old.shape[1])
        index.add(old)
        _, nn = index.search(q, k)
        return nn.astype(np.int64)
    except ImportError:  # pragma: no cover - faiss-cpu is a dependency; numpy keeps this usable without it
        old_sq = (old.astype(np.float64) ** 2).sum(1)
        out = np.empty((len(q), k), dtype=np.int64)
        for start in range(0, len(q), batch_size):
            block = q[start : start + batch_size].astype(np.float64)
            d = old_sq[None, :] - 2.0 * block @ old.T.astype(np.float64)
            part = np.argpartition(d, k - 1, axis=1)[:, :k]
            order = np.take_along_axis(d, part, 1).argsort(1, kind="stable")
            out[start : start + batch_size] = np.take_along_axis(part, order, 1)
        return out


def excess_disagreement(
    disagreement: np.ndarray | None, selected: np.ndarray, n_new: int, baseline: float | None
) -> tuple[np.ndarray, float | None]:
    """``e(s)`` for the selected (disagreement-set) new frames and the baseline ``b`` used.

    With no disagreement (the ablation) every selected frame weighs 1 and ``b`` is None.
    """
    selected = np.asarray(selected, dtype=np.int64)
    if disagreement is None:
        return np.ones(len(selected), dtype=np.float64), None
    d = np.asarray(disagreement, dtype=np.float64).reshape(-1)
    if len(d) != n_new:
        raise ValueError(f"disagreement has {len(d)} entries but there are {n_new} new frames; pass one per frame.")
    b = float(baseline) if baseline is not None and math.isfinite(baseline) and baseline > 0 else None
    if b is None:
        finite = d[np.isfinite(d)]
        b = float(np.median(finite)) if finite.size else 1.0
        b = b if b > 0 else 1.0
    e = np.maximum(0.0, d[selected] - b) / b
    return np.where(np.isfinite(e), e, 0.0), b


def forecast_forgetting(
    old_latents: Any,
    old_task_ids: Any,
    new_latents: Any,
    disagreement_indices: Any,
    new_disagreement: Any = None,
    *,
    baseline: float | None = None,
    k: int = 10,
    task_names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Forecast how much each old task will be forgotten when training on the new task (module docstring).

    Args:
        old_latents: ``(N_old, D)`` latents of the past frames under ``pi^{n-1}`` (the miner's ``old``).
        old_task_ids: ``(N_old,)`` training-order position of each past frame's task.
        new_latents: ``(N_new, D)`` latents of the new task's frames.
        disagreement_indices: positions into the new frames of the disagreement set D_OD
            (``MiningResult.disagreement_indices``).
        new_disagreement: ``(N_new,)`` disagreement of each new frame, or None (ablation: weight 1).
        baseline: the baseline disagreement ``b`` (held-out ``mu``); None: the median new-frame value.
        k: neighbours per disagreeing new frame (use the miner's ``k``).
        task_names: names of the old tasks by position (default ``"task <i>"``).

    Returns:
        A JSON-safe dict (the shape documented in ``docs/forecast.md``): ``method``, ``baseline``, ``k``,
        ``n_new``, ``n_disagreement``, ``total`` (sum over tasks), ``per_task`` (one record per old task:
        ``task_index``, ``task``, ``forecast``, ``anchor_share`` = mean ``p_i`` over D_OD, ``n_frames``)
        and ``ranking`` (task names, most forgetting forecast first; ties by task position).
    """
    old = np.asarray(old_latents, dtype=np.float32)
    new = np.asarray(new_latents, dtype=np.float32)
    tids = np.asarray(old_task_ids, dtype=np.int64).reshape(-1)
    if old.ndim != 2 or new.ndim != 2 or old.shape[1] != new.shape[1]:
        raise ValueError(
            f"old_latents {old.shape} and new_latents {new.shape} must be (N, D) with the same D."
        )
    if len(tids) != len(old):
        raise ValueError(f"old_task_ids has {len(tids)} entries for {len(old)} old latents; pass one per frame.")
    if len(old) == 0 or len(new) == 0:
        raise ValueError("the forecast needs at least one old and one new frame.")
    if int(k) < 1:
        raise ValueError(f"k={k!r} must be >= 1.")
    sel = np.unique(np.asarray(disagreement_indices, dtype=np.int64).reshape(-1))
    if len(sel) and (sel.min() < 0 or sel.max() >= len(new)):
        raise ValueError(f"disagreement_indices must be positions in [0, {len(new)}) into the new frames.")
    n_tasks = int(tids.max()) + 1
    names = list(task_names) if task_names is not None else [f"task {i}" for i in range(n_tasks)]
    if len(names) < n_tasks:
        raise ValueError(f"task_names has {len(names)} names but the old frames hold {n_tasks} tasks.")
    e, b = excess_disagreement(new_disagreement, sel, len(new), baseline)
    nn = knn_old(old, new[sel], int(k))
    k_eff = nn.shape[1] if nn.ndim == 2 and nn.shape[1] else 1
    share = np.zeros((len(sel), n_tasks), dtype=np.float64)  # p_i(s)
    for col in range(nn.shape[1]):
        np.add.at(share, (np.arange(len(sel)), tids[nn[:, col]]), 1.0 / k_eff)
    forecast = (e[:, None] * share).sum(0) / len(new)
    anchor_share = share.mean(0) if len(sel) else np.zeros(n_tasks)
    counts = np.bincount(tids, minlength=n_tasks)
    order = sorted(range(n_tasks), key=lambda i: (-forecast[i], i))
    return {
        "method": FORECAST_METHOD,
        "baseline": b,
        "k": int(k_eff),
        "n_new": int(len(new)),
        "n_disagreement": int(len(sel)),
        "mean_excess": float(e.mean()) if len(e) else 0.0,
        "total": float(forecast.sum()),
        "per_task": [
            {
                "task_index": i,
                "task": names[i],
                "forecast": float(forecast[i]),
                "anchor_share": float(anchor_share[i]),
                "n_frames": int(counts[i]),
            }
            for i in range(n_tasks)
        ],
        "ranking": [names[i] for i in order],
    }
