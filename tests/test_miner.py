"""Tests of the Memory Anchor miner (paper Algorithm 1) on synthetic latents with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from lerobot_anchors.anchors import EMPTY_DISAGREEMENT_FALLBACK, MiningResult, mine_anchors, miner
from lerobot_anchors.samplers import Budget, PastData, build_manifest

DIM = 8


def _blob(rng: np.random.Generator, center: np.ndarray, n: int, scale: float = 0.5) -> np.ndarray:
    return center + scale * rng.normal(size=(n, center.shape[0]))


def planted_conflict(seed: int) -> dict[str, np.ndarray]:
    """Old tasks A, B, C and a new task that overlaps task A in two places.

    * ``shared`` region (a shared sub-trajectory): old-A frames and new frames that *agree* (new
      disagreement ~ the held-out noise level).
    * ``conflict`` region: old-A frames (the planted anchors) and new frames that *disagree*.
    * a region only the new task visits (far from all old data, also high disagreement: step 1 must
      exclude it), plus old-only regions (rest of A, tasks B and C).
    """
    rng = np.random.default_rng(seed)
    e = np.eye(DIM)
    shared, conflict = 3.0 * e[3], -3.0 * e[3]
    old = np.concatenate(
        [
            _blob(rng, shared, 300),
            _blob(rng, conflict, 100),  # planted: positions 300..399
            _blob(rng, 3.0 * e[5], 200),
            _blob(rng, 20.0 * e[1], 400),
            _blob(rng, 20.0 * e[2], 400),
        ]
    ).astype(np.float32)
    new = np.concatenate(
        [_blob(rng, shared, 300), _blob(rng, conflict, 150), _blob(rng, -20.0 * e[6], 600)]
    ).astype(np.float32)
    # Where the tasks agree, the old policy is as accurate as on its own held-out data (slightly less
    # spread, so that only a handful of shared frames cross mu + 2 sigma by chance).
    disagreement = np.abs(
        np.concatenate([rng.normal(0.1, 0.03, 300), rng.normal(1.0, 0.1, 150), rng.normal(1.0, 0.1, 600)])
    )
    heldout = np.abs(rng.normal(0.1, 0.05, 200))
    return {
        "old": old,
        "new": new,
        "disagreement": disagreement,
        "heldout": heldout,
        "planted": np.arange(300, 400),
        "new_overlap": np.arange(450),
    }


def _recall(found: np.ndarray, planted: np.ndarray) -> float:
    return float(np.isin(found, planted).mean())


def test_planted_conflict_anchors_beat_random_and_ablation() -> None:
    full, ablation, rand = [], [], []
    for seed in range(3):
        d = planted_conflict(seed)
        m = len(d["planted"])
        res = mine_anchors(
            d["old"], d["new"], d["disagreement"], heldout_disagreement=d["heldout"], n_anchors=m, seed=seed
        )
        # Step 1 finds exactly the new frames that sit in the old data (shared + conflict regions).
        assert np.array_equal(res.overlap_indices, d["new_overlap"])
        # Step 2 keeps the conflict frames (and at most a few noisy shared ones).
        assert np.isin(np.arange(300, 450), res.disagreement_indices).all()
        assert len(res.disagreement_indices) < 150 + 20
        assert res.fallback is None
        full.append(_recall(res.anchor_indices, d["planted"]))

        abl = mine_anchors(d["old"], d["new"], None, skip_disagreement=True, n_anchors=m, seed=seed)
        assert np.array_equal(abl.disagreement_indices, abl.overlap_indices)
        ablation.append(_recall(abl.anchor_indices, d["planted"]))

        n_old = len(d["old"])
        past = PastData(np.arange(n_old), np.arange(n_old) // 50, np.zeros(n_old, dtype=int))
        for task_index in range(1, 6):
            man = build_manifest("random", past, Budget(m, "frames"), seed=seed, task_index=task_index)
            rand.append(_recall(man.indices, d["planted"]))
    chance = len(d["planted"]) / len(d["old"])
    print(f"planted recall: miner {full}, no-disagreement {ablation}, RandER mean {np.mean(rand):.3f}")
    assert min(full) >= 0.9
    assert np.mean(rand) < 3 * chance
    assert np.mean(ablation) < np.mean(full) - 0.3


def test_exact_features_and_scores_match_brute_force() -> None:
    rng = np.random.default_rng(1)
    old = rng.normal(size=(700, 5)) + 50.0  # far from the origin: exercises the centring
    new = rng.normal(size=(90, 5)) + 50.0
    dis = rng.random(90)
    res = mine_anchors(old, new, dis, top_share=0.3, k=7, batch_size=16)
    full = cdist(new, old)
    expected = np.quantile(full, [0.0, 0.01, 0.05, 0.10], axis=1).T
    np.testing.assert_allclose(res.quantile_features, expected, rtol=2e-4, atol=2e-4)
    assert res.exact_quantiles
    od = res.disagreement_indices
    assert len(od) == math.ceil(0.3 * len(res.overlap_indices))
    expected_scores = np.median(np.sort(cdist(old, new[od]), axis=1)[:, :7], axis=1)
    np.testing.assert_allclose(res.scores, expected_scores, rtol=2e-4, atol=2e-4)
    assert np.array_equal(res.anchor_indices, np.argsort(res.scores, kind="stable"))


def test_reference_subsample_quantiles_are_close_to_exact() -> None:
    rng = np.random.default_rng(2)
    centers = rng.normal(scale=4.0, size=(6, 16))
    old = (centers[rng.integers(0, 6, 30_000)] + rng.normal(size=(30_000, 16))).astype(np.float32)
    new = (centers[rng.integers(0, 6, 500)] + rng.normal(size=(500, 16))).astype(np.float32)
    exact = mine_anchors(old, new, None, skip_disagreement=True, reference_size=30_000, n_anchors=10)
    approx = mine_anchors(old, new, None, skip_disagreement=True, reference_size=20_000, n_anchors=10)
    assert exact.exact_quantiles and not approx.exact_quantiles
    # The nearest distance comes from the exact FAISS search, whatever the subsample.
    np.testing.assert_allclose(
        approx.quantile_features[:, 0], exact.quantile_features[:, 0], rtol=1e-4, atol=1e-4
    )
    rel = (
        np.abs(approx.quantile_features[:, 1:] - exact.quantile_features[:, 1:])
        / exact.quantile_features[:, 1:]
    )
    print(
        f"reference-subsample quantile features: mean relative error {rel.mean():.4%} (max {rel.max():.4%})"
    )
    assert rel.mean() < 0.05


def _two_region_case(new_dis: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Old frames near the origin; new frames 0..4 overlap them, new frames 5..9 are far away."""
    rng = np.random.default_rng(3)
    old = rng.normal(scale=0.3, size=(200, 4))
    new = np.concatenate([rng.normal(scale=0.3, size=(5, 4)), rng.normal(scale=0.3, size=(5, 4)) + 30.0])
    return old, new, np.asarray(new_dis + [9.0] * 5)


