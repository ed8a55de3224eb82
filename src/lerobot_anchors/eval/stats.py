"""Statistics for the studies: error bars, paired comparisons, success-rate intervals, rank correlation.

Pure functions (numpy + the standard library), no I/O. The studies (``benchmarks/study.py``) use them so
that every number on a results page comes with the interval that says whether it is evidence.

Why each piece exists
---------------------
* **Two SEMs.** The paper's error bars are *per-task* values pooled across all task permutations (for
  NBT on LIBERO: 10 tasks x 3 permutations = 30 points, Sec. B.3). With few runs that is the only SEM
  with enough points to mean anything, but its points are not independent (tasks of one run share a
  policy), so we also report the *per-run* SEM (one value per run). Both are given; neither replaces a
  paired comparison.
* **Paired comparisons, exact at small n.** Two conditions trained on the same task order and seed share
  everything but the replay buffer, so the difference of their metric run by run removes the order/seed
  variance, which is far larger than the effect of the buffer. :func:`paired_difference` takes both
  conditions' per-run values keyed by ``(order, seed)`` and, by default, runs the **exact sign-flip
  permutation test** (all ``2**n`` sign vectors up to ``n = 20``, a seeded Monte-Carlo sample beyond) with
  its interval by **test inversion** (:func:`permutation_mean_interval`). Why not the percentile
  bootstrap: at the studies' n (3-18 pairs) it is far too narrow (in a seeded null simulation it
  excludes 0 in ~24 % of cases at n = 3, ~13 % at n = 6, ~9 % at n = 12 against a nominal 5 %), while
  the sign-flip test holds its level for any symmetric null at every n (the test's own assumption: with
  no effect, the two conditions of a pair are exchangeable, so a paired difference is as likely to be
  +d as -d). Its price is honesty at tiny n: with ``n <= 5`` pairs no p-value can be below 5 %, and the
  interval is (-inf, inf). The bootstrap stays available (``method="bootstrap"``) for comparison only.
* **Wilson intervals.** One matrix entry is a success rate over ``n`` episodes; Wilson's interval is
  well-behaved at 0 and 1, where the normal approximation collapses to zero width.
* **Spearman with a bootstrap interval and a permutation p-value**, to validate a forgetting forecast
  against the forgetting measured at the same boundary (:func:`boundary_forgetting`), over **distinct**
  forecasts only (:func:`distinct_forecast_points`): runs that share the policy a forecast was made
  from share the forecast, and counting it once per run would inflate n.
* **Conflict pairs by cross-fitting.** Choosing the pairs on the runs that are then scored biases the
  comparison (a run's largest deltas are, in part, its own noise), and a separate set of reference runs
  costs a third more training. :func:`cross_fit_conflict_pairs` chooses the top-k pairs for the runs of
  each seed on the baseline condition's runs of the *other* seeds (leave-one-seed-out), so no run is
  ever scored with pairs chosen on itself.
* :func:`reading` turns an interval into the only two words a results page may use.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import numbers
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np

from lerobot_anchors.eval.metrics import mean_sem, top_conflict_pairs

logger = logging.getLogger(__name__)

__all__ = [
    "CROSS_FIT",
    "ConflictPairs",
    "Estimate",
    "ForecastRecord",
    "Interval",
    "PairedComparison",
    "RunRecord",
    "boundary_forgetting",
    "bootstrap_mean_interval",
    "conflict_fold",
    "cross_fit_conflict_pairs",
    "distinct_forecast_points",
    "paired_difference",
    "per_run_sem",
    "per_task_sem",
    "permutation_mean_interval",
    "reading",
    "signflip_p_value",
    "spearman",
    "spearman_interval",
    "spearman_permutation_p",
    "wilson_interval",
]

# All 2**n sign vectors up to n = 20 (~1 M, a few MB of bounds, well under a second): the studies' 18
# pairs are exact. Above, a seeded Monte-Carlo sample of them.
EXACT_PERMUTATION_MAX_N = 20


# --------------------------------------------------------------------------------------------------------
# containers
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    """A mean with its standard error, the number of points, and which SEM it is (for plot labels)."""

    mean: float
    sem: float
    n: int
    kind: str  # "per-task" or "per-run"

    def label(self) -> str:
        return f"{self.kind} SEM, n={self.n}"

    def as_dict(self) -> dict[str, Any]:
        return {"mean": _f(self.mean), "sem": _f(self.sem), "n": self.n, "kind": self.kind}


@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided interval at ``level``; bounds may be +/-inf (not resolvable)."""

    estimate: float
    low: float
    high: float
    level: float
    method: str
    n: int
    p_value: float | None = None  # the test at 0, where the method has one (the permutation test)

    def excludes_zero(self) -> bool:
        return bool(self.low > 0.0 or self.high < 0.0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "estimate": _f(self.estimate),
            "low": _f(self.low),
            "high": _f(self.high),
            "level": self.level,
            "method": self.method,
            "n": self.n,
            **({"p_value": _f(self.p_value)} if self.p_value is not None else {}),
        }


