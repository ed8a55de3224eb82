"""Continual-learning metrics as small pure functions (numpy only).

The spec is the paper's Appendix B.4 ("Continual Learning Metrics Details") and B.5 ("Memory Anchor
Concentration Metric Details").

Conventions
-----------
``c`` is an ``(N, N)`` *success matrix*: ``c[i, j]`` is the success rate (a fraction in ``[0, 1]``) on the
task at training-order position ``i`` after the policy has been trained up to (and including) task ``j``.
Indices are 0-based here; the paper writes them 1-based (``c_{i,k}``, ``i = 1..N``). Entries below the
diagonal (``j < i``) are zero-shot evaluations of tasks not yet trained: no metric uses them and they may be
NaN. Entries on and above the diagonal should be evaluated; a NaN there propagates to the per-task value
(and hence to the average) rather than being silently skipped, so a missing evaluation is visible. To
score a run that is still in progress, slice the matrix to the tasks trained so far (``c[:k + 1, :k + 1]``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "all_metrics",
    "anchor_concentration",
    "auc",
    "auc_per_task",
    "concentrations",
    "delta_pairs",
    "fwt",
    "fwt_per_task",
    "heldout_loss_metrics",
    "mean_sem",
    "nbt",
    "nbt_per_task",
    "pairwise_delta",
    "summarize_runs",
    "task_conflict_nbt",
    "top_anchor_overlap",
    "top_anchor_set",
    "top_conflict_pairs",
]


# --------------------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------------------
def _as_success_matrix(c: Any, name: str = "c") -> np.ndarray:
    """Return ``c`` as a float64 square matrix, or raise a ValueError that says how to fix it.

    Values must be fractions: LeRobot's ``eval_policy_all`` reports ``pc_success`` in percent, and feeding
    percentages here would silently scale every metric by 100.
    """
    try:
        arr = np.asarray(c, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"`{name}` must be a numeric (N, N) success matrix; got {type(c).__name__}") from exc
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(
            f"`{name}` must be a square (N, N) success matrix (rows = task evaluated, columns = after "
            f"training task j); got shape {arr.shape}"
        )
    if arr.shape[0] == 0:
        raise ValueError(f"`{name}` must hold at least one task; got shape {arr.shape}")
    finite = arr[np.isfinite(arr)]
    if np.isinf(arr).any():
        raise ValueError(f"`{name}` contains +/-inf; use NaN for entries that were not evaluated")
    if finite.size and (finite.min() < 0.0 or finite.max() > 1.0):
        raise ValueError(
            f"`{name}` values must be success fractions in [0, 1] (got range [{finite.min():g}, "
            f"{finite.max():g}]); if these are LeRobot `pc_success` percentages, divide by 100"
        )
    return arr


def _check_names(task_names: Sequence[str], n: int, name: str = "task_names") -> list[str]:
    """Check that there is exactly one distinct name per row of the success matrix."""
    if isinstance(task_names, str):
        raise ValueError(f"`{name}` must be a sequence of task names, not a single string")
    names = [str(t) for t in task_names]
    if len(names) != n:
        raise ValueError(
            f"`{name}` has {len(names)} entries but the success matrix has {n} tasks; pass one name per "
            "row, in training order"
        )
    if len(set(names)) != len(names):
        raise ValueError(f"`{name}` must not contain duplicates; got {names}")
    return names


# --------------------------------------------------------------------------------------------------------
# FWT / NBT / AUC
# --------------------------------------------------------------------------------------------------------
def fwt_per_task(c: Any) -> np.ndarray:
    """Forward transfer of each task: ``FWT_i = c_{i,i}`` (paper B.4), shape ``(N,)``.

    It measures plasticity: how well each task is learnt right after training on it.
    """
    arr = _as_success_matrix(c)
    return np.diag(arr).copy()


def fwt(c: Any) -> float:
    """Average forward transfer, ``FWT = 1/N sum_i c_{i,i}`` (paper B.4)."""
    return float(np.mean(fwt_per_task(c)))


def nbt_per_task(c: Any) -> np.ndarray:
    """Negative backward transfer of each task but the last, shape ``(N - 1,)`` (paper B.4).

    ``NBT_i = 1/(N - i) sum_{j = i+1}^{N} (c_{i,i} - c_{i,j})`` for ``i < N`` (1-based), i.e. in 0-based
    code the mean of ``c[i, i] - c[i, j]`` over the later tasks ``j > i``. The last task has no later task
    to be forgotten by, so it has no NBT and is excluded (rather than counted as 0, which would dilute the
    average). Higher means more forgetting; negative values are positive backward transfer.
    """
    arr = _as_success_matrix(c)
    n = arr.shape[0]
    out = np.empty(max(n - 1, 0), dtype=np.float64)
    for i in range(n - 1):
        out[i] = np.mean(arr[i, i] - arr[i, i + 1 :])
    return out


def nbt(c: Any) -> float:
    """Average negative backward transfer over tasks ``i < N``: ``NBT = 1/(N-1) sum_{i<N} NBT_i`` (B.4).

    The paper's main forgetting metric (higher = worse). NaN for a single-task matrix, where nothing can be
    forgotten yet.
    """
    per_task = nbt_per_task(c)
    return float(np.mean(per_task)) if per_task.size else float("nan")


def auc_per_task(c: Any) -> np.ndarray:
    """Normalised area under each task's success curve from the moment it is trained, shape ``(N,)``.

    Implemented as LIBERO's definition (Liu et al. 2023), which the paper cites: the mean of
    ``c[i, i:]``, i.e. ``AUC_i = 1/(N - i + 1) sum_{j=i}^{N} c_{i,j}`` in 1-based terms, which ranges in
    ``[0, 1]`` and is defined for every task including the last (``AUC_N = c_{N,N}``).

    Discrepancy with the paper: Appendix B.4 writes ``AUC_i = 1/(N - i) sum_{j=i}^{N} c_{i,j}``. That sum
    has ``N - i + 1`` terms, so the paper's normaliser would exceed 1 for a perfect task and is undefined
    (division by zero) for ``i = N``; it contradicts the same paragraph's "ranging from 0 to 1". We follow
    LIBERO's normalisation by the number of terms and include the last task.
    """
    arr = _as_success_matrix(c)
    n = arr.shape[0]
    return np.array([np.mean(arr[i, i:]) for i in range(n)], dtype=np.float64)


def auc(c: Any) -> float:
    """Average AUC over all ``N`` tasks (LIBERO normalisation; see :func:`auc_per_task`)."""
    return float(np.mean(auc_per_task(c)))


# --------------------------------------------------------------------------------------------------------
# Task-task interactions (Delta_{i,j}) and the NBT on task conflict
# --------------------------------------------------------------------------------------------------------
def pairwise_delta(c: Any) -> np.ndarray:
    """Task-task interactions ``Delta_{i,j} = c_{i,j-1} - c_{i,j}`` for ``j > i`` (paper B.4), ``(N, N)``.

    ``Delta[i, j] > 0`` means training task ``j`` made task ``i`` worse. Entries with ``j <= i`` are NaN:
    there are ``N(N-1)/2`` interactions per sequence. Unlike ``NBT_i``, which uses ``c_{i,i}`` as the
    reference, each delta measures one step, so a later recovery shows as a negative delta instead of hiding
    an earlier conflict.
    """
    arr = _as_success_matrix(c)
    n = arr.shape[0]
    delta = np.full((n, n), np.nan, dtype=np.float64)
    for i in range(n):
        for j in range(i + 1, n):
            delta[i, j] = arr[i, j - 1] - arr[i, j]
    return delta


def delta_pairs(c: Any, task_names: Sequence[str]) -> list[tuple[str, str, float]]:
    """All interactions of a run as ``(old_task_name, new_task_name, Delta)``, ordered by ``(i, j)``.

    Named by task rather than position because the conflict analysis pools runs with different orders.
    """
    delta = pairwise_delta(c)
    names = _check_names(task_names, delta.shape[0])
    n = len(names)
    return [(names[i], names[j], float(delta[i, j])) for i in range(n) for j in range(i + 1, n)]


def top_conflict_pairs(
    reference_matrices: Sequence[tuple[Any, Sequence[str]]], n: int = 6
) -> list[tuple[str, str]]:
    """The ``n`` most conflicting ``(old_task, new_task)`` name pairs across base-ER runs (paper B.4).

    The paper computes ``Delta_{i,j}`` on base ER (RandER) runs over three task orders and keeps the top
    ``n = 6`` tuples. A pair ``(a, b)`` occurs in a run only if ``a`` is trained before ``b``; its score is
    the mean ``Delta`` over the runs where it occurs and was evaluated (NaN deltas are skipped). Ties are
    broken by name so the selection is deterministic.

    Args:
        reference_matrices: ``[(c, task_order), ...]``, one per reference run; ``task_order`` names the
            tasks of ``c``'s rows in training order.
        n: how many pairs to return (fewer if fewer pairs exist).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"`n` must be a positive int (the paper uses 6); got {n!r}")
    if len(reference_matrices) == 0:
        raise ValueError("`reference_matrices` is empty; pass [(success_matrix, task_order), ...] of ER runs")
    sums: dict[tuple[str, str], float] = {}
    counts: dict[tuple[str, str], int] = {}
    for k, item in enumerate(reference_matrices):
        if not isinstance(item, (tuple, list)) or len(item) != 2:
            raise ValueError(f"`reference_matrices[{k}]` must be a (success_matrix, task_order) pair")
        c, order = item
        for old, new, d in delta_pairs(c, order):
            if math.isnan(d):
                continue
            sums[(old, new)] = sums.get((old, new), 0.0) + d
            counts[(old, new)] = counts.get((old, new), 0) + 1
    means = {pair: sums[pair] / counts[pair] for pair in sums}
    ranked = sorted(means, key=lambda pair: (-means[pair], pair))
    if len(ranked) < n:
        logger.warning(
            "only %d evaluated task pairs exist; returning all of them instead of %d", len(ranked), n
        )
    return ranked[: int(n)]