def test_heldout_threshold_is_mu_plus_two_sigma() -> None:
    old, new, dis = _two_region_case([0.0, 3.6, 3.7, 10.0, 1.0])
    res = mine_anchors(old, new, dis, heldout_disagreement=np.array([1.0, 2.0, 3.0]))
    assert np.array_equal(res.overlap_indices, np.arange(5))
    sigma = math.sqrt(2.0 / 3.0)
    assert res.thresholds["mu"] == pytest.approx(2.0)
    assert res.thresholds["sigma"] == pytest.approx(sigma)
    assert res.thresholds["threshold"] == pytest.approx(2.0 + 2 * sigma)  # 3.633
    # The far frames (disagreement 9) exceed the threshold but are not in the overlap set.
    assert res.disagreement_indices.tolist() == [2, 3]
    assert res.disagreement_rule == "heldout" and res.fallback is None


def test_top_share_and_empty_fallback_and_skip() -> None:
    old, new, dis = _two_region_case([0.5, 0.1, 0.9, 0.3, 0.7])
    top = mine_anchors(old, new, dis, top_share=0.25)
    assert top.disagreement_rule == "top_share"
    assert top.disagreement_indices.tolist() == [2, 4]  # ceil(0.25 * 5) = 2 highest
    assert top.thresholds["threshold"] == pytest.approx(0.7)

    empty = mine_anchors(old, new, dis, heldout_disagreement=np.array([5.0, 5.0]))
    assert empty.fallback == EMPTY_DISAGREEMENT_FALLBACK
    assert np.array_equal(empty.disagreement_indices, empty.overlap_indices)

    skip = mine_anchors(old, new, None, skip_disagreement=True)
    assert skip.skip_disagreement and skip.disagreement_rule == "skip"
    assert np.array_equal(skip.disagreement_indices, np.arange(5))
    assert len(skip.anchor_indices) == len(old)  # neither n_anchors nor anchor_share: all, ranked