@dataclass(frozen=True)
class PairedComparison:
    """``a - b`` over the keys both conditions have; ``interval`` is on the mean paired difference."""

    interval: Interval
    keys: list
    differences: list[float]
    unpaired_a: list = field(default_factory=list)
    unpaired_b: list = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            **self.interval.as_dict(),
            "reading": reading(self.interval),
            "pairs": [list(k) if isinstance(k, tuple) else k for k in self.keys],
            "differences": [_f(d) for d in self.differences],
            "unpaired": len(self.unpaired_a) + len(self.unpaired_b),
        }


def _f(x: float) -> float | str | None:
    """JSON-safe float: NaN -> None, +/-inf -> "inf"/"-inf"."""
    x = float(x)
    if math.isnan(x):
        return None
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def _finite(values: Iterable[Any]) -> np.ndarray:
    arr = np.asarray([np.nan if v is None else float(v) for v in values], dtype=np.float64)
    return arr[np.isfinite(arr)]


def _check_level(level: float) -> float:
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"`level` must be in (0, 1), e.g. 0.95; got {level!r}")
    return float(level)


# --------------------------------------------------------------------------------------------------------
# SEMs
# --------------------------------------------------------------------------------------------------------
def _mean_sem(arr: np.ndarray, kind: str) -> Estimate:
    """:func:`~lerobot_anchors.eval.metrics.mean_sem` (NaN SEM for one point) as an :class:`Estimate`."""
    mean, sem = mean_sem(arr)
    return Estimate(mean, sem, int(arr.size), kind)


def per_task_sem(per_run_task_values: Sequence[Sequence[float | None]]) -> Estimate:
    """Mean and SEM of per-task values pooled over all runs (orders x seeds): the paper's error bars.

    ``per_run_task_values[r]`` holds one value per task of run ``r``, e.g. ``nbt_per_task(c)`` (``N - 1``
    values: the last task has no NBT) or ``fwt_per_task(c)`` (``N``). NaN/None (not evaluated) are
    dropped. SEM = ``std(ddof=1) / sqrt(n)`` over the ``n`` pooled values; NaN when ``n < 2`` (a single
    point has no spread, and 0 would read as certainty).

    The paper counts 10 x 3 = 30 NBT points for 10-task LIBERO suites, i.e. it seems to include the last
    task; we pool only the tasks that have an NBT, so ``n = (N - 1) x runs`` for NBT.
    """
    if isinstance(per_run_task_values, (str, bytes)) or not isinstance(per_run_task_values, Sequence):
        raise ValueError("`per_run_task_values` must be a list (one per run) of per-task value lists")
    pooled: list[Any] = []
    for k, row in enumerate(per_run_task_values):
        if np.ndim(row) != 1:
            raise ValueError(f"`per_run_task_values[{k}]` must be a 1-D list of per-task values; got {row!r}")
        pooled.extend(np.asarray(row, dtype=object).tolist())
    return _mean_sem(_finite(pooled), "per-task")


def per_run_sem(run_values: Sequence[float | None]) -> Estimate:
    """Mean and SEM of one scalar per run (e.g. each run's average NBT); NaN/None dropped, SEM NaN if n<2."""
    if np.ndim(run_values) != 1:
        raise ValueError("`run_values` must be a 1-D list with one value per run")
    return _mean_sem(_finite(np.asarray(run_values, dtype=object).tolist()), "per-run")