def task_conflict_nbt(c: Any, task_order: Sequence[str], pairs: Sequence[tuple[str, str]]) -> float:
    """NBT on task conflict: the mean ``Delta`` over the given conflict pairs that occur in this run (B.4).

    ``pairs`` come from :func:`top_conflict_pairs` on base-ER runs and are matched by task *name*, since
    orders differ between runs; a pair whose old task is trained after its new task in this run does not
    occur and is skipped. Returns NaN (and logs a warning) when none of the pairs occurs.
    """
    delta = pairwise_delta(c)
    names = _check_names(task_order, delta.shape[0], "task_order")
    pos = {name: k for k, name in enumerate(names)}
    values: list[float] = []
    for k, pair in enumerate(pairs):
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ValueError(f"`pairs[{k}]` must be an (old_task_name, new_task_name) pair; got {pair!r}")
        old, new = str(pair[0]), str(pair[1])
        if old in pos and new in pos and pos[old] < pos[new]:
            values.append(float(delta[pos[old], pos[new]]))
    if not values:
        logger.warning("none of the %d conflict pairs occurs in task order %s", len(pairs), names)
        return float("nan")
    return float(np.mean(values))


# --------------------------------------------------------------------------------------------------------
# Memory Anchor Concentration (paper B.5)
# --------------------------------------------------------------------------------------------------------
# Purpose constant of the order of buffer items with equal sample counts: ``default_rng([seed, 0xC1])``.
_COUNT_TIES_RNG = 0xC1