def test_degenerate_single_distinct_new_point_is_all_overlap() -> None:
    old = np.random.default_rng(4).normal(size=(50, 3))
    new = np.ones((6, 3))
    res = mine_anchors(old, new, np.arange(6.0), top_share=0.5, anchor_share=0.1)
    assert np.array_equal(res.overlap_indices, np.arange(6))
    assert res.notes and "distinct" in res.notes[0]
    assert len(res.anchor_indices) == 5  # ceil(0.1 * 50)
    one = mine_anchors(old, new[:1], np.ones(1), top_share=0.1, n_anchors=3)
    assert one.overlap_indices.tolist() == [0] and one.k == 1


def test_seeded_and_serialisable() -> None:
    d = planted_conflict(0)
    kw = {"heldout_disagreement": d["heldout"], "n_anchors": 50, "reference_size": 1000, "seed": 7}
    a = mine_anchors(d["old"], d["new"], d["disagreement"], **kw)
    b = mine_anchors(d["old"], d["new"], d["disagreement"], **kw)
    assert np.array_equal(a.anchor_indices, b.anchor_indices) and np.array_equal(a.scores, b.scores)
    payload = json.loads(json.dumps(a.to_dict(), allow_nan=False))
    back = MiningResult.from_dict(payload)
    assert np.array_equal(back.anchor_indices, a.anchor_indices)
    np.testing.assert_array_equal(back.scores, a.scores)
    np.testing.assert_array_equal(back.quantile_features, a.quantile_features)
    assert back.summary() == a.summary()
    s = a.summary()
    assert s["n_old"] == len(d["old"]) and s["n_anchors"] == 50 and s["exact_quantiles"] is False
    json.dumps(s, allow_nan=False)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"new": np.zeros((5, 3))}, "latent dim"),
        ({"dis": np.zeros(4)}, "new_disagreement has 4 values"),
        ({"old": np.zeros((0, 4))}, "old_latents is empty"),
        ({"old": np.full((5, 4), np.nan)}, "old_latents contains NaN"),
        ({"new": np.zeros(4)}, "new_latents must be a 2-d"),
        ({"dis": None}, "new_disagreement is None"),
        ({"heldout_disagreement": np.array([np.inf])}, "heldout_disagreement contains"),
        ({"n_anchors": 3, "anchor_share": 0.1}, "not both"),
        ({"n_anchors": 11}, "n_anchors"),
        ({"top_share": 0.0}, "top_share"),
        ({"k": 0}, "k=0"),
    ],
)
def test_input_validation(kwargs: dict, match: str) -> None:
    args = {"old": np.zeros((10, 4)), "new": np.zeros((5, 4)), "dis": np.zeros(5)}
    for key in ("old", "new", "dis"):
        if key in kwargs:
            args[key] = kwargs.pop(key)
    with pytest.raises(ValueError, match=match):
        mine_anchors(args["old"], args["new"], args["dis"], **kwargs)


# ----------------------------------------------------------------------------------------------------
# the three steps and the two array backends


@pytest.mark.parametrize("device", [None, "cpu"])
def test_mine_anchors_is_its_three_steps(device) -> None:
    """``mine_anchors`` = step 1 (observation overlap), step 2 (action disagreement), step 3 (anchor
    retrieval), bit for bit, on the numpy backend and on the torch one."""
    d = planted_conflict(1)
    kw = {"reference_size": 1000, "seed": 5, "batch_size": 256, "device": device}
    res = mine_anchors(
        d["old"], d["new"], d["disagreement"], heldout_disagreement=d["heldout"], n_anchors=80, **kw
    )
    old = d["old"]
    xp = miner.select_backend(device, "auto", len(old), len(d["new"]), old.shape[1])
    assert xp.name == ("numpy" if device is None else "torch")
    center = old.mean(axis=0, dtype=np.float64).astype(np.float32)
    new = xp.queries(d["new"], center)
    options = miner.SearchOptions(seed=5)
    step1 = miner.observation_overlap(
        xp, old, center, new, res.quantiles, reference_size=1000, batch_size=256, options=options,
        clock=miner.StageClock(),
    )  # fmt: skip
    selected, rule, _, fallback = miner.action_disagreement(
        step1.indices, d["disagreement"], d["heldout"], top_share=0.1, skip=False
    )
    anchors, scores, rec = miner.anchor_retrieval(
        xp, old, center, new.take(selected), min(10, len(selected)), 80, batch_size=256, options=options
    )
    assert step1.features.tobytes() == res.quantile_features.tobytes() and not step1.exact
    assert np.array_equal(step1.indices, res.overlap_indices) and np.array_equal(
        selected, res.disagreement_indices
    )
    assert (rule, fallback) == (res.disagreement_rule, res.fallback)
    assert scores.tobytes() == res.scores.tobytes() and np.array_equal(anchors, res.anchor_indices)
    assert rec.stage == "step3_knn" and rec.macs == res.index[-1]["macs"]