# --------------------------------------------------------------------------------------------------------
# intervals on a mean
# --------------------------------------------------------------------------------------------------------
def bootstrap_mean_interval(
    values: Sequence[float], *, level: float = 0.95, n_boot: int = 10_000, seed: int = 0
) -> Interval:
    """Seeded percentile-bootstrap interval on the mean of ``values`` (resampled with replacement).

    With very few values (< 3) the bootstrap distribution is degenerate, so the interval is (-inf, inf):
    nothing can be claimed from it.
    """
    level = _check_level(level)
    arr = _finite(values)
    n = int(arr.size)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), level, "bootstrap", 0)
    mean = float(arr.mean())
    if n < 3:
        return Interval(mean, -math.inf, math.inf, level, "bootstrap", n)
    rng = np.random.default_rng(seed)
    means = arr[rng.integers(0, n, size=(int(n_boot), n))].mean(axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return Interval(mean, float(lo), float(hi), level, "bootstrap", n)


@functools.lru_cache(maxsize=24)
def _exact_masks(n: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """All ``2**n`` sign vectors as 0/1 float masks (1 = +1) with their counts of +1, in chunks of 32 768
    rows (cached: the null simulations and a study's many comparisons ask for the same few n)."""
    total = 1 << n
    bits = np.arange(n, dtype=np.int64)
    chunk = 1 << 15
    out = []
    for start in range(0, total, chunk):
        m = ((np.arange(start, min(start + chunk, total), dtype=np.int64)[:, None] >> bits) & 1).astype(np.float64)
        k = m.sum(axis=1)
        m.flags.writeable = False
        k.flags.writeable = False
        out.append((m, k))
    return tuple(out)


def _sign_masks(
    n: int, n_perm: int, seed: int, exact_max_n: int
) -> tuple[Sequence[tuple[np.ndarray, np.ndarray]], int, bool]:
    """The sign vectors of the test as (0/1 mask, count of +1) chunks: all ``2**n`` when
    ``n <= exact_max_n``, else ``n_perm`` seeded draws whose first row is the observed assignment (all +1),
    so the Monte-Carlo p-value counts the observation itself and stays valid."""
    if n <= exact_max_n:
        return _exact_masks(n), 1 << n, True
    rng = np.random.default_rng(seed)
    masks = rng.integers(0, 2, size=(int(n_perm), n)).astype(np.float64)
    masks[0] = 1.0
    return [(masks, masks.sum(axis=1))], int(n_perm), False


def _flip_intervals(d: np.ndarray, masks: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """For every sign vector ``s``, the shifts ``delta`` at which ``|s . (d - delta)| >= |sum(d - delta)|``.

    With ``P``/``N`` the positions ``s`` keeps/flips and ``A = |P| (mean_P - delta)``,
    ``B = |N| (mean_N - delta)``, the condition ``|A - B| >= |A + B|`` is ``A * B <= 0``: ``delta`` lies
    between the two subset means. So each sign vector counts for the closed interval
    ``[min(mean_P, mean_N), max(mean_P, mean_N)]`` (the whole line for ``s = +-1``), every interval holds
    the sample mean, and the test's p-value at ``delta`` is the share of intervals that contain it: it
    falls monotonically on either side of the mean, so the non-rejected shifts form one interval whose
    ends are order statistics of these bounds (exact, no scan).
    """
    lows, highs = [], []
    total = float(d.sum())
    for m, k in masks:
        sum_p = m @ d
        with np.errstate(divide="ignore", invalid="ignore"):
            mean_p = sum_p / k
            mean_n = (total - sum_p) / (d.size - k)
        whole = (k == 0) | (k == d.size)
        lows.append(np.where(whole, -np.inf, np.minimum(mean_p, mean_n)))
        highs.append(np.where(whole, np.inf, np.maximum(mean_p, mean_n)))
    return np.concatenate(lows), np.concatenate(highs)


def _prepare_signflip(values, n_perm, seed, exact_max_n):
    """The finite values, each sign vector's closed-form interval of ``delta`` and the method's name: the
    set-up the p-value and the interval share (``exact_max_n`` None = :data:`EXACT_PERMUTATION_MAX_N`)."""
    exact_max_n = EXACT_PERMUTATION_MAX_N if exact_max_n is None else int(exact_max_n)
    arr = _finite(values)
    n = int(arr.size)
    masks, total, exact = _sign_masks(n, n_perm, seed, exact_max_n)
    lows, highs = _flip_intervals(arr, masks)
    method = "permutation (exact)" if exact else f"permutation ({total} seeded sign flips)"
    return arr, lows, highs, total, method


def signflip_p_value(
    values: Sequence[float],
    delta: float = 0.0,
    *,
    n_perm: int = 100_000,
    seed: int = 0,
    exact_max_n: int | None = None,
) -> float:
    """Two-sided sign-flip permutation p-value of ``mean(values) = delta`` (statistic ``|mean(d - delta)|``).

    Exact (all ``2**n`` sign vectors) for ``n <= exact_max_n`` (default :data:`EXACT_PERMUTATION_MAX_N`),
    else over ``n_perm`` seeded draws that include the observed assignment. NaN/None values are dropped;
    NaN when nothing is left. The smallest attainable value is ``2 / 2**n`` (exact): 0.25 at ``n = 3``.
    """
    arr, lows, highs, total, _ = _prepare_signflip(values, n_perm, seed, exact_max_n)
    if arr.size == 0:
        return float("nan")
    return _p_at(arr, lows, highs, total, float(delta))


def _tolerance(arr: np.ndarray) -> float:
    """Rounding slack of a subset mean: exact ties (a subset summing to ``delta``) must count as ties."""
    return 1e-12 * max(1.0, float(np.abs(arr).max()) if arr.size else 1.0)


def _p_at(arr: np.ndarray, lows: np.ndarray, highs: np.ndarray, total: int, delta: float) -> float:
    eps = _tolerance(arr)
    return float(np.count_nonzero((lows <= delta + eps) & (delta - eps <= highs)) / total)


def permutation_mean_interval(
    values: Sequence[float],
    *,
    level: float = 0.95,
    n_perm: int = 100_000,
    seed: int = 0,
    exact_max_n: int | None = None,
) -> Interval:
    """Sign-flip permutation interval on the mean of paired differences, by inverting the test.

    The interval is the set of shifts ``delta`` at which the two-sided sign-flip test of
    ``mean(d - delta) = 0`` is not rejected at ``1 - level`` (rejected: ``p <= 1 - level``). Exact for
    ``n <= exact_max_n`` (default :data:`EXACT_PERMUTATION_MAX_N` = 20, i.e. up to ~1 M sign vectors, which
    covers the studies' 18 pairs), else over ``n_perm`` seeded Monte-Carlo sign vectors. The bounds are
    computed in closed form (see :func:`_flip_intervals`): order statistics of subset means, so the interval
    excludes 0 exactly when the test at 0 rejects (``Interval.p_value`` is that test's p-value). With ``n``
    pairs the smallest attainable p-value is ``2 / 2**n``; when that is above ``1 - level`` (``n <= 5`` at
    95 %) no shift can be rejected and the interval is (-inf, inf), which is the honest answer.
    """
    level = _check_level(level)
    arr, lows, highs, total, method = _prepare_signflip(values, n_perm, seed, exact_max_n)
    n = int(arr.size)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), level, "permutation", 0)
    mean = float(arr.mean())
    p0 = _p_at(arr, lows, highs, total, 0.0)
    # not rejected at delta <=> (intervals holding delta) > alpha * total <=> >= k of them
    k = math.floor((1.0 - level) * total + 1e-9) + 1
    if k > total:
        return Interval(mean, -math.inf, math.inf, level, method, n, p_value=p0)
    low = float(np.partition(lows, k - 1)[k - 1])  # k-th smallest lower end
    high = float(-np.partition(-highs, k - 1)[k - 1])  # k-th largest upper end
    # a bound that is 0 up to rounding (a subset of the differences sums to 0) is 0: the interval then
    # touches 0, and agrees with the test at 0, which counts that tie as not rejected
    eps = _tolerance(arr)
    low, high = (0.0 if abs(low) <= eps else low), (0.0 if abs(high) <= eps else high)
    return Interval(mean, low, high, level, method, n, p_value=p0)


# --------------------------------------------------------------------------------------------------------
# paired comparison
# --------------------------------------------------------------------------------------------------------
def paired_difference(
    a: Mapping[Hashable, float | None],
    b: Mapping[Hashable, float | None],
    *,
    method: str = "permutation",
    level: float = 0.95,
    n_boot: int = 10_000,
    n_perm: int = 100_000,
    seed: int = 0,
) -> PairedComparison:
    """Interval on the mean of ``a[k] - b[k]`` over the keys (e.g. ``(order, seed)``) both conditions have.

    Keys present in only one condition, or whose value is NaN/None in either, are left out (and listed),
    never imputed: an unpaired run carries the order/seed variance the pairing is meant to remove.

    Args:
        a, b: per-run values of the two conditions, keyed by what makes two runs a pair.
        method: ``"permutation"`` (default: the exact sign-flip test and its interval by test inversion,
            :func:`permutation_mean_interval`; holds its level at every n) or ``"bootstrap"`` (seeded
            percentile bootstrap of the paired differences; too narrow at small n, kept for comparison).
        n_boot, n_perm: resamples of the bootstrap / Monte-Carlo sign flips (the latter only above
            :data:`EXACT_PERMUTATION_MAX_N` pairs).
    """
    if not isinstance(a, Mapping) or not isinstance(b, Mapping):
        raise ValueError("`a` and `b` must be dicts {pair key (e.g. (order, seed)): value}")
    if method not in ("bootstrap", "permutation"):
        raise ValueError(f"`method` must be 'permutation' or 'bootstrap'; got {method!r}")

    def ok(v: Any) -> bool:
        return v is not None and math.isfinite(float(v))

    keys = sorted((k for k in a if k in b and ok(a[k]) and ok(b[k])), key=repr)
    diffs = [float(a[k]) - float(b[k]) for k in keys]
    if method == "bootstrap":
        interval = bootstrap_mean_interval(diffs, level=level, n_boot=n_boot, seed=seed)
    else:
        interval = permutation_mean_interval(diffs, level=level, n_perm=n_perm, seed=seed)
    return PairedComparison(
        interval=interval,
        keys=keys,
        differences=diffs,
        unpaired_a=sorted((k for k in a if k not in keys), key=repr),
        unpaired_b=sorted((k for k in b if k not in keys), key=repr),
    )


def reading(interval: Interval | tuple[float, float]) -> str:
    """``"effect"`` only if the interval excludes zero; ``"no measurable difference"`` otherwise.

    An interval with a NaN bound (no pairs) is "no measurable difference" too: absence of data is not
    an effect.
    """
    lo, hi = (interval.low, interval.high) if isinstance(interval, Interval) else map(float, interval)
    if math.isnan(lo) or math.isnan(hi):
        return "no measurable difference"
    if lo > hi:
        raise ValueError(f"interval bounds are reversed: ({lo}, {hi})")
    return "effect" if (lo > 0.0 or hi < 0.0) else "no measurable difference"


# --------------------------------------------------------------------------------------------------------
# success rates
# --------------------------------------------------------------------------------------------------------
def wilson_interval(successes: int | float, n: int, *, level: float = 0.95) -> Interval:
    """Wilson score interval for a success rate of ``successes`` out of ``n`` episodes.

    ``successes`` is a count when it is an integer type (``int``, ``np.int64``) and a success *rate* in
    [0, 1] when it is a float (the trainer stores rates): ``1`` is one success, ``1.0`` is all ``n``.
    """
    level = _check_level(level)
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"`n` (evaluation episodes) must be a positive int; got {n!r}")
    n = int(n)
    if isinstance(successes, bool):
        raise ValueError("`successes` must be a count (int) or a rate (float), not a bool")
    if isinstance(successes, numbers.Integral):
        s = int(successes)
    else:
        rate = float(successes)
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"`successes`={successes!r} as a float is a rate and must be in [0, 1]")
        s = round(rate * n)
    if not 0 <= s <= n:
        raise ValueError(f"`successes`={successes!r} must be a count in [0, {n}] or a rate in [0, 1]")
    p = s / n
    z = NormalDist().inv_cdf(0.5 + level / 2.0)
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if s == 0 else max(0.0, centre - half)  # exact at the ends (no rounding residue)
    high = 1.0 if s == n else min(1.0, centre + half)
    return Interval(p, low, high, level, "wilson", n)


