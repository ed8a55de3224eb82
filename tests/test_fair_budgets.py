"""Fair comparisons between the replay strategies (issue 22).

* MIR replays as many frames per batch as RandER, and says when a tiny buffer leaves it nothing to select.
* FixedER never holds more frames than RandER for the same budget, exactly as many for a ``fraction``
  (whole episodes, then one window).
* Ties in the anchor ranking and in the concentration metric are broken by seeded draws, not by position.
* AnchorER's random fill and the removal study's draw come from RandER's own permutation (common
  random numbers).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_anchors.anchors import MiningResult, mine_anchors
from lerobot_anchors.anchors.miner import rank_scores
from lerobot_anchors.eval.metrics import anchor_concentration, concentrations, top_anchor_set
from lerobot_anchors.samplers import Budget, PastData, ReplayBatchSampler, build_manifest, make_strategy
from lerobot_anchors.samplers.strategies.base import PolicyTools, StepReplay
from lerobot_anchors.samplers.strategies.mir import MIR_CANDIDATES_CAPPED, MIR_NO_SELECTION, MIR_SELECTS
from lerobot_anchors.samplers.strategies.random import rander_order

pytestmark = pytest.mark.unit  # pure functions and in-process code


def make_past(task_lengths: list[int], episode_range: tuple[int, int], seed: int = 0) -> PastData:
    """Past frames of ``len(task_lengths)`` tasks, each of about that many frames in episodes of random
    length in ``episode_range`` (global indices and episode ids, as in a concatenated LeRobot dataset)."""
    rng = np.random.default_rng(seed)
    idx, eps, tasks = [], [], []
    g = ep = 0
    for t, total in enumerate(task_lengths):
        n = 0
        while n < total:
            length = int(rng.integers(episode_range[0], episode_range[1] + 1))
            idx += range(g, g + length)
            eps += [ep] * length
            tasks += [t] * length
            g, ep, n = g + length, ep + 1, n + length
    return PastData(np.asarray(idx), np.asarray(eps), np.asarray(tasks))


def past_at(full: PastData, boundary: int) -> PastData:
    keep = full.task_ids < boundary
    return PastData(full.indices[keep], full.episode_ids[keep], full.task_ids[keep])


def ranked_mining(n: int, seed: int = 0, skip: bool = False) -> MiningResult:
    """A MiningResult with distinct random scores and the miner's full ranking."""
    scores = np.random.default_rng(seed).permutation(n).astype(np.float64) / n
    return MiningResult(
        anchor_indices=rank_scores(scores, seed),
        scores=scores,
        overlap_indices=np.arange(3),
        disagreement_indices=np.arange(3) if skip else np.arange(2),
        thresholds={},
        quantile_features=np.zeros((3, 4), dtype=np.float32),
        disagreement_rule="skip" if skip else "heldout",
        seed=seed,
    )


# ---- 1. MIR replays RandER's share of every batch --------------------------------------------------


class _LinearAdapter:
    """A stand-in policy adapter: per-frame squared error of a 1-d linear model (enough for MIR's
    virtual update: the loss depends on the parameters, so 'after' differs from 'before')."""

    def __init__(self, module) -> None:
        self.module = module

    def loss_per_sample(self, batch, generators):
        return ((self.module(batch["x"]) - batch["y"]) ** 2).reshape(-1)


def _tools():
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    module = torch.nn.Linear(1, 1)

    def batch_fn(indices):
        i = torch.as_tensor(np.asarray(indices, dtype=np.float32)).reshape(-1, 1)
        return {"x": torch.remainder(i, 7.0) / 7.0, "y": torch.sin(i)}

    return PolicyTools(adapter=_LinearAdapter(module), module=module, batch_fn=batch_fn)


def _replayed_per_batch(strategy, current, buffer, batch_size, share, *, tools=None, n_batches=12):
    """Per batch: (current part, replay part) as the trainer's step loop builds them (train/steps.py)."""
    plan = strategy.replay_plan(batch_size, share, len(buffer))
    sampler = ReplayBatchSampler(
        current, buffer, plan.batch_size, plan.replay_share, seed=5, task_index=2, num_batches=n_batches
    )
    out = []
    for b, indices in enumerate(sampler):
        arr = np.asarray(indices, dtype=np.int64)
        cur, rep = arr[: plan.n_current], arr[plan.n_current :]
        if plan.selects:
            step = StepReplay(2, b, 5, cur, rep, plan.n_replay, 0.1, tools)
            rep = np.asarray(strategy.select_replay(step), dtype=np.int64)
        out.append((cur, rep))
    return plan, out