def anchor_concentration(
    buffer_indices: Any,
    past_indices: Any,
    past_scores: Any,
    *,
    sample_counts: Any = None,
    top_anchor_share: float = 0.1,
    most_sampled_share: float = 0.4,
    higher_is_anchor: bool = False,
    tie_seed: int = 0,
    count_tie_seed: int | None = None,
) -> float:
    """Memory Anchor Concentration: share of the top anchors in the most-sampled part of a buffer (B.5).

    Definition used here: let ``A`` be the ``floor(top_anchor_share * P)`` past frames (at least one) with
    the best mining score among the ``P`` past frames, and ``S`` the ``ceil(most_sampled_share * M)``
    buffer items sampled most often during training. The metric is ``|S in A| / |S|``, counting each
    buffer item (duplicates included).

    Ties are broken by seeded draws, never by position: frames with equal scores are ranked as the miner
    ranks them (:func:`lerobot_anchors.anchors.miner.rank_scores` with ``tie_seed``; pass the
    ``MiningResult.seed``, and ``A`` is then the head of the very ranking AnchorER took its anchors
    from), and buffer items with equal sample counts in a random order seeded by ``count_tie_seed``
    (default ``tie_seed``). A stable sort would put the earliest past frames (the first task's, which
    also come first in a sorted buffer) into ``A`` and ``S`` whenever scores or counts tie, e.g. for the
    uniformly replayed buffer of MIR at a tiny budget. Both seeds derive from the run seed and the task,
    so the metric stays a pure function of (seed, task).

    Without ``sample_counts`` the whole buffer is used as ``S``. The paper notes that the 40 % cut only
    matters for MIR: the other methods sample their buffer uniformly, so in expectation the most-sampled
    40 % has the same composition as the whole buffer, and using the whole buffer removes sampling noise.
    With this definition a uniformly random buffer scores ``~top_anchor_share`` (the paper's 0.1 for
    RandER) and a buffer drawn after removing the top 10 % anchors scores exactly 0.

    Args:
        buffer_indices: ``(M,)`` global frame indices in the ER buffer (e.g. ``BufferManifest.indices``).
        past_indices: ``(P,)`` global indices of all past frames that were scored (unique).
        past_scores: ``(P,)`` mining scores aligned with ``past_indices`` (``MiningResult.scores``: lower =
            more anchor-like; NaN = not scored, never an anchor).
        sample_counts: optional ``(M,)`` number of times each buffer item was sampled during training.
        top_anchor_share: fraction of past frames that count as top anchors (paper: 0.1).
        most_sampled_share: fraction of the buffer kept as the most-sampled part (paper: 0.4).
        higher_is_anchor: set True if larger scores mean more anchor-like.
        tie_seed: seed of the order of equal scores (the mining's seed, ``MiningResult.seed``).
        count_tie_seed: seed of the order of equal sample counts (default ``tie_seed``); pass the same
            value for every mining of one buffer so that they all measure the same most-sampled part.
    """
    buf = np.asarray(buffer_indices)
    past = np.asarray(past_indices)
    scores = np.asarray(past_scores, dtype=np.float64)
    if buf.ndim != 1 or buf.size == 0 or not np.issubdtype(buf.dtype, np.integer):
        raise ValueError(
            f"`buffer_indices` must be a non-empty 1-D integer array; got {buf.dtype} {buf.shape}"
        )
    if past.ndim != 1 or past.size == 0 or not np.issubdtype(past.dtype, np.integer):
        raise ValueError(
            f"`past_indices` must be a non-empty 1-D integer array; got {past.dtype} {past.shape}"
        )
    if scores.shape != past.shape:
        raise ValueError(
            f"`past_scores` must align with `past_indices` (shape {past.shape}); got shape {scores.shape}"
        )
    if np.unique(past).size != past.size:
        raise ValueError("`past_indices` must be unique (one mining score per past frame)")
    for name, share in (("top_anchor_share", top_anchor_share), ("most_sampled_share", most_sampled_share)):
        if not 0.0 < float(share) <= 1.0:
            raise ValueError(f"`{name}` must be in (0, 1]; got {share!r}")

    # Top anchors by rank among scored frames; NaN scores sort last so they never count as anchors.
    if not np.isfinite(scores).any():
        raise ValueError("`past_scores` are all NaN; mine anchors for the past frames first")
    # floor (not round): a removal experiment that drops floor/round/ceil(10 %) of the best frames then
    # always drops all of A, so its buffer scores exactly 0 whatever rounding the sampler uses.
    anchor_set = top_anchor_set(
        past, -scores if higher_is_anchor else scores, top_anchor_share, tie_seed=tie_seed
    )

    # The most-sampled part of the buffer.
    if sample_counts is None:
        selected = buf
    else:
        counts = np.asarray(sample_counts, dtype=np.float64)
        if counts.shape != buf.shape:
            raise ValueError(
                f"`sample_counts` must align with `buffer_indices` (shape {buf.shape}); got {counts.shape}"
            )
        if not np.isfinite(counts).all() or (counts < 0).any():
            raise ValueError("`sample_counts` must be finite and non-negative")
        n_sel = max(1, math.ceil(most_sampled_share * buf.size))
        seed = tie_seed if count_tie_seed is None else count_tie_seed
        tie_order = np.random.default_rng([int(seed), _COUNT_TIES_RNG]).permutation(buf.size)
        selected = buf[tie_order[np.argsort(-counts[tie_order], kind="stable")][:n_sel]]

    missing = ~np.isin(selected, past)
    if missing.any():
        raise ValueError(
            f"{int(missing.sum())} buffer indices are not among `past_indices` (e.g. {selected[missing][:5]}); "
            "pass the global indices of all past frames that the buffer was drawn from"
        )
    return float(np.isin(selected, anchor_set).mean())


