"""Unit tests of lerobot_anchors.eval.stats on hand-worked inputs (pure numpy, well under a second)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from lerobot_anchors.eval.stats import (
    ForecastRecord,
    Interval,
    RunRecord,
    bootstrap_mean_interval,
    boundary_forgetting,
    conflict_fold,
    cross_fit_conflict_pairs,
    distinct_forecast_points,
    paired_difference,
    per_run_sem,
    per_task_sem,
    permutation_mean_interval,
    reading,
    signflip_p_value,
    spearman,
    spearman_interval,
    spearman_permutation_p,
    wilson_interval,
)

NAN = float("nan")


# ---------------------------------------------------------------------------------------------- SEMs
def test_per_task_sem_pools_tasks_of_all_runs():
    # 3 finite per-task values 0.1, 0.3, 0.5 over two runs: mean 0.3, sd 0.2, SEM 0.2 / sqrt(3)
    est = per_task_sem([[0.1, 0.3], [0.5, None]])
    assert est.n == 3 and est.kind == "per-task"
    assert est.mean == pytest.approx(0.3)
    assert est.sem == pytest.approx(0.2 / math.sqrt(3))
    assert est.label() == "per-task SEM, n=3"


def test_per_run_sem_and_the_difference_to_per_task():
    # run-level means of the same two runs: 0.2 and 0.5 -> mean 0.35, SEM = |0.5 - 0.2| / 2
    est = per_run_sem([np.mean([0.1, 0.3]), 0.5])
    assert est.n == 2 and est.kind == "per-run"
    assert est.mean == pytest.approx(0.35)
    assert est.sem == pytest.approx(0.15)
    single = per_run_sem([0.4, None, NAN])
    assert single.n == 1 and single.mean == 0.4 and math.isnan(single.sem)  # one point: no spread
    with pytest.raises(ValueError, match="per-task value lists"):
        per_task_sem("0.1")


def test_one_sem_convention_for_metrics_and_stats():
    """eval.metrics.mean_sem is the one SEM: stats' estimates equal it, NaN SEM for a single value."""
    from lerobot_anchors.eval.metrics import mean_sem

    for values in ([0.4], [0.1, 0.3, 0.5], [0.2, None, NAN, 0.9], [], [NAN]):
        mean, sem = mean_sem(values)
        est = per_run_sem(values)
        assert (est.mean, est.sem) == pytest.approx((mean, sem), nan_ok=True)
        pooled = per_task_sem([values])
        assert (pooled.mean, pooled.sem) == pytest.approx((mean, sem), nan_ok=True)
    assert math.isnan(mean_sem([0.4])[1]) and per_run_sem([0.4]).as_dict()["sem"] is None


# ---------------------------------------------------------------------------------------------- paired
def test_paired_difference_pairs_by_key_and_drops_unpaired():
    a = {(0, 0): 0.5, (1, 0): 0.4, (2, 0): 0.6, (3, 0): 0.9}
    b = {(0, 0): 0.3, (1, 0): 0.3, (2, 0): 0.3, (4, 0): 0.0}
    cmp = paired_difference(a, b, method="bootstrap", n_boot=2000, seed=3)
    assert cmp.keys == [(0, 0), (1, 0), (2, 0)]
    assert cmp.differences == pytest.approx([0.2, 0.1, 0.3])
    assert cmp.interval.estimate == pytest.approx(0.2)
    assert cmp.unpaired_a == [(3, 0)] and cmp.unpaired_b == [(4, 0)]
    # bootstrap means of {0.1, 0.2, 0.3} lie in [0.1, 0.3]; all positive -> an effect
    assert 0.1 <= cmp.interval.low < 0.2 < cmp.interval.high <= 0.3
    assert reading(cmp.interval) == "effect"
    # seeded: the same call gives the same interval
    again = paired_difference(a, b, method="bootstrap", n_boot=2000, seed=3)
    assert (again.interval.low, again.interval.high) == (cmp.interval.low, cmp.interval.high)
    # the default is the exact permutation test: 3 pairs can never reject (smallest p = 2/8), unbounded
    default = paired_difference(a, b)
    assert default.interval.method == "permutation (exact)" and default.interval.p_value == pytest.approx(0.25)
    assert default.interval.low == -math.inf and reading(default.interval) == "no measurable difference"