# --------------------------------------------------------------------------------------------------------
# rank correlation (forecast validation)
# --------------------------------------------------------------------------------------------------------
def _rank(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their average rank (vectorised: the bootstrap calls it thousands of times)."""
    order = np.argsort(x, kind="stable")
    sx = x[order]
    new_group = np.empty(x.size, dtype=bool)
    new_group[:1] = True
    new_group[1:] = sx[1:] != sx[:-1]
    starts = np.flatnonzero(new_group)
    ends = np.append(starts[1:], x.size) - 1
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = ((starts + ends) / 2.0 + 1.0)[np.cumsum(new_group) - 1]
    return ranks


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (Pearson on average ranks); NaN if < 3 pairs or a side is constant.

    Pairs with a NaN/None on either side are dropped.
    """
    xa = np.asarray([np.nan if v is None else v for v in x], dtype=np.float64)
    ya = np.asarray([np.nan if v is None else v for v in y], dtype=np.float64)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"`x` and `y` must be 1-D and the same length; got {xa.shape} and {ya.shape}")
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    if xa.size < 3:
        return float("nan")
    rx, ry = _rank(xa), _rank(ya)
    rx -= rx.mean()
    ry -= ry.mean()
    denom = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry / denom) if denom > 0 else float("nan")


def spearman_interval(
    x: Sequence[float], y: Sequence[float], *, level: float = 0.95, n_boot: int = 5_000, seed: int = 0
) -> Interval:
    """Spearman's rho with a seeded percentile-bootstrap interval (pairs resampled together).

    Resamples in which a side is constant have no rho and are skipped; if fewer than half of the
    resamples have one, the interval is (-inf, inf).
    """
    level = _check_level(level)
    xa = np.asarray([np.nan if v is None else v for v in x], dtype=np.float64)
    ya = np.asarray([np.nan if v is None else v for v in y], dtype=np.float64)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"`x` and `y` must be 1-D and the same length; got {xa.shape} and {ya.shape}")
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    rho = spearman(xa, ya)
    if n < 3 or math.isnan(rho):
        return Interval(rho, -math.inf, math.inf, level, "bootstrap", n)
    rng = np.random.default_rng(seed)
    rhos = []
    for idx in rng.integers(0, n, size=(int(n_boot), n)):
        r = spearman(xa[idx], ya[idx])
        if not math.isnan(r):
            rhos.append(r)
    if len(rhos) < n_boot / 2:
        return Interval(rho, -math.inf, math.inf, level, "bootstrap", n)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(rhos, [a, 1.0 - a])
    return Interval(rho, float(lo), float(hi), level, "bootstrap", n)