def top_anchor_set(past_indices: Any, scores: Any, share: float = 0.1, *, tie_seed: int = 0) -> np.ndarray:
    """The ``floor(share * P)`` (at least one) best-scored (lowest) past frames, as in
    :func:`anchor_concentration`: NaN never counts, equal scores are ranked as the miner ranks them
    (:func:`lerobot_anchors.anchors.miner.rank_scores` seeded by ``tie_seed``), not by position."""
    from lerobot_anchors.anchors.miner import rank_scores

    past = np.asarray(past_indices)
    scores = np.asarray(scores, dtype=np.float64)
    n_top = min(max(1, math.floor(share * past.size + 1e-9)), int(np.isfinite(scores).sum()))
    return past[rank_scores(np.where(np.isnan(scores), np.inf, scores), tie_seed)[:n_top]]


def top_anchor_overlap(
    past_indices: Any,
    scores_a: Any,
    scores_b: Any,
    *,
    top_anchor_share: float = 0.1,
    tie_seed_a: int = 0,
    tie_seed_b: int = 0,
) -> float:
    """Jaccard overlap of the top-``top_anchor_share`` anchor sets of two minings of the same past.

    Why: the concentration against an independent mining is only informative if the two minings agree
    on what an anchor is more than chance (a uniformly random pair of 10 % sets overlaps ~0.05); this
    number says how reproducible the anchor set is under a new reference subsample, held-out resample and
    probe noise. ``tie_seed_a`` / ``tie_seed_b``: the two minings' seeds (equal scores, see
    :func:`top_anchor_set`).
    """
    past = np.asarray(past_indices)
    a = np.asarray(scores_a, dtype=np.float64)
    b = np.asarray(scores_b, dtype=np.float64)
    if a.shape != past.shape or b.shape != past.shape:
        raise ValueError(f"both score arrays must align with `past_indices` {past.shape}; got {a.shape}, {b.shape}")
    sa = top_anchor_set(past, a, top_anchor_share, tie_seed=tie_seed_a)
    sb = top_anchor_set(past, b, top_anchor_share, tie_seed=tie_seed_b)
    union = np.union1d(sa, sb).size
    return float(np.intersect1d(sa, sb).size / union) if union else float("nan")


