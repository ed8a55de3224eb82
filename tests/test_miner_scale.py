"""The miner at scale (issue 13): index choice by size, IVF against exact, torch path, memory limit, cache."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_anchors.anchors import (
    MEMORY_LIMIT_FLAG,
    LatentCache,
    MiningMemoryError,
    check_memory_limit,
    estimate_mining_bytes,
    mine_anchors,
    policy_fingerprint,
)
from lerobot_anchors.anchors.index import (
    FLAT_MAX_WORK,
    MIN_IVF_ROWS,
    IVFIndex,
    Vectors,
    choose_kind,
    default_nlist,
    exact_knn,
    knn_recall,
)

torch.set_num_threads(1)


def manifold_tasks(n_old: int, n_new: int, dim: int, seed: int) -> dict[str, np.ndarray]:
    """Old tasks on 1-d trajectory curves in ``dim`` dims; the new task retraces task 1 (agreeing, phases
    [0, 0.5]) and task 0 at phases [0.6, 0.9] (conflict), then goes somewhere of its own.

    The planted anchors are the old task-0 frames at phases [0.6, 0.9].
    """
    rng = np.random.default_rng(seed)
    n_tasks = 4
    offset = rng.normal(size=(n_tasks + 1, dim)) * 3.0
    basis = rng.normal(size=(n_tasks + 1, 6, dim))

    def curve(task: np.ndarray, phase: np.ndarray) -> np.ndarray:
        h = np.arange(1, 4)
        f = np.concatenate([np.sin(np.pi * phase[:, None] * h), np.cos(np.pi * phase[:, None] * h)], 1)
        return (
            offset[task] + np.einsum("nf,nfd->nd", f, basis[task]) + 0.15 * rng.normal(size=(len(task), dim))
        )

    old_task = rng.integers(0, n_tasks, n_old)
    old_phase = rng.random(n_old)
    old = curve(old_task, old_phase).astype(np.float32)
    p = rng.random(n_new)
    region = np.where(p < 0.35, 0, np.where(p < 0.55, 1, 2))
    task = np.array([1, 0, n_tasks])[region]
    phase = np.where(region == 0, p / 0.35 * 0.5, np.where(region == 1, 0.6 + (p - 0.35) / 0.2 * 0.3, p))
    new = curve(task, phase).astype(np.float32)
    dis = np.abs(np.where(region == 0, rng.normal(0.1, 0.03, n_new), rng.normal(1.0, 0.1, n_new)))
    planted = np.flatnonzero((old_task == 0) & (old_phase >= 0.6) & (old_phase <= 0.9))
    return {
        "old": old,
        "new": new,
        "dis": dis,
        "heldout": np.abs(rng.normal(0.1, 0.05, 300)),
        "planted": planted,
        "new_overlap": np.flatnonzero(region < 2),
    }


# ----------------------------------------------------------------------------------------------------------
# index choice
# ----------------------------------------------------------------------------------------------------------


def test_index_choice_by_size() -> None:
    assert choose_kind(1000, 10**6, 512, "auto")[0] == "flat"  # too few rows for an IVF
    assert choose_kind(MIN_IVF_ROWS - 1, 10**6, 512, "ivf")[0] == "flat"
    assert choose_kind(20_000, 500, 32, "auto")[0] == "flat"  # cheap: exact
    assert choose_kind(135_000, 15_000, 512, "auto")[0] == "ivf"  # 1e12 multiply-adds
    assert choose_kind(135_000, 15_000, 512, "flat")[0] == "flat"
    n = MIN_IVF_ROWS * 4
    boundary = FLAT_MAX_WORK // (n * 64)
    assert choose_kind(n, boundary, 64, "auto")[0] == "flat"
    assert choose_kind(n, boundary + 1, 64, "auto")[0] == "ivf"
    with pytest.raises(ValueError, match="index='hnsw'"):
        choose_kind(10, 10, 4, "hnsw")
    for n_index, n_query in ((5000, 10**6), (135_000, 15_000), (10**6, 10**5)):
        nlist = default_nlist(n_index, n_query)
        assert nlist & (nlist - 1) == 0 and 8 <= nlist <= max(8, n_index // 32)
    assert default_nlist(10**6, 10**5) > default_nlist(135_000, 15_000)


def test_small_problems_stay_exact_and_records_land_in_the_report() -> None:
    d = manifold_tasks(3000, 400, 16, 0)
    res = mine_anchors(d["old"], d["new"], d["dis"], heldout_disagreement=d["heldout"], reference_size=1000)
    stages = {r["stage"]: r for r in res.index}
    assert set(stages) == {"step1_quantiles", "step1_nearest", "step3_knn"}
    assert all(r["kind"] == "flat" for r in res.index)
    assert stages["step1_quantiles"]["n_index"] == 1000
    summary = res.summary()
    assert summary["index"] == res.index and set(summary["timings"]) >= {"step1_quantiles", "step3"}


def test_ivf_recall_meets_target_and_nprobe_all_is_exact() -> None:
    rng = np.random.default_rng(1)
    centers = rng.normal(scale=4.0, size=(20, 24))
    x = (centers[rng.integers(0, 20, 8000)] + rng.normal(size=(8000, 24))).astype(np.float32)
    q = torch.from_numpy((centers[rng.integers(0, 20, 300)] + rng.normal(size=(300, 24))).astype(np.float32))
    src = Vectors(x, None, "cpu")
    ivf = IVFIndex(src, 64, seed=0)
    assert ivf.offsets[-1] == 8000 and np.array_equal(np.sort(ivf.list_ids), np.arange(8000))
    true_d, true_i = exact_knn(src, q, 5)
    full_d, full_i = ivf.search(q, 5, nprobe=64)
    np.testing.assert_allclose(full_d.numpy(), true_d.numpy(), rtol=1e-5, atol=1e-4)
    assert knn_recall(full_d, true_d) == 1.0
    assert knn_recall(ivf.search(q, 5, nprobe=1)[0], true_d) < knn_recall(
        ivf.search(q, 5, nprobe=8)[0], true_d
    )
    # Exact kNN against brute force.
    bf = ((q.numpy()[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    np.testing.assert_allclose(np.sort(bf, 1)[:, :5], true_d.numpy(), rtol=1e-4, atol=1e-3)


# ----------------------------------------------------------------------------------------------------------
# approximate against exact
# ----------------------------------------------------------------------------------------------------------


def test_ivf_path_agrees_with_exact_path_on_planted_case() -> None:
    d = manifold_tasks(10_000, 6000, 16, 2)  # |S_OD| ~ 1200 >= MIN_IVF_ROWS: step 3 is an IVF too
    m = math.ceil(0.1 * len(d["old"]))
    kw = {"heldout_disagreement": d["heldout"], "n_anchors": m, "reference_size": 4000, "seed": 3}
    exact = mine_anchors(d["old"], d["new"], d["dis"], index="flat", **kw)
    approx = mine_anchors(d["old"], d["new"], d["dis"], index="ivf", recall_target=0.95, **kw)
    kinds = {r["stage"]: r for r in approx.index}
    assert kinds["step1_nearest"]["kind"] == "ivf" and kinds["step3_knn"]["kind"] == "ivf"
    for stage in ("step1_nearest", "step3_knn"):
        rec = kinds[stage]
        assert rec["measured_recall"] >= 0.95 and rec["nprobe"] <= rec["nlist"] and rec["probe_size"] == 128
    # Step 1 finds the planted overlap (shared + conflict regions) on both paths.
    assert np.array_equal(exact.overlap_indices, d["new_overlap"])
    assert np.array_equal(approx.overlap_indices, exact.overlap_indices)
    assert np.array_equal(approx.disagreement_indices, exact.disagreement_indices)
    overlap = np.isin(approx.anchor_indices, exact.anchor_indices).mean()
    print(f"IVF vs exact: top-10 % anchor overlap {overlap:.4f}, records {approx.index}")
    assert overlap >= 0.95
    # The planted anchors (old task 0, phases [0.6, 0.9]) lead both rankings.
    top = len(d["planted"]) // 2
    assert np.isin(approx.anchor_indices[:top], d["planted"]).mean() >= 0.95
    # IVF distances can only be >= the exact ones (a missed neighbour is replaced by a farther one).
    assert np.all(approx.scores >= exact.scores - 1e-3)


def test_torch_path_matches_numpy_path() -> None:
    """``device=...`` runs every kernel in torch (CUDA with a GPU; the CPU device here): same results."""
    d = manifold_tasks(6000, 800, 24, 4)
    kw = {"heldout_disagreement": d["heldout"], "n_anchors": 600, "reference_size": 2500, "seed": 1}
    ref = mine_anchors(d["old"], d["new"], d["dis"], **kw)
    tor = mine_anchors(d["old"], d["new"], d["dis"], device="cpu", **kw)
    assert all(r["device"] == "cpu" for r in tor.index) and ref.index[0]["device"] == "cpu (numpy)"
    np.testing.assert_allclose(tor.quantile_features, ref.quantile_features, rtol=1e-4, atol=1e-4)
    assert np.array_equal(tor.overlap_indices, ref.overlap_indices)
    assert np.array_equal(tor.disagreement_indices, ref.disagreement_indices)
    np.testing.assert_allclose(tor.scores, ref.scores, rtol=1e-4, atol=1e-4)
    assert np.isin(tor.anchor_indices, ref.anchor_indices).mean() >= 0.99


# ----------------------------------------------------------------------------------------------------------
# memory limit
# ----------------------------------------------------------------------------------------------------------


def test_memory_limit_error_names_the_flag_before_any_work() -> None:
    est = estimate_mining_bytes(1_000_000, 100_000, 512)
    assert est["latents"] == 1_100_000 * 512 * 4
    assert est["latents"] < est["total"] < 1.5 * est["latents"]
    assert check_memory_limit(1_000_000, 100_000, 512, None)["total"] == est["total"]
    assert check_memory_limit(1_000_000, 100_000, 512, 0)["total"] == est["total"]
    check_memory_limit(1_000_000, 100_000, 512, 4.0)
    with pytest.raises(MiningMemoryError, match=r"--continual\.miner\.memory_limit_gb=2") as err:
        check_memory_limit(1_000_000, 100_000, 512, 2.0)
    assert "max_frames" in str(err.value) and MEMORY_LIMIT_FLAG in str(err.value)
    with pytest.raises(ValueError, match="must be > 0"):
        check_memory_limit(10, 10, 4, -1.0)
    # mine_anchors checks from the shapes, before touching the latents: the NaNs here are never seen.
    old = np.full((50_000, 64), np.nan, dtype=np.float32)
    with pytest.raises(MiningMemoryError, match="memory_limit_gb"):
        mine_anchors(old, old[:100], np.zeros(100), memory_limit_gb=0.01)
    with pytest.raises(ValueError, match="NaN"):
        mine_anchors(old, old[:100], np.zeros(100), memory_limit_gb=10.0)


# ----------------------------------------------------------------------------------------------------------
# latent cache
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_policy(tiny_dataset):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    repo, root = tiny_dataset
    cfg = DiffusionConfig(
        n_obs_steps=2,
        horizon=8,
        n_action_steps=4,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM",
        num_inference_steps=4,
        device="cpu",
    )
    meta = LeRobotDataset(repo, root=root).meta
    ds = LeRobotDataset(repo, root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return ds, policy, pre


def test_latent_cache_gives_identical_encodings_and_is_keyed_by_checkpoint(tiny_policy, tmp_path) -> None:
    from lerobot_anchors.adapters import encode_frames, make_adapter

    ds, policy, pre = tiny_policy
    adapter = make_adapter(policy)
    calls: list[np.ndarray] = []

    def encode(idx: np.ndarray) -> np.ndarray:
        calls.append(np.asarray(idx))
        return encode_frames(adapter, ds, idx, preprocessor=pre, batch_size=16)["latents"]

    indices = np.random.default_rng(0).permutation(len(ds))[:60]
    plain = encode_frames(adapter, ds, indices, preprocessor=pre, batch_size=16)["latents"]
    ckpt = policy_fingerprint(policy, extra="diffusion adapter")
    assert ckpt == policy_fingerprint(policy, extra="diffusion adapter")

    first = LatentCache(tmp_path / "latent_cache", ckpt)
    np.testing.assert_array_equal(first.encode(indices[:40], encode), plain[:40])
    # A resumed run (a new cache object on the same directory): the 40 cached frames are read, not
    # re-encoded; only the 20 new ones reach the encoder; the result equals the uncached encoding.
    resumed = LatentCache(tmp_path / "latent_cache", ckpt, dim=plain.shape[1])
    out = resumed.encode(indices, encode)
    np.testing.assert_array_equal(out, plain)
    assert [len(c) for c in calls] == [40, 20] and np.array_equal(calls[1], indices[40:])
    assert resumed.hits == 40 and resumed.misses == 20 and len(resumed) == 60
    np.testing.assert_array_equal(LatentCache(tmp_path / "latent_cache", ckpt).encode(indices, encode), plain)
    assert len(calls) == 2  # everything cached now

    # Other weights -> another fingerprint -> a cache miss for every frame.
    with torch.no_grad():
        next(p for p in policy.parameters() if p.requires_grad).add_(0.5)
    try:
        other = policy_fingerprint(policy, extra="diffusion adapter")
        assert other != ckpt
        moved = LatentCache(tmp_path / "latent_cache", other)
        found, _ = moved.lookup(indices)
        assert not found.any()
        moved.encode(indices[:10], encode)
        assert len(calls) == 3 and np.array_equal(calls[2], indices[:10])
        assert moved.dir != resumed.dir and len(LatentCache(tmp_path / "latent_cache", ckpt)) == 60
    finally:
        with torch.no_grad():
            next(p for p in policy.parameters() if p.requires_grad).sub_(0.5)
    with pytest.raises(ValueError, match="dim"):
        LatentCache(tmp_path / "latent_cache", ckpt, dim=plain.shape[1] + 1)