def boundary_forgetting(c: Any, n: int, *, reference: str = "previous") -> dict[int, float]:
    """Measured forgetting of every old task ``i < n`` caused by training task ``n`` (0-based positions).

    ``c[i, j]`` is task ``i``'s success after training task ``j``. With ``reference="previous"`` (default,
    the paper's task-task interaction ``Delta_{i,n}``, B.4) it is ``c[i, n-1] - c[i, n]``: what training
    task ``n`` alone did, which is what a forecast made at boundary ``n`` predicts. With
    ``reference="own"`` it is ``c[i, i] - c[i, n]`` (forgetting since task ``i`` was learnt). Positive =
    forgotten.
    """
    arr = np.asarray(c, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"`c` must be a square success matrix; got shape {arr.shape}")
    if not 1 <= n < arr.shape[0]:
        raise ValueError(f"`n` must be a boundary 1..{arr.shape[0] - 1} (the task just trained); got {n}")
    if reference not in ("previous", "own"):
        raise ValueError(f"`reference` must be 'previous' or 'own'; got {reference!r}")
    return {i: float(arr[i, n - 1 if reference == "previous" else i] - arr[i, n]) for i in range(n)}


# --------------------------------------------------------------------------------------------------------
# forecast validation: one point per distinct forecast
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ForecastRecord:
    """One boundary's forecast in one run, with the forgetting measured there.

    ``forecast`` and ``measured`` map an old task's position in ``tasks`` to the mining report's forecast
    and to ``Delta_{i,n} = c[i, n-1] - c[i, n]`` (:func:`boundary_forgetting`).
    """

    condition: str
    order: int
    seed: int
    boundary: int
    tasks: Sequence[str]
    forecast: Mapping[int, float]
    measured: Mapping[int, float]