def test_pairing_removes_order_variance_that_an_unpaired_view_keeps():
    # orders differ hugely (0.1 .. 0.9) but a is always exactly 0.05 above b
    b = {(k, 0): v for k, v in enumerate([0.1, 0.5, 0.9, 0.3, 0.7, 0.2])}
    a = {k: v + 0.05 for k, v in b.items()}
    cmp = paired_difference(a, b, method="permutation")
    assert cmp.interval.low == pytest.approx(0.05, abs=1e-6)
    assert cmp.interval.high == pytest.approx(0.05, abs=1e-6)
    assert reading(cmp.interval) == "effect"
    # the per-run SEMs overlap completely: unpaired, this is invisible
    ea, eb = per_run_sem(list(a.values())), per_run_sem(list(b.values()))
    assert abs(ea.mean - eb.mean) < ea.sem + eb.sem


def _brute_p(d, delta):
    x = np.asarray(d) - delta
    obs = abs(x.mean())
    stats = [abs(np.mean(np.array(s) * x)) for s in itertools.product((1, -1), repeat=len(x))]
    return np.mean([s >= obs - 1e-12 for s in stats])


def test_permutation_interval_is_the_inverted_exact_sign_flip_test():
    d = [0.1, 0.2, -0.3, 0.4, 0.1, 0.25, 0.3]
    iv = permutation_mean_interval(d)
    assert iv.method == "permutation (exact)" and iv.n == 7
    assert iv.low < np.mean(d) < iv.high
    # inside the bounds the test does not reject, just outside it does (brute force over 2**7 flips)
    for bound, outward in ((iv.low, -1), (iv.high, 1)):
        assert _brute_p(d, bound) > 0.05
        assert _brute_p(d, bound + outward * 1e-4) <= 0.05


def test_permutation_interval_is_unbounded_when_n_is_too_small():
    # 5 pairs: the smallest attainable two-sided p is 2/32 = 0.0625 > 0.05
    iv = permutation_mean_interval([0.3, 0.4, 0.5, 0.35, 0.45])
    assert iv.low == -math.inf and iv.high == math.inf
    assert reading(iv) == "no measurable difference"
    # 6 pairs, all positive: 0 is rejected (p = 2/64)
    assert reading(permutation_mean_interval([0.3, 0.4, 0.5, 0.35, 0.45, 0.4])) == "effect"


def test_signflip_p_value_matches_brute_force_with_ties():
    rng = np.random.default_rng(5)
    for _ in range(40):
        d = np.round(rng.normal(size=int(rng.integers(2, 9))), 1)  # rounded: exact ties happen
        for delta in (0.0, 0.1, float(d.mean())):
            assert signflip_p_value(d, delta) == pytest.approx(_brute_p(d, delta), abs=1e-12)
    iv = permutation_mean_interval(d)
    assert iv.p_value == pytest.approx(_brute_p(d, 0.0), abs=1e-12)