def concentrations(
    buffer_indices: Any,
    past_indices: Any,
    building_scores: Any | None,
    independent_scores: Any | None,
    *,
    sample_counts: Any = None,
    top_anchor_share: float = 0.1,
    most_sampled_share: float = 0.4,
    building_tie_seed: int = 0,
    independent_tie_seed: int = 0,
    count_tie_seed: int = 0,
) -> dict[str, float | None]:
    """A buffer's anchor concentration against the mining that built it and against an independent one.

    Why both: a buffer built from a mining's top anchors (AnchorER) scores at least its anchor share
    against that same mining *by construction*; against a second mining (another reference subsample,
    held-out resample and probe noise) it scores only as much as its anchors are reproducible. Keys:
    ``anchor_concentration`` (building mining, None without one), ``anchor_concentration_independent``
    (None without one), ``top_anchor_overlap`` (Jaccard of the two top anchor sets, None unless both).
    Ties: ``building_tie_seed`` / ``independent_tie_seed`` are the two minings' seeds (equal scores),
    ``count_tie_seed`` orders equal sample counts, the same for both so they measure the same part.
    """
    out: dict[str, float | None] = {
        "anchor_concentration": None,
        "anchor_concentration_independent": None,
        "top_anchor_overlap": None,
    }
    if len(np.asarray(buffer_indices)) == 0:
        return out
    kw = dict(
        sample_counts=sample_counts,
        top_anchor_share=top_anchor_share,
        most_sampled_share=most_sampled_share,
        count_tie_seed=count_tie_seed,
    )
    if building_scores is not None:
        out["anchor_concentration"] = anchor_concentration(
            buffer_indices, past_indices, building_scores, tie_seed=building_tie_seed, **kw
        )
    if independent_scores is not None:
        out["anchor_concentration_independent"] = anchor_concentration(
            buffer_indices, past_indices, independent_scores, tie_seed=independent_tie_seed, **kw
        )
    if building_scores is not None and independent_scores is not None:
        out["top_anchor_overlap"] = top_anchor_overlap(
            past_indices,
            building_scores,
            independent_scores,
            top_anchor_share=top_anchor_share,
            tie_seed_a=building_tie_seed,
            tie_seed_b=independent_tie_seed,
        )
    return out