def distinct_forecast_points(records: Iterable[ForecastRecord], *, decimals: int = 9) -> list[dict[str, Any]]:
    """One (forecast, measured) point per distinct forecast of an old task, not one per run.

    A forecast is made from the policy before the boundary, so every condition whose runs share that
    policy (at boundary 1: all conditions of one order and seed, which start from the same task 0) has
    the same forecast; counting it once per run would count one forecast ~6 times and inflate n. Records
    are grouped by ``(order, seed, boundary)`` and the forecast vector (rounded to ``decimals``); each
    group gives one point per old task, whose measured value is the mean of the group's measured deltas
    (the runs differ in their buffers, so in what they forgot, not in what was forecast). Each point
    says how many runs and which conditions it stands for.
    """
    groups: dict[tuple, list[ForecastRecord]] = {}
    for r in records:
        vector = tuple(sorted((int(i), round(float(v), decimals)) for i, v in r.forecast.items()))
        groups.setdefault((int(r.order), int(r.seed), int(r.boundary), vector), []).append(r)
    points = []
    for (order, seed, boundary, vector), rs in sorted(groups.items(), key=lambda kv: repr(kv[0])):
        for i, _ in vector:
            measured = [float(r.measured[i]) for r in rs if i in r.measured and math.isfinite(float(r.measured[i]))]
            if not measured:
                continue
            tasks = rs[0].tasks
            points.append(
                {
                    "order": order,
                    "seed": seed,
                    "boundary": boundary,
                    "task_index": i,
                    "label": f"{tasks[i]} <- {tasks[boundary]}" if boundary < len(tasks) else str(i),
                    "forecast": float(rs[0].forecast[i]),
                    "measured": float(np.mean(measured)),
                    "measured_per_run": measured,
                    "conditions": sorted({r.condition for r in rs}),
                }
            )
    return points