def test_mir_at_a_ten_frame_buffer_replays_exactly_what_rander_replays() -> None:
    current, buffer = np.arange(1000, 1300), np.arange(10)
    mir, rand = make_strategy("mir"), make_strategy("random")
    plan, mir_batches = _replayed_per_batch(mir, current, buffer, 64, 0.5)
    _, rand_batches = _replayed_per_batch(rand, current, buffer, 64, 0.5)
    assert [len(r) for _, r in mir_batches] == [len(r) for _, r in rand_batches] == [32] * 12
    assert [len(c) for c, _ in mir_batches] == [32] * 12
    # Nothing to select: MIR's batches are RandER's, and the plan says so.
    assert not plan.selects and plan.selection == MIR_NO_SELECTION and "selects nothing" in plan.note
    for (mc, mr), (rc, rr) in zip(mir_batches, rand_batches):
        assert np.array_equal(mc, rc) and np.array_equal(mr, rr)


@pytest.mark.parametrize("buffer_size", [8, 15, 32, 33, 50, 128, 400])
@pytest.mark.parametrize("batch_size,share", [(64, 0.5), (64, 0.25), (32, 0.5)])
def test_mir_replays_the_same_share_of_every_batch_as_rander(buffer_size, batch_size, share) -> None:
    tools = _tools()
    current, buffer = np.arange(5000, 5400), np.arange(buffer_size) * 3
    mir = make_strategy("mir")
    plan, mir_batches = _replayed_per_batch(mir, current, buffer, batch_size, share, tools=tools, n_batches=4)
    rplan, rand_batches = _replayed_per_batch(make_strategy("random"), current, buffer, batch_size, share)
    n_replay = math.floor(share * batch_size + 0.5)
    assert rplan.n_replay == plan.n_replay == n_replay
    for (mc, mr), (rc, rr) in zip(mir_batches, rand_batches):
        assert len(mr) == len(rr) == n_replay and len(mc) == len(rc) == batch_size - n_replay
        assert np.isin(mr, buffer).all()
    c = mir.options.candidates
    expected = (
        MIR_NO_SELECTION if buffer_size <= n_replay else MIR_CANDIDATES_CAPPED if buffer_size < c * n_replay else MIR_SELECTS
    )
    assert plan.selection == expected and plan.selects == (expected != MIR_NO_SELECTION)
    if plan.selects:  # candidates: more than the replay part, never more than the buffer
        assert n_replay < plan.batch_size - plan.n_current <= min(buffer_size, c * n_replay)


def test_the_manifest_records_the_replay_plan_when_the_batch_is_known() -> None:
    past = past_at(make_past([700, 700, 700], (12, 18)), 2)
    budget = Budget(0.01, "fraction")
    mir = build_manifest("mir", past, budget, seed=0, task_index=2, batch_size=64, replay_share=0.5)
    rand = build_manifest("random", past, budget, seed=0, task_index=2, batch_size=64, replay_share=0.5)
    assert len(mir) == len(rand) < 32
    assert mir.meta["replay_plan"]["selection"] == MIR_NO_SELECTION
    assert mir.meta["replay_plan"]["n_replay"] == rand.meta["replay_plan"]["n_replay"] == 32
    assert rand.meta["replay_plan"]["selection"] == "as_drawn"
    big = build_manifest("mir", past, Budget(0.2, "fraction"), seed=0, task_index=2, batch_size=64, replay_share=0.5)
    assert big.meta["replay_plan"]["selection"] == MIR_SELECTS and big.meta["replay_plan"]["selects"]
    assert "replay_plan" not in build_manifest("mir", past, budget, seed=0, task_index=2).meta


# ---- 2. FixedER holds RandER's frame count ------------------------------------------------------------