# --------------------------------------------------------------------------------------------------------
# Aggregation over runs
# --------------------------------------------------------------------------------------------------------
def mean_sem(values: Any) -> tuple[float, float]:
    """Mean and standard error of the mean, ignoring NaN/None: the one SEM of the package.

    ``SEM = std(ddof=1) / sqrt(n)`` as used for the paper's error bars. A single value has no spread
    estimate, so its SEM is NaN (not 0, which would read as "no uncertainty"; results JSON writes it as
    ``null``); ``(nan, nan)`` when no finite value is given. :mod:`lerobot_anchors.eval.stats` builds its
    per-run and per-task SEMs on this function.
    """
    arr = np.asarray([np.nan if v is None else v for v in np.ravel(np.asarray(values, dtype=object))], float)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return float("nan"), float("nan")
    if arr.size == 1:
        return float(arr[0]), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size))


def summarize_runs(runs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float | int]]:
    """Aggregate scalar metrics of several runs (seeds / task orders) into ``{key: {mean, sem, n}}``.

    Keys are the union over runs; a run that lacks a key, or holds NaN/None for it, does not count towards
    its ``n``. Non-numeric values (lists, strings, e.g. per-task lists of :func:`all_metrics`) are skipped.
    """
    if isinstance(runs, Mapping):
        raise ValueError("`runs` must be a list of per-run metric dicts, not a single dict")
    collected: dict[str, list[float]] = {}
    for k, run in enumerate(runs):
        if not isinstance(run, Mapping):
            raise ValueError(f"`runs[{k}]` must be a dict of metric name -> float; got {type(run).__name__}")
        for key, value in run.items():
            if value is None:
                collected.setdefault(str(key), [])
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                continue
            collected.setdefault(str(key), []).append(float(value))
    out: dict[str, dict[str, float | int]] = {}
    for key, vals in collected.items():
        mean, sem = mean_sem(vals)
        out[key] = {"mean": mean, "sem": sem, "n": int(np.isfinite(np.asarray(vals, float)).sum())}
    return out