def test_numpy_and_torch_backends_agree_on_each_kernel() -> None:
    """The kernels are written once; the backends' primitives (np.quantile vs a topk tail, FAISS vs the
    torch kNN) differ only by float32 round-off on the same seeded input."""
    import torch

    rng = np.random.default_rng(3)
    old = rng.normal(size=(500, 6)) + 10.0
    new = rng.normal(size=(70, 6)) + 10.0
    center = old.mean(axis=0, dtype=np.float64).astype(np.float32)
    ref = miner._prepare(old, center)
    npx, tox = miner.NumpyBackend(), miner.TorchBackend("cpu")
    dist = miner.l2_distances(npx, miner._prepare(new, center), ref, npx.sq_norms(ref))
    np.testing.assert_allclose(dist, cdist(new, old), rtol=1e-4, atol=1e-4)
    tdist = miner.l2_distances(
        tox,
        torch.from_numpy(miner._prepare(new, center)),
        torch.from_numpy(ref),
        tox.sq_norms(torch.from_numpy(ref)),
    )
    np.testing.assert_allclose(tdist.numpy(), dist, rtol=1e-5, atol=1e-5)
    qs = (0.0, 0.01, 0.05, 0.5)
    feats = {}
    for xp in (npx, tox):
        feats[xp.name] = miner.quantile_features(
            xp, xp.queries(new, center), xp.array(ref), qs, batch_size=16, progress=False
        )
    np.testing.assert_allclose(feats["torch"], feats["numpy"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        feats["numpy"], np.quantile(cdist(new, old), qs, axis=1).T, rtol=1e-4, atol=1e-4
    )
    targets = {xp.name: xp.queries(new, center).take(np.arange(0, 70, 3)) for xp in (npx, tox)}
    for k in (4, 5):
        scores = {
            xp.name: miner.median_knn_scores(
                xp, old, center, targets[xp.name], k, batch_size=64, options=miner.SearchOptions(index="flat")
            )[0]
            for xp in (npx, tox)
        }
        expected = np.median(np.sort(cdist(old, new[::3]), axis=1)[:, :k], axis=1)
        np.testing.assert_allclose(scores["numpy"], expected, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(scores["torch"], scores["numpy"], rtol=1e-5, atol=1e-5)


def test_action_disagreement_rules_on_their_own() -> None:
    overlap = np.array([1, 3, 4, 6], dtype=np.int64)
    dis = np.array([9.0, 0.5, 9.0, 0.5, 0.2, 9.0, 0.5])
    # top_share: ceil(0.5 * 4) = 2 highest; the three tied at 0.5 go to the lowest index.
    sel, rule, th, fb = miner.action_disagreement(overlap, dis, None, top_share=0.5, skip=False)
    assert sel.tolist() == [1, 3] and rule == "top_share" and th == {"top_share": 0.5, "threshold": 0.5}
    assert fb is None and sel.dtype == np.int64
    sel, rule, th, fb = miner.action_disagreement(
        overlap, dis, np.array([0.1, 0.3]), top_share=0.1, skip=False
    )
    assert sel.tolist() == [1, 3, 6] and rule == "heldout" and th["threshold"] == pytest.approx(0.4)
    sel, _, _, fb = miner.action_disagreement(overlap, dis, np.array([1.0, 1.0]), top_share=0.1, skip=False)
    assert fb == EMPTY_DISAGREEMENT_FALLBACK and np.array_equal(sel, overlap)
    sel, rule, th, fb = miner.action_disagreement(overlap, None, None, top_share=0.1, skip=True)
    assert np.array_equal(sel, overlap) and rule == "skip" and th == {} and fb is None
