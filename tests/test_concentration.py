"""Anchor concentration against an independent mining: on a constructed case it differs from the
concentration against the mining that built the buffer (which is 1.0 by construction for a pure-anchor
buffer); in a real run it is recorded in buffer_stats.json next to the building one (integration: the tiny
AnchorER run shared through ``support.anchor_tiny_run``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import anchor_tiny_run

from lerobot_anchors.anchors import mine_anchors
from lerobot_anchors.eval.metrics import anchor_concentration, concentrations, top_anchor_overlap
from lerobot_anchors.samplers import Budget, PastData, build_manifest


def _boundary(seed: int = 0):
    """Two old tasks in latent clusters; new frames straddle both, with a disagreement near threshold."""
    rng = np.random.default_rng(seed)
    old = np.concatenate([rng.normal(size=(90, 6)) + c for c in (np.zeros(6), np.full(6, 4.0))]).astype(np.float32)
    new = np.concatenate([rng.normal(size=(40, 6)) * 1.2 + c for c in (np.zeros(6), np.full(6, 4.0))]).astype(
        np.float32
    )
    past = PastData(np.arange(180) + 1000, np.repeat(np.arange(18), 10), np.repeat([0, 1], 90))
    return old, new, past


def _mining(old, new, probe_seed: int, miner_seed: int):
    """One mining pass: the probe noise (disagreement draw) and the held-out resample depend on the seed."""
    rng = np.random.default_rng(probe_seed)
    signal = np.linspace(0.0, 1.0, len(new))  # every new frame is a little conflicting, some more
    disagreement = 0.1 + 0.05 * signal + rng.normal(0, 0.02, len(new))
    heldout = rng.normal(0.1, 0.01, 200)
    return mine_anchors(old, new, disagreement, heldout_disagreement=heldout, k=3, seed=miner_seed)


def test_independent_concentration_differs_from_the_building_one_on_a_constructed_case():
    old, new, past = _boundary()
    building = _mining(old, new, probe_seed=1, miner_seed=11)
    independent = _mining(old, new, probe_seed=2, miner_seed=12)
    assert not np.array_equal(building.disagreement_indices, independent.disagreement_indices)
    # A pure-anchor AnchorER buffer of the top 10 %: concentration 1.0 against its own mining by construction.
    anchor = build_manifest("anchor", past, Budget(18, "frames"), seed=0, task_index=2, mining=building, anchor_share=1.0)
    c = concentrations(anchor.indices, past.indices, building.scores, independent.scores)
    assert c["anchor_concentration"] == pytest.approx(1.0)
    assert c["anchor_concentration_independent"] < 1.0  # not true by construction any more
    assert c["anchor_concentration_independent"] != pytest.approx(c["anchor_concentration"])
    assert 0.0 < c["top_anchor_overlap"] < 1.0
    # ... and it is still informative: above what a random buffer of the same size scores against it.
    rand = build_manifest("random", past, Budget(18, "frames"), seed=0, task_index=2)
    assert c["anchor_concentration_independent"] > anchor_concentration(rand.indices, past.indices, independent.scores)


def test_concentrations_without_a_mining_and_with_replay_counts():
    past = np.arange(100)
    scores = np.arange(100, dtype=float)  # frames 0..9 are the top 10 %
    other = scores[::-1].copy()  # frames 90..99 are
    buf = np.array([0, 1, 2, 90, 91, 50])
    c = concentrations(buf, past, None, other)
    assert c["anchor_concentration"] is None and c["top_anchor_overlap"] is None
    assert c["anchor_concentration_independent"] == pytest.approx(2 / 6)
    counts = np.array([9, 9, 0, 5, 0, 0])  # the most-replayed 40 % (3 items): 0, 1, 90
    c = concentrations(buf, past, scores, other, sample_counts=counts)
    assert c["anchor_concentration"] == pytest.approx(2 / 3) and c["anchor_concentration_independent"] == pytest.approx(
        1 / 3
    )
    assert top_anchor_overlap(past, scores, other) == 0.0 and top_anchor_overlap(past, scores, scores) == 1.0
    assert concentrations(np.zeros(0, dtype=int), past, scores, other)["anchor_concentration_independent"] is None


@pytest.mark.integration
def test_a_run_records_both_concentrations_in_buffer_stats(tiny_dataset, session_cache):
    out = anchor_tiny_run(session_cache, tiny_dataset)
    (tdir,) = sorted((out / "continual" / "tasks").glob("01_*"))
    stats = json.loads((tdir / "buffer_stats.json").read_text())
    assert stats["anchor_concentration"] is not None and stats["anchor_concentration_independent"] is not None
    assert 0.0 <= stats["anchor_concentration_independent"] <= 1.0 and stats["top_anchor_overlap"] is not None
    ind = json.loads((tdir / "independent_mining.json").read_text())
    report = json.loads((tdir / "mining_report.json").read_text())
    assert ind["seed_streams"] == "[seed, 1, purpose, 1, ...]"  # not the building mining's streams
    assert len(ind["scores"]) == report["n_old"] and ind["forecast"]["method"] == report["forecast"]["method"]
    metrics = json.loads((out / "continual" / "metrics.json").read_text())
    assert metrics["anchor_concentration_independent"] == pytest.approx(stats["anchor_concentration_independent"])