def spearman_permutation_p(
    x: Sequence[float], y: Sequence[float], *, n_perm: int = 10_000, seed: int = 0
) -> float:
    """Two-sided permutation p-value of Spearman's rho (``y`` shuffled against ``x``, seeded).

    ``(1 + #{|rho_perm| >= |rho|}) / (1 + n_perm)``: a valid p-value at any n, beside the bootstrap
    interval (which, like every percentile bootstrap, is too narrow at small n). NaN when rho is.
    """
    xa = np.asarray([np.nan if v is None else v for v in x], dtype=np.float64)
    ya = np.asarray([np.nan if v is None else v for v in y], dtype=np.float64)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"`x` and `y` must be 1-D and the same length; got {xa.shape} and {ya.shape}")
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    rho = spearman(xa, ya)
    if math.isnan(rho):
        return float("nan")
    rx, ry = _rank(xa), _rank(ya)
    rx -= rx.mean()
    ry -= ry.mean()
    denom = math.sqrt(float(rx @ rx) * float(ry @ ry))
    rng = np.random.default_rng(seed)
    perms = rng.permuted(np.broadcast_to(ry, (int(n_perm), ry.size)), axis=1)
    rhos = perms @ rx / denom
    return float((1 + np.count_nonzero(np.abs(rhos) >= abs(rho) - 1e-12)) / (1 + int(n_perm)))


# --------------------------------------------------------------------------------------------------------
# conflict pairs by cross-fitting
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunRecord:
    """One finished run, as the conflict-pair selection needs it.

    ``sampler`` is the strategy (``random`` = RandER), ``budget`` its buffer label (e.g. ``"0.01"``),
    ``order``/``seed`` what pairs it with other conditions, ``tasks`` the training order, ``c`` the
    success matrix.
    """

    condition: str
    sampler: str
    budget: str
    order: int
    seed: int
    tasks: Sequence[str]
    c: Any


CROSS_FIT = ("seed", "run")


def conflict_fold(order: int, seed: int, by: str = "seed") -> Hashable:
    """The fold a run at ``(order, seed)`` is scored in: its seed (``by="seed"``, leave-one-seed-out) or
    the run itself (``by="run"``, leave-one-run-out, for studies with a single seed)."""
    if by not in CROSS_FIT:
        raise ValueError(f"`by` must be one of {CROSS_FIT}; got {by!r}")
    return int(seed) if by == "seed" else (int(order), int(seed))