LAYOUTS = {
    "fetch-like (700-frame tasks, 12-18-frame episodes)": ([700, 700, 700, 700], (12, 18)),
    "unequal tasks": ([300, 900, 500], (10, 40)),
    "long episodes": ([400, 650, 520], (60, 110)),
}
BUDGETS = [Budget(0.01, "fraction"), Budget(0.05, "fraction"), Budget(0.3, "fraction"), Budget(50, "frames"),
           Budget(3, "episodes")]  # fmt: skip


def _windows(man, past: PastData, task: int) -> list[tuple[np.ndarray, int]]:
    """The buffer's frames of ``task`` per episode (global indices, ascending) with the episode's length."""
    sel = man.task_ids == task
    return [
        (np.sort(man.indices[sel & (man.episode_ids == e)]), int(((past.task_ids == task) & (past.episode_ids == e)).sum()))
        for e in np.unique(man.episode_ids[sel])
    ]


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("budget", BUDGETS, ids=lambda b: b.describe())
def test_fixed_er_never_holds_more_frames_than_rander(layout, budget) -> None:
    """``fraction``: exactly RandER's count at every boundary; ``frames``: at most, exactly at the last
    boundary (a kept per-task share); ``episodes``: at most. Whole episodes, then one contiguous window."""
    lengths, episode_range = LAYOUTS[layout]
    full = make_past(lengths, episode_range, seed=len(layout))
    n_tasks = len(lengths) + 1  # the run's last task is the current one at the last boundary
    previous = None
    for boundary in range(1, n_tasks):
        past = past_at(full, boundary)
        kw = dict(seed=4, task_index=boundary, total_tasks=n_tasks)
        fixed = build_manifest("fixed", past, budget, previous=previous, **kw)
        rand = build_manifest("random", past, budget, **kw)
        assert len(fixed) <= len(rand) == budget.resolve_frames(len(past), past.n_episodes)
        if budget.unit == "fraction" or (budget.unit == "frames" and boundary == n_tasks - 1):
            assert len(fixed) == len(rand)
        if budget.unit == "frames":
            assert len(fixed) == sum(int(budget.value) // (n_tasks - 1) + (t < int(budget.value) % (n_tasks - 1))
                                     for t in range(boundary))  # fmt: skip
        assert set(fixed.reasons.tolist()) <= {"episode"}
        for t in range(boundary):
            wins = _windows(fixed, past, t)
            assert sum(len(w) < length for w, length in wins) <= 1  # whole episodes, at most one partial
            for w, _ in wins:  # every episode's part is contiguous (correlated frames, not a scatter)
                assert np.array_equal(w, np.arange(w[0], w[0] + len(w)))
        if previous is not None:  # never resampled: the last boundary's buffer is kept, the new task added
            assert np.array_equal(fixed.indices[: len(previous)], previous.indices)
            assert set(fixed.task_ids[len(previous) :].tolist()) <= {boundary - 1}
        # a pure function of (seed, past, budget): rebuilding without the previous manifest is the same
        assert fixed.equals(build_manifest("fixed", past, budget, **kw))
        previous = fixed


def test_fixed_er_at_one_percent_no_longer_doubles_the_budget() -> None:
    """The issue's case: 1 % of ~700-frame tasks with ~15-frame episodes is 7-8 frames a task for RandER;
    one whole episode a task gave FixedER ~15 and ~30 frames at the first two boundaries."""
    full = make_past([700, 700, 700], (14, 16))
    sizes = []
    for boundary in (1, 2):
        past = past_at(full, boundary)
        fixed = build_manifest("fixed", past, Budget(0.01, "fraction"), seed=0, task_index=boundary)
        sizes.append(len(fixed))
        assert len(fixed) == len(build_manifest("random", past, Budget(0.01, "fraction"), seed=0, task_index=boundary))
        assert all(v["whole_episodes"] == 0 and v["partial_episodes"] == 1 for v in fixed.meta["per_task"].values())
    assert sizes == [math.ceil(0.01 * len(past_at(full, 1))), math.ceil(0.01 * len(past_at(full, 2)))]
    # A different seed draws other episodes and windows.
    past = past_at(full, 2)
    a = build_manifest("fixed", past, Budget(0.01, "fraction"), seed=0, task_index=2)
    b = build_manifest("fixed", past, Budget(0.01, "fraction"), seed=1, task_index=2)
    assert not np.array_equal(a.indices, b.indices)


