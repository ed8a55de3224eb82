"""Tests of replay budgets, buffer manifests, the replay samplers and the mixed batch sampler (unit)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lerobot_anchors.anchors import MiningResult, mine_anchors
from lerobot_anchors.samplers import (
    Budget,
    BufferManifest,
    PastData,
    ReplayBatchSampler,
    build_manifest,
)

pytestmark = pytest.mark.unit

EPISODE_LENGTHS = {0: [30, 50, 40, 60, 20], 1: [45, 35, 55, 25], 2: [40, 40, 40]}


def make_past(n_tasks: int = 3, offset: int = 1000) -> tuple[PastData, np.ndarray]:
    """Past data of tasks 0..n_tasks-1 (variable episode lengths) and the next task's frames.

    Global indices start at ``offset`` and episode ids are global, as in a concatenated LeRobot dataset.
    """
    idx, eps, tasks = [], [], []
    g, ep = offset, 0
    for t in range(n_tasks):
        for length in EPISODE_LENGTHS[t]:
            idx += range(g, g + length)
            eps += [ep] * length
            tasks += [t] * length
            g += length
            ep += 1
    current = np.arange(g, g + 77)
    return PastData(np.asarray(idx), np.asarray(eps), np.asarray(tasks)), current


def fake_mining(n: int, seed: int = 0, skip: bool = False, n_anchors: int | None = None) -> MiningResult:
    """A MiningResult with known scores (random, distinct), as the miner would return for ``n`` frames."""
    scores = np.random.default_rng(seed).permutation(n).astype(np.float64) / n
    ranking = np.argsort(scores, kind="stable")
    return MiningResult(
        anchor_indices=ranking if n_anchors is None else ranking[:n_anchors],
        scores=scores,
        overlap_indices=np.arange(3),
        disagreement_indices=np.arange(3) if skip else np.arange(2),
        thresholds={},
        quantile_features=np.zeros((3, 4), dtype=np.float32),
        disagreement_rule="skip" if skip else "heldout",
    )


def _check_basic(man: BufferManifest, past: PastData, current: np.ndarray, size: int) -> None:
    assert len(man) == size
    assert len(np.unique(man.indices)) == size
    assert np.isin(man.indices, past.indices).all()
    assert not np.isin(man.indices, current).any()
    pos = np.searchsorted(past.indices, man.indices)
    assert np.array_equal(man.episode_ids, past.episode_ids[pos])
    assert np.array_equal(man.task_ids, past.task_ids[pos])


# ---- budgets ------------------------------------------------------------------------------------


def test_budget_units_resolve_to_frames() -> None:
    assert Budget(120, "frames").resolve_frames(1000, 20) == 120
    assert Budget(3, "episodes").resolve_frames(1000, 20) == 150  # 3 x mean length 50
    assert Budget(0.07, "fraction").resolve_frames(100, 4) == 7  # no float-noise round-up
    assert Budget(0.015, "fraction").resolve_frames(1000, 4) == 15
    assert Budget(0.0101, "fraction").resolve_frames(1000, 4) == 11  # ceil
    assert Budget(0, "frames").resolve_frames(1000, 20) == 0
    assert Budget(1.0, "fraction").resolve_frames(1000, 20) == 1000


def test_budget_larger_than_past_raises() -> None:
    with pytest.raises(ValueError, match=r"budget 1001 frames > 1000 past frames.*--continual.buffer.budget"):
        Budget(1001, "frames").resolve_frames(1000, 20)
    with pytest.raises(ValueError, match="past frames"):
        Budget(21, "episodes").resolve_frames(1000, 20)
    past, _ = make_past()
    with pytest.raises(ValueError, match="lower --continual.buffer.budget"):
        build_manifest("random", past, Budget(len(past) + 1, "frames"), seed=0, task_index=3)


@pytest.mark.parametrize(
    ("value", "unit", "match"),
    [(1, "bytes", "unit"), (-1, "frames", ">= 0"), (1.5, "fraction", r"\[0, 1\]"), (2.5, "frames", "whole")],
)
def test_budget_validation(value: float, unit: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Budget(value, unit)


# ---- samplers ----------------------------------------------------------------------------------


def test_build_manifest_refuses_options_of_other_strategies() -> None:
    past, _ = make_past()
    with pytest.raises(ValueError, match="has no option"):
        build_manifest("random", past, Budget(10, "frames"), seed=0, task_index=3, anchor_share=0.1)
    with pytest.raises(ValueError, match="anchor_share"):
        build_manifest("anchor", past, Budget(10, "frames"), seed=0, task_index=3, anchor_share=1.5)


def test_none_and_empty_past() -> None:
    past, _ = make_past()
    assert len(build_manifest("none", past, Budget(100, "frames"), seed=0, task_index=3)) == 0
    empty = PastData(np.zeros(0), np.zeros(0), np.zeros(0))
    assert len(build_manifest("random", empty, Budget(100, "frames"), seed=0, task_index=0)) == 0


def test_random_sampler_size_determinism_and_resampling() -> None:
    past, current = make_past()
    budget = Budget(0.2, "fraction")
    m = math.ceil(0.2 * len(past))
    a = build_manifest("random", past, budget, seed=3, task_index=3)
    _check_basic(a, past, current, m)
    assert set(a.reasons.tolist()) == {"random"} and np.isnan(a.scores).all()
    assert a.equals(build_manifest("random", past, budget, seed=3, task_index=3))
    assert not np.array_equal(a.indices, build_manifest("random", past, budget, seed=3, task_index=4).indices)
    assert not np.array_equal(a.indices, build_manifest("random", past, budget, seed=4, task_index=3).indices)
    # episodes budget = episodes x mean past episode length
    e = build_manifest("random", past, Budget(2, "episodes"), seed=3, task_index=3)
    assert len(e) == math.ceil(2 * len(past) / past.n_episodes)


def test_past_with_current_task_frames_is_rejected() -> None:
    past, _ = make_past()
    with pytest.raises(ValueError, match="no current-task frames"):
        build_manifest("random", past, Budget(10, "frames"), seed=0, task_index=2)


def test_anchor_sampler_composition() -> None:
    past, current = make_past()
    mining = fake_mining(len(past))
    man = build_manifest(
        "anchor", past, Budget(100, "frames"), seed=0, task_index=3, mining=mining, anchor_share=0.25
    )
    _check_basic(man, past, current, 100)
    n_a = math.ceil(0.25 * 100)
    assert man.reasons.tolist() == ["anchor"] * n_a + ["random"] * (100 - n_a)
    top = past.indices[mining.anchor_indices[:n_a]]
    assert np.array_equal(man.indices[:n_a], top)
    assert not np.isin(man.indices[n_a:], top).any()
    pos = np.searchsorted(past.indices, man.indices)
    np.testing.assert_array_equal(man.scores, mining.scores[pos])
    # A miner that returned only 5 anchors still yields the same buffer (ranking continues by score).
    short = fake_mining(len(past), n_anchors=5)
    again = build_manifest(
        "anchor", past, Budget(100, "frames"), seed=0, task_index=3, mining=short, anchor_share=0.25
    )
    assert again.equals(man)
    assert man.meta["counts"] == {"anchor": n_a, "random": 100 - n_a}


def test_anchor_sampler_with_real_miner_result() -> None:
    past, current = make_past()
    rng = np.random.default_rng(0)
    old = rng.normal(size=(len(past), 6)).astype(np.float32)
    new = np.concatenate([rng.normal(size=(60, 6)), rng.normal(size=(60, 6)) + 8.0]).astype(np.float32)
    mining = mine_anchors(old, new, rng.random(120), top_share=0.2)
    man = build_manifest("anchor", past, Budget(0.1, "fraction"), seed=1, task_index=3, mining=mining)
    _check_basic(man, past, current, math.ceil(0.1 * len(past)))
    n_a = math.ceil(0.2 * len(man))
    assert np.array_equal(man.indices[:n_a], past.indices[mining.anchor_indices[:n_a]])


def test_mining_samplers_validate_their_mining_result() -> None:
    past, _ = make_past()
    b = Budget(50, "frames")
    for sampler in ("anchor", "random_minus_anchors", "anchor_no_disagreement"):
        with pytest.raises(ValueError, match="needs a MiningResult"):
            build_manifest(sampler, past, b, seed=0, task_index=3)
    with pytest.raises(ValueError, match="mining.scores has 10 entries"):
        build_manifest("anchor", past, b, seed=0, task_index=3, mining=fake_mining(10))
    with pytest.raises(ValueError, match="skip_disagreement=True"):
        build_manifest("anchor_no_disagreement", past, b, seed=0, task_index=3, mining=fake_mining(len(past)))
    with pytest.raises(ValueError, match="anchor_no_disagreement"):
        build_manifest("anchor", past, b, seed=0, task_index=3, mining=fake_mining(len(past), skip=True))
    with pytest.raises(ValueError, match="not registered"):
        build_manifest("bogus", past, b, seed=0, task_index=3)
    with pytest.raises(ValueError, match="need the policy"):
        build_manifest("gss", past, b, seed=0, task_index=3)
    # MIR keeps a RandER buffer (it changes what each batch replays, not the buffer)
    mir = build_manifest("mir", past, b, seed=0, task_index=3)
    assert mir.indices.tolist() == build_manifest("random", past, b, seed=0, task_index=3).indices.tolist()


def test_anchor_no_disagreement_records_sampler() -> None:
    past, current = make_past()
    mining = fake_mining(len(past), seed=5, skip=True)
    man = build_manifest(
        "anchor_no_disagreement", past, Budget(40, "frames"), seed=0, task_index=3, mining=mining
    )
    _check_basic(man, past, current, 40)
    assert man.sampler == "anchor_no_disagreement"
    assert (man.reasons == "anchor").sum() == 8


def test_random_minus_anchors_removes_top_anchors() -> None:
    past, current = make_past()
    mining = fake_mining(len(past), seed=2)
    n_rm = math.ceil(0.1 * len(past))
    removed = past.indices[mining.anchor_indices[:n_rm]]
    for seed in range(5):
        man = build_manifest(
            "random_minus_anchors", past, Budget(0.5, "fraction"), seed=seed, task_index=3, mining=mining
        )
        _check_basic(man, past, current, math.ceil(0.5 * len(past)))
        assert not np.isin(man.indices, removed).any()
        assert np.array_equal(np.sort(man.removed_indices), np.sort(removed))
        assert set(man.reasons.tolist()) == {"random"}
    with pytest.raises(ValueError, match="left after removing the top"):
        build_manifest(
            "random_minus_anchors",
            past,
            Budget(len(past) - n_rm + 1, "frames"),
            seed=0,
            task_index=3,
            mining=mining,
        )


def _episodes(man: BufferManifest) -> set[tuple[int, int]]:
    return set(zip(man.task_ids.tolist(), man.episode_ids.tolist()))


def _assert_whole_episodes(man: BufferManifest, past: PastData) -> None:
    """FixedER's shape: per task, whole episodes plus at most one partial episode, and that partial one a
    single contiguous window of its episode's frames (FixedER counts its budget in frames: whole
    episodes while they fit, then one window of the next)."""
    for t in np.unique(man.task_ids).tolist():
        partial = 0
        for e in {e for tt, e in _episodes(man) if tt == t}:
            full = past.indices[(past.task_ids == t) & (past.episode_ids == e)]
            got = np.sort(man.indices[(man.task_ids == t) & (man.episode_ids == e)])
            assert 0 < len(got) <= len(full) and np.isin(got, full).all()
            if len(got) < len(full):
                partial += 1
                start = int(np.searchsorted(full, got[0]))
                assert np.array_equal(got, full[start : start + len(got)]), f"task {t} episode {e}: not contiguous"
        assert partial <= 1, f"task {t} has {partial} partial episodes"


def test_fixed_er_never_resamples_earlier_tasks() -> None:
    full_past, current = make_past(3)
    budget = Budget(0.3, "fraction")
    previous = None
    history = []
    for boundary in (1, 2, 3):
        past = PastData(
            *(
                a[full_past.task_ids < boundary]
                for a in (full_past.indices, full_past.episode_ids, full_past.task_ids)
            )
        )
        man = build_manifest("fixed", past, budget, seed=9, task_index=boundary, previous=previous)
        _assert_whole_episodes(man, full_past)
        assert set(man.reasons.tolist()) == {"episode"}
        assert not np.isin(man.indices, current).any()
        assert len(np.unique(man.indices)) == len(man)
        # only the task that just ended was added
        assert set(man.task_ids.tolist()) == set(range(boundary))
        if previous is not None:
            assert np.array_equal(man.indices[: len(previous)], previous.indices)  # earlier frames kept as is
            assert set(man.task_ids[len(previous) :].tolist()) == {boundary - 1}
        # equal frame budgets: exactly RandER's ceil(f * N_past) frames at every boundary, task j keeping
        # ceil(f * N_0..j) - ceil(f * N_0..j-1) of them (docs/architecture.md, "Fair comparisons")
        assert len(man) == len(build_manifest("random", past, budget, seed=9, task_index=boundary))
        cum = np.cumsum([int((full_past.task_ids == t).sum()) for t in range(boundary)])
        bounds = [0, *(math.ceil(round(0.3 * int(c), 9)) for c in cum)]
        for t in range(boundary):
            assert int((man.task_ids == t).sum()) == bounds[t + 1] - bounds[t]
        history.append(man)
        previous = man
    # Rebuilding from scratch (e.g. after losing the previous manifest) gives the same buffer.
    assert build_manifest("fixed", full_past, budget, seed=9, task_index=3).equals(history[-1])
    # A different seed draws different episodes.
    other = build_manifest("fixed", full_past, budget, seed=10, task_index=3)
    assert _episodes(other) != _episodes(history[-1])


def test_fixed_er_total_budgets_split_over_past_tasks() -> None:
    past, _ = make_past(3)
    with pytest.raises(ValueError, match="total_tasks"):
        build_manifest("fixed", past, Budget(5, "episodes"), seed=0, task_index=3)
    man = build_manifest("fixed", past, Budget(5, "episodes"), seed=0, task_index=3, total_tasks=4)
    per_task = [len({e for t, e in _episodes(man) if t == task}) for task in range(3)]
    assert per_task == [2, 2, 1]  # 5 episodes over 3 past tasks, remainder to the earliest
    frames = build_manifest("fixed", past, Budget(90, "frames"), seed=0, task_index=3, total_tasks=4)
    for t in range(3):
        got = int((frames.task_ids == t).sum())
        assert 30 <= got < 30 + max(EPISODE_LENGTHS[t])
    with pytest.raises(ValueError, match="budget 4 episodes for past task 2"):
        build_manifest("fixed", past, Budget(12, "episodes"), seed=0, task_index=3, total_tasks=4)
    first = build_manifest("fixed", past, Budget(0.2, "fraction"), seed=0, task_index=3)
    with pytest.raises(ValueError, match="seed 0"):
        build_manifest("fixed", past, Budget(0.2, "fraction"), seed=1, task_index=4, previous=first)
    keep = past.indices != first.indices[0]
    shrunk = PastData(past.indices[keep], past.episode_ids[keep], past.task_ids[keep])
    with pytest.raises(ValueError, match="not in the past data any more"):
        build_manifest("fixed", shrunk, Budget(0.2, "fraction"), seed=0, task_index=4, previous=first)
    prev = build_manifest("random", past, Budget(10, "frames"), seed=0, task_index=3)
    with pytest.raises(ValueError, match="extends a 'fixed'"):
        build_manifest(
            "fixed", past, Budget(10, "frames"), seed=0, task_index=3, previous=prev, total_tasks=4
        )


# ---- manifests ---------------------------------------------------------------------------------


def test_manifest_save_load_roundtrip(tmp_path: Path) -> None:
    past, _ = make_past()
    man = build_manifest(
        "random_minus_anchors",
        past,
        Budget(30, "frames"),
        seed=1,
        task_index=3,
        mining=fake_mining(len(past)),
    )
    path = man.save(tmp_path / "sub" / "buffer.json")
    assert sorted(p.name for p in path.parent.iterdir()) == ["buffer.json"]  # no temp file left behind
    back = BufferManifest.load(path)
    assert back.equals(man) and len(back) == 30
    json.loads(path.read_text())
    fixed = build_manifest("fixed", past, Budget(0.1, "fraction"), seed=1, task_index=3)
    fixed.save(path)  # overwrite atomically; NaN scores survive as null
    back = BufferManifest.load(path)
    assert back.equals(fixed) and np.isnan(back.scores).all()
    assert not back.equals(man)
    with pytest.raises(FileNotFoundError):
        BufferManifest.load(tmp_path / "missing.json")


# ---- batch sampler -----------------------------------------------------------------------------


def test_replay_batch_sampler_composition_and_epochs() -> None:
    current = np.arange(100, 150)
    replay = np.arange(10, 30)
    s = ReplayBatchSampler(current, replay, 10, 0.3, seed=0, task_index=2, num_batches=20)
    assert len(s) == 20 and s.n_replay == 3 and s.n_current == 7
    batches = list(s)
    for b in batches:
        assert len(b) == 10 and all(isinstance(i, int) for i in b)
        assert np.isin(b[:7], current).all() and np.isin(b[7:], replay).all()
    # without replacement within an epoch: the first 7 batches hold 49 distinct current frames
    first = np.concatenate([b[:7] for b in batches[:7]])
    assert len(np.unique(first)) == 49
    rep = np.concatenate([b[7:] for b in batches[:6]])  # 18 of the 20 replay frames
    assert len(np.unique(rep)) == 18
    # no replay set: whole batch from the current task
    only = ReplayBatchSampler(current, [], 8, 0.5, seed=0, task_index=2, num_batches=3)
    assert only.n_replay == 0 and all(np.isin(b, current).all() and len(b) == 8 for b in only)
    assert ReplayBatchSampler(current, replay, 5, 0.5, seed=0, task_index=0, num_batches=1).n_replay == 3


def test_replay_batch_sampler_determinism_and_resume() -> None:
    current, replay = np.arange(1000, 1123), np.arange(0, 37)
    kw = {"seed": 4, "task_index": 1, "num_batches": 60}
    full = list(ReplayBatchSampler(current, replay, 16, 0.5, **kw))
    assert full == list(ReplayBatchSampler(current, replay, 16, 0.5, **kw))
    resumed = ReplayBatchSampler(current, replay, 16, 0.5, start_batch=23, **kw)
    assert len(resumed) == 37 and list(resumed) == full[23:]
    other = list(ReplayBatchSampler(current, replay, 16, 0.5, seed=4, task_index=2, num_batches=60))
    assert other != full
    with pytest.raises(ValueError, match="start_batch"):
        ReplayBatchSampler(current, replay, 16, 0.5, seed=4, task_index=1, num_batches=5, start_batch=6)
    with pytest.raises(ValueError, match="replay_share"):
        ReplayBatchSampler(current, replay, 16, 1.5, seed=4, task_index=1, num_batches=5)
    with pytest.raises(ValueError, match="current_indices is empty"):
        ReplayBatchSampler([], replay, 16, 0.5, seed=4, task_index=1, num_batches=5)


def test_replay_batch_sampler_drives_a_torch_dataloader() -> None:
    torch = pytest.importorskip("torch")

    class Frames(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return 2000

        def __getitem__(self, i: int) -> int:
            return i

    sampler = ReplayBatchSampler(
        np.arange(500, 600), np.arange(0, 10), 8, 0.25, seed=0, task_index=1, num_batches=4
    )
    loader = torch.utils.data.DataLoader(Frames(), batch_sampler=sampler)
    got = [b.tolist() for b in loader]
    assert got == list(sampler)