@pytest.mark.parametrize("n", [3, 6, 12])
def test_permutation_interval_holds_its_level_in_a_null_simulation(n):
    """No effect (symmetric paired differences): the default interval excludes 0 in <= 5 % of cases (+ 3
    Monte-Carlo SE), at the studies' small n, where the percentile bootstrap excludes it far more often."""
    sims = 1000
    slack = 3 * math.sqrt(0.05 * 0.95 / sims)
    rng = np.random.default_rng(1000 + n)
    for draw in (lambda k: rng.normal(size=k), lambda k: rng.laplace(size=k) * 0.2):  # light / heavy tails
        rejected = 0
        for _ in range(sims):
            iv = permutation_mean_interval(draw(n))
            assert iv.excludes_zero() == (iv.p_value <= 0.05)  # the interval is the inverted test, exactly
            rejected += iv.excludes_zero()
        assert rejected / sims <= 0.05 + slack, (n, rejected / sims)
        if n == 3:
            assert rejected == 0  # smallest p is 2/2**3 = 0.25: nothing can be rejected, the honest answer
    if n == 3:  # the bootstrap's false positives, which made it the wrong default
        boot = np.mean([bootstrap_mean_interval(draw(3), n_boot=400, seed=k).excludes_zero() for k in range(400)])
        assert boot > 0.15
    cmp = paired_difference(dict(enumerate(rng.normal(size=n))), dict.fromkeys(range(n), 0.0))
    assert cmp.interval.method == "permutation (exact)" and cmp.interval.n == n


def test_permutation_interval_detects_a_real_effect():
    rng = np.random.default_rng(7)
    hits = [permutation_mean_interval(rng.normal(1.5, 1.0, size=12)).low > 0 for _ in range(300)]
    assert np.mean(hits) >= 0.9
    # and covers the true mean at (at least) its level
    cover = [(lambda iv: iv.low <= 0.3 <= iv.high)(permutation_mean_interval(rng.normal(0.3, 1.0, size=8)))
             for _ in range(800)]  # fmt: skip
    assert np.mean(cover) >= 0.95 - 3 * math.sqrt(0.05 * 0.95 / 800)


def test_permutation_beyond_the_exact_limit_is_a_seeded_monte_carlo():
    d = np.random.default_rng(3).normal(0.5, 1.0, size=14)
    exact = permutation_mean_interval(d)
    mc = permutation_mean_interval(d, exact_max_n=10, n_perm=50_000, seed=1)
    assert mc.method == "permutation (50000 seeded sign flips)" and exact.method == "permutation (exact)"
    assert mc.low == pytest.approx(exact.low, abs=0.05) and mc.high == pytest.approx(exact.high, abs=0.05)
    again = permutation_mean_interval(d, exact_max_n=10, n_perm=50_000, seed=1)
    assert (again.low, again.high, again.p_value) == (mc.low, mc.high, mc.p_value)


def test_bootstrap_needs_three_values():
    iv = bootstrap_mean_interval([0.2, 0.4])
    assert iv.estimate == pytest.approx(0.3) and iv.low == -math.inf and iv.high == math.inf
    assert math.isnan(bootstrap_mean_interval([]).estimate)


def test_paired_difference_rejects_bad_input():
    with pytest.raises(ValueError, match="dicts"):
        paired_difference([0.1], [0.2])
    with pytest.raises(ValueError, match="method"):
        paired_difference({1: 0.1}, {1: 0.2}, method="t")


# ---------------------------------------------------------------------------------------------- reading
@pytest.mark.parametrize(
    "lo,hi,expected",
    [
        (0.1, 0.3, "effect"),
        (-0.3, -0.1, "effect"),
        (-0.1, 0.2, "no measurable difference"),
        (0.0, 0.2, "no measurable difference"),  # touching zero is not excluding it
        (NAN, NAN, "no measurable difference"),
    ],
)
def test_reading(lo, hi, expected):
    assert reading((lo, hi)) == expected
    assert reading(Interval(0.0, lo, hi, 0.95, "x", 3)) == expected


# ---------------------------------------------------------------------------------------------- Wilson
def test_wilson_known_values():
    lo, hi = wilson_interval(0, 10).low, wilson_interval(0, 10).high
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)  # non-zero width at p = 0
    iv = wilson_interval(5, 10)
    assert (iv.low, iv.high) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    # a stored rate is converted to its count
    assert wilson_interval(0.5, 10).high == pytest.approx(iv.high)
    assert wilson_interval(1.0, 100).low == pytest.approx(0.9630, abs=1e-4)
    with pytest.raises(ValueError, match="episodes"):
        wilson_interval(1, 0)