def test_fixed_er_refuses_a_previous_buffer_it_did_not_build() -> None:
    full = make_past([300, 300, 300], (20, 30))
    past2 = past_at(full, 2)
    prev = build_manifest("fixed", past_at(full, 1), Budget(0.1, "fraction"), seed=0, task_index=1)
    ok = build_manifest("fixed", past2, Budget(0.1, "fraction"), seed=0, task_index=2, previous=prev)
    assert np.array_equal(ok.indices[: len(prev)], prev.indices)
    # A previous buffer whose task-0 frames are not a window of this rule's order (e.g. an older rule).
    other = build_manifest("fixed", past_at(full, 1), Budget(0.1, "fraction"), seed=0, task_index=1)
    other.indices = np.sort(past2.indices[past2.task_ids == 0][-len(other) :])
    with pytest.raises(ValueError, match="not the head"):
        build_manifest("fixed", past2, Budget(0.1, "fraction"), seed=0, task_index=2, previous=other)


# ---- 3. seeded tie-breaks ---------------------------------------------------------------------------


def test_rank_scores_breaks_ties_by_a_seeded_draw_not_by_position() -> None:
    scores = np.repeat([0.1, 0.5, 0.9], 40)  # three blocks of equal scores
    heads = {tuple(np.sort(rank_scores(scores, s)[:10]).tolist()) for s in range(8)}
    assert len(heads) > 1  # by position the head would be frames 0..9 for every seed
    for s in range(3):
        r = rank_scores(scores, s)
        assert np.array_equal(r, rank_scores(scores, s))  # same seed, same ranking
        assert np.all(np.diff(scores[r]) >= 0)  # still sorted by score
    with_nan = np.array([np.nan, 0.2, 0.2, np.nan, 0.1])
    assert rank_scores(with_nan, 0)[0] == 4 and set(rank_scores(with_nan, 0)[-2:].tolist()) == {0, 3}


