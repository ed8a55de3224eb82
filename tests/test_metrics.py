"""Continual-learning metrics on hand-worked matrices (expected numbers derived by hand from paper B.4/B.5)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_anchors.eval.metrics import (
    all_metrics,
    anchor_concentration,
    auc,
    auc_per_task,
    delta_pairs,
    fwt,
    fwt_per_task,
    mean_sem,
    nbt,
    nbt_per_task,
    pairwise_delta,
    summarize_runs,
    task_conflict_nbt,
    top_conflict_pairs,
)

NAN = float("nan")

# Run 1, order A, B, C. Below-diagonal entries are zero-shot and must be ignored by every metric.
C1 = np.array(
    [
        [0.9, 0.7, 0.8],  # A: drops after B (+0.2), recovers after C (-0.1)
        [0.2, 1.0, 0.4],  # B: big drop after C (+0.6)
        [0.0, 0.1, 0.6],  # C
    ]
)
ORDER1 = ["A", "B", "C"]

# Run 2, order C, A, B.
C2 = np.array(
    [
        [0.8, 0.5, 0.5],  # C: drops after A (+0.3), flat after B (0.0)
        [NAN, 0.9, 0.9],  # A: flat after B (0.0)
        [NAN, NAN, 0.7],  # B
    ]
)
ORDER2 = ["C", "A", "B"]


def test_fwt_is_mean_diagonal() -> None:
    np.testing.assert_allclose(fwt_per_task(C1), [0.9, 1.0, 0.6])
    assert fwt(C1) == pytest.approx((0.9 + 1.0 + 0.6) / 3)


def test_nbt_excludes_last_task() -> None:
    # NBT_A = ((0.9-0.7) + (0.9-0.8)) / 2 = 0.15 ; NBT_B = (1.0-0.4)/1 = 0.6 ; C has none.
    per_task = nbt_per_task(C1)
    assert per_task.shape == (2,)
    np.testing.assert_allclose(per_task, [0.15, 0.6])
    assert nbt(C1) == pytest.approx(0.375)  # (0.15 + 0.6) / 2, not / 3
    assert math.isnan(nbt(np.array([[0.5]])))


def test_nbt_ignores_zero_shot_entries() -> None:
    noisy = C1.copy()
    noisy[np.tril_indices(3, -1)] = [NAN, 0.99, NAN]
    np.testing.assert_allclose(nbt_per_task(noisy), nbt_per_task(C1))
    assert auc(noisy) == pytest.approx(auc(C1))


def test_auc_uses_libero_normalisation_including_last_task() -> None:
    # AUC_A = (0.9+0.7+0.8)/3 = 0.8 ; AUC_B = (1.0+0.4)/2 = 0.7 ; AUC_C = 0.6/1 = 0.6
    np.testing.assert_allclose(auc_per_task(C1), [0.8, 0.7, 0.6])
    assert auc(C1) == pytest.approx(0.7)
    # A perfect run has AUC exactly 1 (the paper's 1/(N-i) normaliser would give > 1).
    assert auc(np.ones((4, 4))) == pytest.approx(1.0)


def test_nan_in_upper_triangle_propagates() -> None:
    c = C1.copy()
    c[0, 2] = NAN
    assert math.isnan(nbt_per_task(c)[0])
    assert nbt_per_task(c)[1] == pytest.approx(0.6)
    assert math.isnan(nbt(c))


def test_pairwise_delta_signs() -> None:
    delta = pairwise_delta(C1)
    assert delta[0, 1] == pytest.approx(0.2)  # drop -> positive: B made A worse
    assert delta[0, 2] == pytest.approx(-0.1)  # recovery -> negative
    assert delta[1, 2] == pytest.approx(0.6)
    assert np.isnan(delta[np.tril_indices(3)]).all()  # j <= i undefined
    pairs = delta_pairs(C1, ORDER1)
    assert [(o, n) for o, n, _ in pairs] == [("A", "B"), ("A", "C"), ("B", "C")]
    np.testing.assert_allclose([d for _, _, d in pairs], [0.2, -0.1, 0.6])


def test_top_conflict_pairs_by_name_across_orders() -> None:
    # Mean deltas: (B,C)=0.6 [run1]; (C,A)=0.3 [run2]; (A,B)=(0.2+0.0)/2=0.1 [both]; (C,B)=0.0; (A,C)=-0.1
    refs = [(C1, ORDER1), (C2, ORDER2)]
    assert top_conflict_pairs(refs, n=3) == [("B", "C"), ("C", "A"), ("A", "B")]
    assert top_conflict_pairs(refs, n=2) == [("B", "C"), ("C", "A")]
    assert len(top_conflict_pairs(refs, n=6)) == 5  # only 5 distinct pairs exist


def test_task_conflict_nbt_uses_only_pairs_in_this_order() -> None:
    pairs = [("B", "C"), ("C", "A"), ("A", "B")]
    # Run 1 contains (B,C)=0.6 and (A,B)=0.2; (C,A) does not occur (C after A).
    assert task_conflict_nbt(C1, ORDER1, pairs) == pytest.approx(0.4)
    # Run 2 contains (C,A)=0.3 and (A,B)=0.0.
    assert task_conflict_nbt(C2, ORDER2, pairs) == pytest.approx(0.15)
    assert math.isnan(task_conflict_nbt(C1, ORDER1, [("C", "A")]))


def _synthetic_past(n: int = 20_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(seed)
    past = rng.permutation(n).astype(np.int64) + 1_000  # global indices, arbitrary order
    scores = rng.random(n)  # lower = more anchor-like
    return past, scores, rng


def test_anchor_concentration_random_buffer_is_top_share() -> None:
    past, scores, rng = _synthetic_past()
    buffer = rng.choice(past, 2_000, replace=False)
    conc = anchor_concentration(buffer, past, scores)
    assert conc == pytest.approx(0.1, abs=0.025)
    # Uniform sampling counts: the most-sampled 40 % is still a random subset.
    counts = rng.poisson(50, size=buffer.size)
    assert anchor_concentration(buffer, past, scores, sample_counts=counts) == pytest.approx(0.1, abs=0.035)


def test_anchor_concentration_removed_top_anchors_is_zero() -> None:
    past, scores, rng = _synthetic_past()
    kept = past[np.argsort(scores)[int(0.1 * past.size) :]]  # remove the best 10 %
    buffer = rng.choice(kept, 1_000, replace=False)
    assert anchor_concentration(buffer, past, scores) == 0.0
    # Removing only 1 % leaves some anchors.
    kept1 = past[np.argsort(scores)[int(0.01 * past.size) :]]
    assert anchor_concentration(rng.choice(kept1, 1_000, replace=False), past, scores) > 0.05


def test_anchor_concentration_most_sampled_part_and_score_direction() -> None:
    past = np.arange(100, dtype=np.int64)
    scores = np.arange(100, dtype=np.float64)  # anchors (lowest 10 %) are indices 0..9
    buffer = np.array([0, 1, 2, 3, 50, 60, 70, 80, 90, 95])
    counts = np.array([9, 9, 9, 9, 1, 1, 1, 1, 1, 1])  # MIR-like: anchors sampled most
    assert anchor_concentration(buffer, past, scores) == pytest.approx(0.4)
    assert anchor_concentration(buffer, past, scores, sample_counts=counts) == pytest.approx(1.0)
    assert anchor_concentration(buffer, past, scores, sample_counts=counts[::-1]) == pytest.approx(0.0)
    # With higher_is_anchor the anchors become 90..99: buffer holds 90 and 95.
    assert anchor_concentration(buffer, past, scores, higher_is_anchor=True) == pytest.approx(0.2)
    # Unscored (NaN) frames never count as anchors.
    nan_scores = scores.copy()
    nan_scores[:4] = NAN
    assert anchor_concentration(buffer, past, nan_scores) == pytest.approx(0.0)


def test_anchor_concentration_validates_inputs() -> None:
    past = np.arange(10, dtype=np.int64)
    with pytest.raises(ValueError, match="not among `past_indices`"):
        anchor_concentration(np.array([3, 42]), past, np.zeros(10))
    with pytest.raises(ValueError, match="past_scores"):
        anchor_concentration(np.array([3]), past, np.zeros(9))
    with pytest.raises(ValueError, match="sample_counts"):
        anchor_concentration(np.array([3, 4]), past, np.zeros(10), sample_counts=[1])
    with pytest.raises(ValueError, match="top_anchor_share"):
        anchor_concentration(np.array([3]), past, np.zeros(10), top_anchor_share=0.0)


def test_mean_sem() -> None:
    # mean 2.5; std(ddof=1) = sqrt(5/3); sem = sqrt(5/3) / 2
    mean, sem = mean_sem([1.0, 2.0, 3.0, 4.0])
    assert mean == pytest.approx(2.5)
    assert sem == pytest.approx(math.sqrt(5 / 3) / 2)
    assert mean_sem([1.0, NAN, 3.0, None]) == pytest.approx((2.0, 1.0))  # std([1, 3]) / sqrt(2) = 1
    single = mean_sem([0.7])
    assert single[0] == 0.7 and math.isnan(single[1])  # one value: no spread estimate
    m, s = mean_sem([NAN])
    assert math.isnan(m) and math.isnan(s)


def test_summarize_runs() -> None:
    runs = [{"nbt": 0.1, "auc": 0.5, "names": ["A"]}, {"nbt": 0.3, "auc": None}, {"nbt": 0.2}]
    out = summarize_runs(runs)
    assert set(out) == {"nbt", "auc"}
    assert out["nbt"]["mean"] == pytest.approx(0.2)
    assert out["nbt"]["sem"] == pytest.approx(0.1 / math.sqrt(3))
    assert out["nbt"]["n"] == 3
    assert out["auc"]["mean"] == 0.5 and out["auc"]["n"] == 1 and math.isnan(out["auc"]["sem"])


def test_all_metrics_is_json_safe_and_consistent() -> None:
    out = all_metrics(C2, ORDER2, conflict_pairs=[("C", "A"), ("A", "B")])
    text = json.dumps(out, allow_nan=False)  # NaN zero-shot entries became null
    back = json.loads(text)
    assert back["nbt"] == pytest.approx(nbt(C2))
    assert back["fwt"] == pytest.approx((0.8 + 0.9 + 0.7) / 3)
    assert back["auc"] == pytest.approx(((0.8 + 0.5 + 0.5) / 3 + 0.9 + 0.7) / 3)
    assert len(back["nbt_per_task"]) == 2 and len(back["auc_per_task"]) == 3
    assert back["delta_pairs"][0] == {"old": "C", "new": "A", "delta": pytest.approx(0.3)}
    assert back["success_matrix"][1][0] is None
    assert back["task_conflict_nbt"] == pytest.approx(0.15)


def test_validation_errors() -> None:
    with pytest.raises(ValueError, match="square"):
        nbt(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="divide by 100"):
        fwt(np.full((2, 2), 80.0))
    with pytest.raises(ValueError, match="2 entries but the success matrix has 3"):
        delta_pairs(C1, ["A", "B"])
    with pytest.raises(ValueError, match="duplicates"):
        all_metrics(C1, ["A", "A", "B"])
    with pytest.raises(ValueError, match="empty"):
        top_conflict_pairs([])
    with pytest.raises(ValueError, match="positive int"):
        top_conflict_pairs([(C1, ORDER1)], n=0)


def test_heldout_loss_metrics_mirror_nbt_with_a_loss_sign():
    from lerobot_anchors.eval.metrics import heldout_loss_metrics

    nan = float("nan")
    loss = [[0.2, 0.5, 0.8], [nan, 0.1, 0.4], [nan, nan, 0.3]]
    m = heldout_loss_metrics(loss, ["a", "b", "c"])
    # task a: mean(0.5 - 0.2, 0.8 - 0.2) = 0.45; task b: 0.4 - 0.1 = 0.3
    assert m["loss_nbt_per_task"] == pytest.approx([0.45, 0.3])
    assert m["loss_nbt"] == pytest.approx(0.375)
    assert m["diag_loss_per_task"] == pytest.approx([0.2, 0.1, 0.3])
    assert m["final_loss_per_task"] == pytest.approx([0.8, 0.4, 0.3])
    assert m["loss_matrix"][1][0] is None
    with pytest.raises(ValueError, match="diagonal"):
        heldout_loss_metrics([[nan, 0.1], [nan, 0.2]], ["a", "b"])
    with pytest.raises(ValueError, match=">= 0"):
        heldout_loss_metrics([[0.1, -1.0], [nan, 0.2]], ["a", "b"])
    assert heldout_loss_metrics([[0.3]], ["a"])["loss_nbt"] is None