@dataclass(frozen=True)
class ConflictPairs:
    """The conflict pairs that score the runs of one fold, chosen on the selection runs of the others."""

    fold: Hashable
    pairs: list[tuple[str, str]]
    scores: list[float]
    n_requested: int
    n_available: int
    selection_runs: list[tuple[str, int, int]]  # (condition, order, seed): never a run of ``fold``

    @property
    def fewer_than_requested(self) -> bool:
        return self.n_available < self.n_requested

    def as_dict(self) -> dict[str, Any]:
        return {
            "fold": list(self.fold) if isinstance(self.fold, tuple) else self.fold,
            "pairs": [list(p) for p in self.pairs],
            "selection_mean_delta": [_f(s) for s in self.scores],
            "n_requested": self.n_requested,
            "n_available": self.n_available,
            "fewer_than_requested": self.fewer_than_requested,
            "selection_runs": [list(r) for r in self.selection_runs],
        }


def _mean_deltas(pairs: Sequence[tuple[str, str]], mats: Sequence[tuple[np.ndarray, list[str]]]) -> list[float]:
    scores = []
    for old, new in pairs:
        ds = []
        for c, tasks in mats:
            if old in tasks and new in tasks and tasks.index(old) < tasks.index(new):
                j = tasks.index(new)
                d = c[tasks.index(old), j - 1] - c[tasks.index(old), j]
                if math.isfinite(d):
                    ds.append(d)
        scores.append(float(np.mean(ds)) if ds else float("nan"))
    return scores


def cross_fit_conflict_pairs(
    selection_runs: Sequence[RunRecord],
    folds: Iterable[Hashable] | None = None,
    *,
    n: int = 2,
    by: str = "seed",
) -> dict[Hashable, ConflictPairs]:
    """The top-``n`` task-conflict pairs for each fold, each chosen on the selection runs of the OTHER folds.

    The paper chooses the most conflicting ``(old, new)`` pairs on base-ER (RandER) runs and scores
    task-conflict NBT on them. On a 3-task suite there are only 6 ordered pairs, so "top 6" is all of them
    (a reweighted NBT); the point is the few most conflicting, ``n`` = 1-2. Choosing them on the very runs
    they then score would favour those runs' noise, and separate reference runs cost training, so the
    choice is cross-fitted: with ``by="seed"`` (default) the pairs that score the runs of seed ``s`` are
    ranked (:func:`metrics.top_conflict_pairs`, mean ``Delta`` over the runs where a pair occurs) on the
    selection runs (the baseline condition's runs, all orders) of every seed but ``s``. ``by="run"``
    leaves out only the run at the same ``(order, seed)``, for single-seed studies (weaker: runs of one
    seed may share a cloned task 0).

    Args:
        selection_runs: finished runs of the baseline condition (RandER at the comparison's budget).
        folds: the folds to choose pairs for (``conflict_fold`` of every scored run); default: the
            selection runs' own folds. A fold no selection run belongs to uses all of them.
        n: pairs to keep per fold; fewer when fewer occur (flagged).
        by: ``"seed"`` or ``"run"`` (see :func:`conflict_fold`).

    Returns ``{fold: ConflictPairs}``; a fold with no other selection run gets no pairs (``pairs == []``),
    so its runs have no conflict NBT rather than one chosen on themselves.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"`n` (conflict pairs per fold) must be a positive int, e.g. 2; got {n!r}")
    fold_of = {id(r): conflict_fold(r.order, r.seed, by) for r in selection_runs}
    wanted = {fold_of[id(r)] for r in selection_runs} if folds is None else set(folds)
    out: dict[Hashable, ConflictPairs] = {}
    for fold in sorted(wanted, key=repr):
        train = [r for r in selection_runs if fold_of[id(r)] != fold]
        mats = [(np.asarray(r.c, dtype=np.float64), list(r.tasks)) for r in train if r.c is not None]
        pairs = [tuple(p) for p in top_conflict_pairs(mats, n=int(n))] if mats else []
        out[fold] = ConflictPairs(
            fold=fold,
            pairs=pairs,
            scores=_mean_deltas(pairs, mats),
            n_requested=int(n),
            n_available=len({p for _, tasks in mats for p in itertools.combinations(tasks, 2)}),
            selection_runs=[(r.condition, r.order, r.seed) for r in train],
        )
    return out