def test_the_miner_ranks_tied_frames_in_a_seeded_order() -> None:
    rng = np.random.default_rng(0)
    base = rng.normal(size=(30, 4)).astype(np.float32)
    old = np.repeat(base, 5, axis=0)  # every old observation five times: five-way score ties
    new = np.concatenate([base[:10] + 0.01, rng.normal(size=(40, 4)) + 6]).astype(np.float32)
    firsts = []
    for seed in range(4):
        res = mine_anchors(old, new, None, skip_disagreement=True, k=3, seed=seed)
        assert np.array_equal(res.anchor_indices, rank_scores(res.scores, seed))
        again = mine_anchors(old, new, None, skip_disagreement=True, k=3, seed=seed)
        assert np.array_equal(again.anchor_indices, res.anchor_indices)
        firsts.append(int(res.anchor_indices[0]))
    # the best anchor's five copies tie: a stable sort would always return the first copy
    assert len(set(f // 5 for f in firsts)) == 1 and len(set(firsts)) > 1


def test_concentration_breaks_score_and_count_ties_by_seed() -> None:
    past = np.arange(100, dtype=np.int64)
    flat = np.zeros(100)  # every past frame ties
    buffer = np.arange(10, dtype=np.int64)  # the ten lowest positions
    values = [anchor_concentration(buffer, past, flat, tie_seed=s) for s in range(10)]
    assert values == [anchor_concentration(buffer, past, flat, tie_seed=s) for s in range(10)]
    assert min(values) < 1.0  # by position the anchor set would be exactly this buffer every time
    sets = [tuple(np.sort(top_anchor_set(past, flat, 0.1, tie_seed=s)).tolist()) for s in range(10)]
    assert len(set(sets)) > 1 and not all(s == tuple(range(10)) for s in sets)
    # Equal sample counts (a uniformly replayed buffer): the most-sampled 40 % is a seeded draw.
    scores = np.arange(100, dtype=np.float64)  # anchors are frames 0..9
    buf = np.arange(20, dtype=np.int64)
    counts = np.full(20, 7.0)
    conc = [anchor_concentration(buf, past, scores, sample_counts=counts, count_tie_seed=s) for s in range(10)]
    assert min(conc) < 1.0 and conc == [
        anchor_concentration(buf, past, scores, sample_counts=counts, count_tie_seed=s) for s in range(10)
    ]
    # Counts that do not tie still decide alone.
    counts[10:] = 9.0
    assert anchor_concentration(buf, past, scores, sample_counts=counts, count_tie_seed=3) == 0.0
    # Against its own mining's seed, a pure-anchor buffer of the tied top 10 % scores exactly 1.
    top = top_anchor_set(past, flat, 0.1, tie_seed=42)
    c = concentrations(top, past, flat, flat, building_tie_seed=42, independent_tie_seed=43)
    assert c["anchor_concentration"] == 1.0 and c["anchor_concentration_independent"] < 1.0


def test_samplers_continue_a_short_anchor_list_as_the_miner_ranks_ties() -> None:
    past = make_past([200, 200], (10, 20))
    n = len(past)
    scores = np.repeat(np.arange(n // 8 + 1, dtype=np.float64), 8)[:n]  # eight-way ties
    short = MiningResult(
        anchor_indices=rank_scores(scores, 9)[:3], scores=scores, overlap_indices=np.arange(3),
        disagreement_indices=np.arange(2), thresholds={}, quantile_features=np.zeros((3, 4), np.float32), seed=9,
    )  # fmt: skip
    full = MiningResult(**{**short.__dict__, "anchor_indices": rank_scores(scores, 9)})
    a = build_manifest("anchor", past, Budget(40, "frames"), seed=0, task_index=2, mining=short, anchor_share=0.5)
    b = build_manifest("anchor", past, Budget(40, "frames"), seed=0, task_index=2, mining=full, anchor_share=0.5)
    assert a.equals(b)


# ---- 4. common random numbers -----------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("budget", [Budget(0.01, "fraction"), Budget(0.05, "fraction"), Budget(60, "frames")],
                         ids=lambda b: b.describe())  # fmt: skip
def test_anchor_fill_and_removal_read_randers_permutation(seed, budget) -> None:
    past = make_past([700, 700], (12, 18))
    n, task = len(past), 2
    mining = ranked_mining(n, seed=seed + 10)
    rand = build_manifest("random", past, budget, seed=seed, task_index=task)
    m = len(rand)
    order = rander_order(seed, task, n)
    assert np.array_equal(rand.indices, np.sort(past.indices[order[:m]]))
    for sampler, skip in (("anchor", False), ("anchor_no_disagreement", True)):
        mine = mining if not skip else ranked_mining(n, seed=seed + 10, skip=True)
        anchor = build_manifest(sampler, past, budget, seed=seed, task_index=task, mining=mine, anchor_share=0.2)
        head = anchor.indices[anchor.reasons == "anchor"]
        fill = anchor.indices[anchor.reasons == "random"]
        assert np.isin(fill, rand.indices).all()  # the fill is a subset of RandER's buffer ...
        stream = past.indices[order][~np.isin(past.indices[order], head)]
        assert np.array_equal(fill, np.sort(stream[: len(fill)]))  # ... the head of its permutation
        assert anchor.meta["n_anchors_in_rander_buffer"] == int(np.isin(head, rand.indices).sum())
        displaced = set(rand.indices.tolist()) - set(anchor.indices.tolist())
        assert set(anchor.meta["displaced_rander_indices"]) == displaced
        assert len(displaced) == len(head) - anchor.meta["n_anchors_in_rander_buffer"]
    removal = build_manifest("random_minus_anchors", past, budget, seed=seed, task_index=task, mining=mining)
    removed = removal.removed_indices
    stream = past.indices[order][~np.isin(past.indices[order], removed)]
    assert np.array_equal(removal.indices, np.sort(stream[:m]))  # RandER's permutation minus removed, first M
    kept = rand.indices[~np.isin(rand.indices, removed)]
    assert np.isin(kept, removal.indices).all()  # every RandER frame that was not removed stays
    assert len(np.setdiff1d(removal.indices, rand.indices)) == m - len(kept)
    assert removal.meta["n_removed_from_rander_buffer"] == m - len(kept)
    # MIR stores RandER's buffer.
    assert build_manifest("mir", past, budget, seed=seed, task_index=task).indices.tolist() == rand.indices.tolist()
