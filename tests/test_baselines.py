"""MIR and GSS, the baselines that need the policy: pure selection logic and a real DiffusionPolicy (unit:
in-process, a tiny policy), and a tiny continual run of each through the trainer (integration, in-process)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support import continual_run, fetch_run_flags, read_json, task_dirs

from lerobot_anchors.samplers import BufferManifest
from lerobot_anchors.samplers.strategies.gss import frame_gradients, gss_greedy
from lerobot_anchors.samplers.strategies.mir import mir_select


def test_gss_greedy_keeps_the_diverse_gradients():
    rng = np.random.default_rng(0)
    d = 32
    # 11 directions with pairwise cosine -0.1 (a regular simplex): the crowd is one, ten rare ones the rest
    simplex = np.eye(11) - 1.0 / 11
    simplex = np.pad(simplex / np.linalg.norm(simplex, axis=1, keepdims=True), ((0, 0), (0, d - 11)))
    stream = [simplex[0] + rng.normal(scale=0.01, size=d) for _ in range(90)]
    distinct = list(range(90, 100))
    stream += [simplex[k + 1] for k in range(10)]
    stream = np.array(stream)
    perm = rng.permutation(len(stream))
    grads = stream[perm] / np.linalg.norm(stream[perm], axis=1, keepdims=True)
    ids, scores = gss_greedy(np.zeros((0, d)), np.zeros(0), grads, size=10, n_compare=10, seed=1)
    kept = set(perm[ids].tolist())
    assert len(ids) == 10 and len(set(ids.tolist())) == 10
    assert len(kept & set(distinct)) >= 3  # a random buffer of 10 keeps 1 of them on average
    mean_kept = np.mean(
        [
            len(
                set(perm[gss_greedy(np.zeros((0, d)), np.zeros(0), grads, size=10, seed=s)[0]].tolist())
                & set(distinct)
            )
            for s in range(10)
        ]
    )
    assert mean_kept >= 4
    again, _ = gss_greedy(np.zeros((0, d)), np.zeros(0), grads, size=10, n_compare=10, seed=1)
    assert again.tolist() == ids.tolist()


@pytest.fixture(scope="module")
def tiny_policy(tiny_dataset):
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.data.windows import InMemoryWindowDataset

    torch.manual_seed(0)
    repo_id, root = tiny_dataset
    cfg = DiffusionConfig(
        n_obs_steps=2,
        horizon=8,
        n_action_steps=4,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        device="cpu",
        push_to_hub=False,
    )
    meta = LeRobotDataset(repo_id, root=root, video_backend="pyav").meta
    ds = LeRobotDataset(
        repo_id, root=root, video_backend="pyav", delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    windows = InMemoryWindowDataset(ds, progress=False)
    return policy, lambda idx: pre(windows.get_batch([int(i) for i in idx]))


def test_mir_selects_the_most_interfered_candidates_and_restores_the_policy(tiny_policy):
    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.adapters.encode import frame_generators

    policy, batch_of = tiny_policy
    adapter = make_adapter(policy)
    current, cands = np.arange(0, 16), np.arange(200, 240)
    before_params = [p.detach().clone() for p in policy.parameters()]
    torch.manual_seed(11)  # the current-task loss draws its diffusion noise from the global RNG
    pos = mir_select(adapter, policy, batch_of(current), batch_of(cands), cands, n_select=8, lr=0.05, seed=3)
    for p, q in zip(policy.parameters(), before_params):
        assert torch.equal(p, q)  # the virtual step left no trace
    assert len(pos) == 8 and len(set(pos.tolist())) == 8
    # recompute the interference independently: loss after a virtual SGD step minus loss before
    with torch.no_grad():
        before = adapter.loss_per_sample(batch_of(cands), frame_generators(cands, 3)).numpy()
    torch.manual_seed(11)
    loss, _ = policy.forward(batch_of(current))
    params = [p for p in policy.parameters() if p.requires_grad]
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    with torch.no_grad():
        for p, g in zip(params, grads):
            if g is not None:
                p.add_(g, alpha=-0.05)
        after = adapter.loss_per_sample(batch_of(cands), frame_generators(cands, 3)).numpy()
        for p, q in zip(policy.parameters(), before_params):
            p.copy_(q)
    top = set(np.argsort(-(after - before), kind="stable")[:8].tolist())
    assert set(pos.tolist()) == top
    torch.manual_seed(11)
    assert (
        pos.tolist()
        == mir_select(
            adapter, policy, batch_of(current), batch_of(cands), cands, n_select=8, lr=0.05, seed=3
        ).tolist()
    )


def test_frame_gradients_are_unit_and_deterministic(tiny_policy):
    from lerobot_anchors.adapters import make_adapter

    policy, batch_of = tiny_policy
    idx = np.array([3, 50, 120])
    g1 = frame_gradients(make_adapter(policy), policy, batch_of, idx, seed=5, max_grad_params=5000)
    g2 = frame_gradients(make_adapter(policy), policy, batch_of, idx, seed=5, max_grad_params=5000)
    np.testing.assert_allclose(np.linalg.norm(g1, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(g1, g2)
    assert g1.shape[1] <= 5000 or g1.shape[1] == sum(p.numel() for p in list(policy.parameters())[-1:])


@pytest.mark.integration
@pytest.mark.parametrize("sampler", ["mir", "gss"])
def test_trainer_runs_mir_and_gss(fetch_dataset, session_cache, sampler):
    out, _ = continual_run(
        session_cache,
        fetch_run_flags(
            fetch_dataset,
            sampler=sampler,
            steps=3,
            extra=["--continual.eval.enable=false", "--continual.miner.measure_concentration=true"],
        ),
    )
    for n, d in enumerate(task_dirs(out)[1:], start=1):
        m = BufferManifest.load(d / "buffer_manifest.json")
        assert m.sampler == sampler and len(m) > 0 and set(m.task_ids.tolist()) <= set(range(n))
        counts = read_json(d / "replay_counts.json")
        assert sum(counts["counts"]) == 3 * 4  # 3 steps x round(0.5 * 8) replay slots
        assert read_json(d / "buffer_stats.json")["anchor_concentration"] is not None or len(m) == 0
        if sampler == "gss":
            assert set(m.reasons.tolist()) == {"gss"}