# ---------------------------------------------------------------------------------------------- Spearman
def test_spearman_hand_worked():
    assert spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)  # 1 - 6*2 / (4*15)
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(4.5 / math.sqrt(4.5 * 5))  # ties averaged
    assert spearman([3, 2, 1, None], [1, 2, 3, 9]) == pytest.approx(-1.0)  # None pair dropped
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3]))


def test_spearman_interval():
    iv = spearman_interval([1, 2, 3, 4, 5, 6], [2, 4, 6, 8, 10, 12], n_boot=500)
    assert (
        iv.estimate == pytest.approx(1.0) and iv.low == pytest.approx(1.0) and iv.high == pytest.approx(1.0)
    )
    rng = np.random.default_rng(0)
    x = rng.normal(size=40)
    noisy = spearman_interval(x, x + rng.normal(scale=3.0, size=40), n_boot=500, seed=1)
    assert noisy.low < noisy.estimate < noisy.high


def test_boundary_forgetting():
    c = [[0.9, 0.7, 0.2], [NAN, 0.8, 0.5], [NAN, NAN, 1.0]]
    assert boundary_forgetting(c, 2) == pytest.approx({0: 0.5, 1: 0.3})
    assert boundary_forgetting(c, 2, reference="own") == pytest.approx({0: 0.7, 1: 0.3})
    assert boundary_forgetting(c, 1) == pytest.approx({0: 0.2})
    with pytest.raises(ValueError, match="boundary"):
        boundary_forgetting(c, 0)


# ---------------------------------------------------------------------------------------------- conflict pairs
def _matrix(order, deltas):
    """A success matrix for ``order`` where training task j drops task i by deltas[(i_name, j_name)]."""
    n = len(order)
    c = np.full((n, n), NAN)
    for i in range(n):
        c[i, i] = 1.0
        for j in range(i + 1, n):
            c[i, j] = c[i, j - 1] - deltas.get((order[i], order[j]), 0.0)
    return c


def _run(cond, sampler, budget, order_idx, seed, order, deltas):
    return RunRecord(cond, sampler, budget, order_idx, seed, list(order), _matrix(order, deltas))


def test_cross_fit_pairs_for_a_seed_never_come_from_that_seeds_runs():
    tasks = ["A", "B", "C"]
    orders = list(itertools.permutations(tasks))
    # each seed's RandER runs have their own "noise" conflict; the shared conflict is A <- B
    own = {1000: ("C", "B"), 1001: ("A", "C"), 1002: ("B", "A")}
    runs = [
        _run("random@0.01", "random", "0.01", k, seed, o, {("A", "B"): 0.1, own[seed]: 0.5})
        for seed in own
        for k, o in enumerate(orders)
    ]
    out = cross_fit_conflict_pairs(runs, n=2)
    assert set(out) == {1000, 1001, 1002}
    for seed, cp in out.items():
        assert cp.fold == seed and all(s != seed for _, _, s in cp.selection_runs)
        assert len(cp.selection_runs) == 12  # the other two seeds, all six orders
        assert own[seed] not in cp.pairs  # its own noise is never chosen for it ...
        others = {own[s] for s in own if s != seed}
        assert set(cp.pairs) == others  # ... the other seeds' strongest pairs are (0.5 / 2 > 0.1)
        assert cp.scores == pytest.approx([0.25, 0.25])
        assert cp.n_requested == 2 and cp.n_available == 6 and not cp.fewer_than_requested
    d = out[1000].as_dict()
    assert d["fold"] == 1000 and d["pairs"] and all(r[2] != 1000 for r in d["selection_runs"])
    # k = 1: the single most conflicting pair; a fold without any other seed gets none, not its own
    assert len(cross_fit_conflict_pairs(runs, n=1)[1001].pairs) == 1
    lone = cross_fit_conflict_pairs([r for r in runs if r.seed == 1000], n=2)
    assert lone[1000].pairs == [] and lone[1000].selection_runs == []


