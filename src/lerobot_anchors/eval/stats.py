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
* **Paired comparisons.** Two conditions trained on the same task order and seed share everything but
  the replay buffer, so the difference of their metric run by run removes the order/seed variance,
  which is far larger than the effect of the buffer. :func:`paired_difference` takes both conditions'
  per-run values keyed by ``(order, seed)`` and gives an interval on the mean paired difference:
  a seeded percentile bootstrap, or an exact sign-flip permutation interval (test inversion).
* **Wilson intervals.** One matrix entry is a success rate over ``n`` episodes; Wilson's interval is
  well-behaved at 0 and 1, where the normal approximation collapses to zero width.
* **Spearman with a bootstrap interval**, to validate a forgetting forecast against the forgetting
  measured at the same boundary (:func:`boundary_forgetting`).
* **Conflict pairs from reference runs only.** Choosing the pairs on the runs that are then scored
  biases the comparison in favour of whichever condition the pairs were chosen on (its largest
  deltas are, in part, its noise). :func:`select_conflict_pairs` refuses scored runs.
* :func:`reading` turns an interval into the only two words a results page may use.
"""

from __future__ import annotations

import itertools
import logging
import math
import numbers
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np

from lerobot_anchors.eval.metrics import top_conflict_pairs

logger = logging.getLogger(__name__)

__all__ = [
    "ConflictPairs",
    "Estimate",
    "Interval",
    "PairedComparison",
    "RunRecord",
    "boundary_forgetting",
    "bootstrap_mean_interval",
    "paired_difference",
    "per_run_sem",
    "per_task_sem",
    "permutation_mean_interval",
    "reading",
    "select_conflict_pairs",
    "spearman",
    "spearman_interval",
    "wilson_interval",
]

EXACT_PERMUTATION_MAX_N = 16  # 2**16 sign vectors; above, a seeded Monte-Carlo sample of them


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
    if arr.size == 0:
        return Estimate(float("nan"), float("nan"), 0, kind)
    sem = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else float("nan")
    return Estimate(float(arr.mean()), sem, int(arr.size), kind)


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


def _sign_matrix(n: int, n_perm: int, seed: int) -> tuple[np.ndarray, bool]:
    if n <= EXACT_PERMUTATION_MAX_N:
        return np.array(list(itertools.product((1.0, -1.0), repeat=n))), True
    rng = np.random.default_rng(seed)
    signs = rng.choice((1.0, -1.0), size=(int(n_perm), n))
    signs[0] = 1.0  # the observed assignment is always part of the reference set
    return signs, False


def _signflip_p(d: np.ndarray, signs: np.ndarray, delta: float) -> float:
    x = d - delta
    observed = abs(x.mean())
    stats = np.abs(signs @ x) / x.size
    return float(np.mean(stats >= observed - 1e-12))


def permutation_mean_interval(
    values: Sequence[float], *, level: float = 0.95, n_perm: int = 20_000, seed: int = 0
) -> Interval:
    """Sign-flip permutation interval on the mean of paired differences, by inverting the test.

    The interval is the set of shifts ``delta`` for which the two-sided sign-flip test of
    ``mean(d - delta) = 0`` is not rejected at ``1 - level`` (exact: all ``2**n`` sign vectors for
    ``n <= 16``, else a seeded Monte-Carlo sample). With ``n`` pairs the smallest attainable p-value is
    ``2 / 2**n``; when that is above ``1 - level`` (``n <= 5`` at 95 %) no shift can be rejected and the
    interval is (-inf, inf), which is the honest answer. The bounds are found by scanning outward from
    the mean and bisecting the first rejected shift (precision ~1e-9 of the data range).
    """
    level = _check_level(level)
    arr = _finite(values)
    n = int(arr.size)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), level, "permutation", 0)
    mean = float(arr.mean())
    signs, exact = _sign_matrix(n, n_perm, seed)
    method = "permutation (exact)" if exact else f"permutation ({len(signs)} sign flips)"
    alpha = 1.0 - level
    if 2.0 / len(signs) > alpha + 1e-12 or n < 2:
        return Interval(mean, -math.inf, math.inf, level, method, n)
    # scan scale: the data's range, or (all differences equal) the size of the mean
    span = max(float(arr.max() - arr.min()), abs(mean), 1e-9)

    def bound(direction: float) -> float:
        inside = mean
        step = span / 50.0
        outside = None
        for k in range(1, 10_000):
            cand = mean + direction * step * k
            if _signflip_p(arr, signs, cand) <= alpha:
                outside = cand
                break
            inside = cand
        if outside is None:
            return direction * math.inf
        for _ in range(60):
            mid = (inside + outside) / 2.0
            if _signflip_p(arr, signs, mid) <= alpha:
                outside = mid
            else:
                inside = mid
            if abs(outside - inside) < 1e-9 * span:
                break
        return float(inside)

    return Interval(mean, bound(-1.0), bound(1.0), level, method, n)


# --------------------------------------------------------------------------------------------------------
# paired comparison
# --------------------------------------------------------------------------------------------------------
def paired_difference(
    a: Mapping[Hashable, float | None],
    b: Mapping[Hashable, float | None],
    *,
    method: str = "bootstrap",
    level: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
) -> PairedComparison:
    """Interval on the mean of ``a[k] - b[k]`` over the keys (e.g. ``(order, seed)``) both conditions have.

    Keys present in only one condition, or whose value is NaN/None in either, are left out (and listed),
    never imputed: an unpaired run carries the order/seed variance the pairing is meant to remove.

    Args:
        a, b: per-run values of the two conditions, keyed by what makes two runs a pair.
        method: ``"bootstrap"`` (seeded percentile bootstrap of the paired differences) or
            ``"permutation"`` (exact sign-flip test inversion, see :func:`permutation_mean_interval`).
    """
    if not isinstance(a, Mapping) or not isinstance(b, Mapping):
        raise ValueError("`a` and `b` must be dicts {pair key (e.g. (order, seed)): value}")
    if method not in ("bootstrap", "permutation"):
        raise ValueError(f"`method` must be 'bootstrap' or 'permutation'; got {method!r}")

    def ok(v: Any) -> bool:
        return v is not None and math.isfinite(float(v))

    keys = sorted((k for k in a if k in b and ok(a[k]) and ok(b[k])), key=repr)
    diffs = [float(a[k]) - float(b[k]) for k in keys]
    if method == "bootstrap":
        interval = bootstrap_mean_interval(diffs, level=level, n_boot=n_boot, seed=seed)
    else:
        interval = permutation_mean_interval(diffs, level=level, seed=seed)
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
    """Ranks 1..n with ties given their average rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size, dtype=np.float64)
    sx = x[order]
    i = 0
    while i < x.size:
        j = i
        while j + 1 < x.size and sx[j + 1] == sx[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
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
# conflict pairs from reference runs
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


@dataclass(frozen=True)
class ConflictPairs:
    """The conflict pairs chosen for one budget, their reference mean Delta, and whether fewer than asked."""

    budget: str
    pairs: list[tuple[str, str]]
    scores: list[float]
    n_requested: int
    n_available: int
    reference_runs: list[tuple[str, int, int]]  # (condition, order, seed)

    @property
    def fewer_than_requested(self) -> bool:
        return self.n_available < self.n_requested

    def as_dict(self) -> dict[str, Any]:
        return {
            "budget": self.budget,
            "pairs": [list(p) for p in self.pairs],
            "reference_mean_delta": [_f(s) for s in self.scores],
            "n_requested": self.n_requested,
            "n_available": self.n_available,
            "fewer_than_requested": self.fewer_than_requested,
            "reference_runs": [list(r) for r in self.reference_runs],
        }


def select_conflict_pairs(
    reference_runs: Sequence[RunRecord],
    scored_runs: Sequence[RunRecord],
    *,
    n: int = 6,
    reference_sampler: str = "random",
) -> dict[str, ConflictPairs]:
    """The top-``n`` task-conflict pairs per budget, chosen on independent RandER reference runs only.

    Checks, before choosing anything, that every reference run is a ``reference_sampler`` (RandER) run
    and that no reference run shares a training seed with any scored run (the pairs would otherwise be
    chosen partly on the noise of the runs they then score). Pairs are ranked by their mean
    ``Delta_{i,j}`` over the reference runs of the same budget (:func:`metrics.top_conflict_pairs`);
    where fewer than ``n`` pairs exist (a 3-task suite has 3 per order, 6 over all orders), all are
    returned and ``fewer_than_requested`` says so.

    Returns ``{budget: ConflictPairs}`` for every budget that has reference runs.
    """
    if not reference_runs:
        raise ValueError("`reference_runs` is empty: train RandER reference runs with their own seeds first")
    bad = [r.condition for r in reference_runs if r.sampler != reference_sampler]
    if bad:
        raise ValueError(
            f"reference runs must be `{reference_sampler}` (RandER) runs; got {sorted(set(bad))}"
        )
    scored_seeds = {r.seed for r in scored_runs}
    shared = sorted({r.seed for r in reference_runs} & scored_seeds)
    if shared:
        raise ValueError(
            f"reference runs share training seeds {shared} with the scored runs; give the reference runs "
            "their own seeds so the conflict pairs are chosen independently of what they score"
        )
    by_budget: dict[str, list[RunRecord]] = {}
    for r in reference_runs:
        by_budget.setdefault(str(r.budget), []).append(r)
    out: dict[str, ConflictPairs] = {}
    for budget, runs in sorted(by_budget.items()):
        mats = [(np.asarray(r.c, dtype=np.float64), list(r.tasks)) for r in runs]
        pairs = top_conflict_pairs(mats, n=n)
        # the mean Delta of each chosen pair over the references (recomputed for the page)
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
        n_available = len({p for c, tasks in mats for p in itertools.combinations(tasks, 2)})
        out[budget] = ConflictPairs(
            budget=budget,
            pairs=[tuple(p) for p in pairs],
            scores=scores,
            n_requested=int(n),
            n_available=n_available,
            reference_runs=[(r.condition, r.order, r.seed) for r in runs],
        )
    return out
