"""Unit tests of lerobot_anchors.eval.stats on hand-worked inputs (pure numpy, well under a second)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from lerobot_anchors.eval.stats import (
    Interval,
    RunRecord,
    bootstrap_mean_interval,
    boundary_forgetting,
    paired_difference,
    per_run_sem,
    per_task_sem,
    permutation_mean_interval,
    reading,
    select_conflict_pairs,
    spearman,
    spearman_interval,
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


# ---------------------------------------------------------------------------------------------- paired
def test_paired_difference_pairs_by_key_and_drops_unpaired():
    a = {(0, 0): 0.5, (1, 0): 0.4, (2, 0): 0.6, (3, 0): 0.9}
    b = {(0, 0): 0.3, (1, 0): 0.3, (2, 0): 0.3, (4, 0): 0.0}
    cmp = paired_difference(a, b, n_boot=2000, seed=3)
    assert cmp.keys == [(0, 0), (1, 0), (2, 0)]
    assert cmp.differences == pytest.approx([0.2, 0.1, 0.3])
    assert cmp.interval.estimate == pytest.approx(0.2)
    assert cmp.unpaired_a == [(3, 0)] and cmp.unpaired_b == [(4, 0)]
    # bootstrap means of {0.1, 0.2, 0.3} lie in [0.1, 0.3]; all positive -> an effect
    assert 0.1 <= cmp.interval.low < 0.2 < cmp.interval.high <= 0.3
    assert reading(cmp.interval) == "effect"
    # seeded: the same call gives the same interval
    again = paired_difference(a, b, n_boot=2000, seed=3)
    assert (again.interval.low, again.interval.high) == (cmp.interval.low, cmp.interval.high)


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


def test_conflict_pairs_come_only_from_reference_runs():
    tasks = ["A", "B", "C"]
    orders = list(itertools.permutations(tasks))
    ref_deltas = {("A", "B"): 0.4, ("C", "A"): 0.3, ("B", "C"): 0.2, ("B", "A"): 0.1}
    refs = [_run("random@0.01", "random", "0.01", k, 1100, o, ref_deltas) for k, o in enumerate(orders)]
    # the scored runs have a very different conflict structure: it must not leak into the selection
    scored_deltas = {("C", "B"): 0.9, ("A", "C"): 0.8}
    scored = [_run("random@0.01", "random", "0.01", k, 1000, o, scored_deltas) for k, o in enumerate(orders)]
    scored += [_run("anchor20@0.01", "anchor", "0.01", k, 1000, o, {}) for k, o in enumerate(orders)]
    out = select_conflict_pairs(refs, scored, n=3)
    cp = out["0.01"]
    assert cp.pairs == [("A", "B"), ("C", "A"), ("B", "C")]
    assert cp.scores == pytest.approx([0.4, 0.3, 0.2])
    assert not cp.fewer_than_requested and cp.n_available == 6
    assert all(seed == 1100 for _, _, seed in cp.reference_runs)
    # changing only the scored runs changes nothing
    scored2 = [
        _run("random@0.01", "random", "0.01", k, 1001, o, {("B", "A"): 1.0}) for k, o in enumerate(orders)
    ]
    assert select_conflict_pairs(refs, scored2, n=3)["0.01"].pairs == cp.pairs


def test_conflict_pairs_per_budget_and_fewer_than_six_flagged():
    tasks = ["A", "B", "C"]
    refs = [
        _run("random@50fr", "random", "50fr", 0, 1100, tasks, {("A", "C"): 0.5}),
        _run("random@0.01", "random", "0.01", 0, 1100, tasks, {("B", "C"): 0.5}),
    ]
    out = select_conflict_pairs(refs, [], n=6)
    assert set(out) == {"50fr", "0.01"}
    assert out["50fr"].pairs[0] == ("A", "C") and out["0.01"].pairs[0] == ("B", "C")
    # one order of 3 tasks has only 3 pairs: all returned, flagged
    assert len(out["0.01"].pairs) == 3 and out["0.01"].n_available == 3
    assert out["0.01"].fewer_than_requested and out["0.01"].as_dict()["fewer_than_requested"] is True


def test_conflict_pairs_refuse_scored_seeds_and_non_rander_references():
    tasks = ["A", "B", "C"]
    ref = _run("random@0.01", "random", "0.01", 0, 1000, tasks, {})
    scored = _run("anchor20@0.01", "anchor", "0.01", 0, 1000, tasks, {})
    with pytest.raises(ValueError, match="share training seeds"):
        select_conflict_pairs([ref], [scored])
    with pytest.raises(ValueError, match="RandER"):
        select_conflict_pairs([scored], [])
    with pytest.raises(ValueError, match="empty"):
        select_conflict_pairs([], [scored])