def heldout_loss_metrics(loss: Any, task_names: Sequence[str]) -> dict[str, Any]:
    """Forgetting measured by the held-out loss matrix, for runs without a simulator (a real robot).

    ``loss[i, j]`` is the behaviour-cloning loss on task ``i``'s held-out episodes after training task
    ``j``. The summary mirrors NBT with the sign of a loss: ``loss_nbt_per_task[i]`` is the mean over
    ``j > i`` of ``loss[i, j] - loss[i, i]`` (how much worse task ``i`` got after it was learnt; higher is
    more forgetting), ``loss_nbt`` their mean. Losses are not bounded by 1, so this does not reuse the
    success-matrix checks; the diagonal must be finite (every task scored right after its training).
    """
    arr = np.asarray(loss, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"loss must be a square (N, N) matrix, got shape {arr.shape}")
    names = _check_names(task_names, arr.shape[0], "task_names")
    n = arr.shape[0]
    diag = np.diag(arr)
    if not np.isfinite(diag).all():
        raise ValueError("loss: the diagonal (each task right after its own training) must be finite")
    finite = arr[np.isfinite(arr)]
    if (finite < 0).any():
        raise ValueError("loss: held-out losses must be >= 0")
    per_task = []
    for i in range(n - 1):
        later = arr[i, i + 1 :]
        later = later[np.isfinite(later)]
        per_task.append(float((later - arr[i, i]).mean()) if later.size else float("nan"))
    per = np.asarray(per_task, dtype=float)
    return {
        "task_names": names,
        "loss_nbt": _json_float(np.nanmean(per)) if per.size and np.isfinite(per).any() else None,
        "loss_nbt_per_task": [_json_float(v) for v in per],
        "diag_loss_per_task": [_json_float(v) for v in diag],
        "final_loss_per_task": [_json_float(v) for v in arr[:, -1]],
        "loss_matrix": [[_json_float(v) for v in row] for row in arr],
    }


def _json_float(x: float) -> float | None:
    """NaN/inf are not valid JSON: None (null), through the package's one JSON-safe conversion."""
    from lerobot_anchors.utils import to_jsonable

    return to_jsonable(float(x))


def all_metrics(
    c: Any, task_names: Sequence[str], conflict_pairs: Sequence[tuple[str, str]] | None = None
) -> dict[str, Any]:
    """Every B.4 metric of one run as a JSON-safe dict (NaN becomes ``None``).

    Keys: ``fwt``, ``nbt``, ``auc`` (floats), ``task_names``, ``fwt_per_task``, ``auc_per_task`` (``N``
    lists), ``nbt_per_task`` (``N - 1``: the last task has none), ``delta_pairs`` (``[{"old", "new",
    "delta"}]``), ``success_matrix`` (nested list), and ``task_conflict_nbt`` when ``conflict_pairs`` is
    given.
    """
    arr = _as_success_matrix(c)
    names = _check_names(task_names, arr.shape[0])
    out: dict[str, Any] = {
        "fwt": _json_float(fwt(arr)),
        "nbt": _json_float(nbt(arr)),
        "auc": _json_float(auc(arr)),
        "task_names": names,
        "fwt_per_task": [_json_float(v) for v in fwt_per_task(arr)],
        "nbt_per_task": [_json_float(v) for v in nbt_per_task(arr)],
        "auc_per_task": [_json_float(v) for v in auc_per_task(arr)],
        "delta_pairs": [
            {"old": old, "new": new, "delta": _json_float(d)} for old, new, d in delta_pairs(arr, names)
        ],
        "success_matrix": [[_json_float(v) for v in row] for row in arr],
    }
    if conflict_pairs is not None:
        out["task_conflict_nbt"] = _json_float(task_conflict_nbt(arr, names, conflict_pairs))
    return out