def test_cross_fit_by_run_and_folds_of_scored_runs():
    tasks = ["A", "B", "C"]
    orders = list(itertools.permutations(tasks))
    runs = [_run("random@0.01", "random", "0.01", k, 1000, o, {("A", "B"): 0.2 + 0.1 * k}) for k, o in enumerate(orders)]
    out = cross_fit_conflict_pairs(runs, n=1, by="run")
    assert set(out) == {(k, 1000) for k in range(6)}
    for (k, seed), cp in out.items():
        assert (k, seed) not in {(o, s) for _, o, s in cp.selection_runs} and len(cp.selection_runs) == 5
    assert conflict_fold(3, 1001) == 1001 and conflict_fold(3, 1001, by="run") == (3, 1001)
    # a scored seed the selection condition has no run of is scored on all of them
    extra = cross_fit_conflict_pairs(runs, folds=[1005], n=1)
    assert len(extra[1005].selection_runs) == 6
    with pytest.raises(ValueError, match="positive int"):
        cross_fit_conflict_pairs(runs, n=0)
    with pytest.raises(ValueError, match="`by`"):
        cross_fit_conflict_pairs(runs, by="order")


# ---------------------------------------------------------------------------------------------- forecast points
def test_distinct_forecast_points_count_a_shared_forecast_once():
    tasks = ["A", "B", "C"]
    recs = []
    for cond, d1, d2 in (("none", 0.5, 0.4), ("random@0.01", 0.3, 0.2), ("anchor20@0.01", 0.1, 0.0)):
        # boundary 1: every condition starts from the same task-0 policy -> the same forecast
        recs.append(ForecastRecord(cond, 0, 1000, 1, tasks, {0: 0.7}, {0: d1}))
        # boundary 2: the policies differ by condition -> distinct forecasts
        recs.append(ForecastRecord(cond, 0, 1000, 2, tasks, {0: d2 + 0.01, 1: 0.2}, {0: d2, 1: 0.1}))
    # another seed has its own policy: its boundary-1 forecast is another point even if equal in value
    recs.append(ForecastRecord("none", 0, 1001, 1, tasks, {0: 0.7}, {0: 0.6}))
    pts = distinct_forecast_points(recs)
    b1 = [p for p in pts if p["boundary"] == 1 and p["seed"] == 1000]
    assert len(b1) == 1 and b1[0]["measured"] == pytest.approx(0.3) and len(b1[0]["conditions"]) == 3
    assert b1[0]["measured_per_run"] == pytest.approx([0.5, 0.3, 0.1]) and b1[0]["label"] == "A <- B"
    assert len([p for p in pts if p["boundary"] == 2]) == 6  # 3 conditions x 2 old tasks
    assert len(pts) == 1 + 6 + 1  # not 3 + 6 + 1
    # identical forecast vectors at boundary 2 (e.g. two conditions whose buffers are equal) merge too
    twin = [ForecastRecord(c, 1, 1000, 2, tasks, {0: 0.3, 1: 0.2}, {0: 0.1, 1: 0.0}) for c in ("x", "y")]
    assert len(distinct_forecast_points(twin)) == 2


def test_spearman_permutation_p():
    assert spearman_permutation_p([1, 2, 3, 4, 5, 6, 7, 8], [1, 2, 3, 4, 5, 6, 7, 8], seed=0) < 0.001
    rng = np.random.default_rng(2)
    x = rng.normal(size=30)
    assert spearman_permutation_p(x, rng.normal(size=30), seed=0) > 0.05
    assert math.isnan(spearman_permutation_p([1, 1, 1], [1, 2, 3]))
