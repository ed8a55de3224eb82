"""Step 2 over a window of the action chunk (``--continual.miner.disagreement_steps``, issue 16).

Why the option exists: with fetch_goals' ~22-frame episodes and a 16-step chunk, every frame's full chunk
reaches into the goal-dependent part of the task, so the whole overlap set passes step 2 and the anchors
are episode-start frames. The planted case below reproduces that and checks that a short window moves the
disagreement set to the frames where the tasks really diverge.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_anchors.adapters import chunk_disagreement, encode_frames, make_adapter
from lerobot_anchors.anchors import mine_anchors
from lerobot_anchors.config import MinerConfig
from lerobot_anchors.errors import ContinualConfigError

torch.set_num_threads(1)

pytestmark = pytest.mark.unit  # planted cases and a tiny in-process policy

EP_LEN, SPLIT, H, START = 22, 10, 16, 1  # episode length, first goal-dependent frame, horizon, n_obs_steps - 1


def _actions(direction: float) -> np.ndarray:
    """(EP_LEN, 2) a 'task': the same approach (+x) until SPLIT, then a goal-dependent carry (+-y)."""
    a = np.zeros((EP_LEN, 2), dtype=np.float32)
    a[:SPLIT, 0] = 1.0
    a[SPLIT:, 1] = direction
    return a


def _chunks(actions: np.ndarray) -> np.ndarray:
    """(EP_LEN, H, 2) LeRobot-style windows: chunk of frame t holds actions t-START .. t-START+H-1, copy-padded."""
    idx = np.clip(np.arange(EP_LEN)[:, None] - START + np.arange(H)[None, :], 0, EP_LEN - 1)
    return actions[idx]


def _pads() -> torch.Tensor:
    raw = np.arange(EP_LEN)[:, None] - START + np.arange(H)[None, :]
    return torch.as_tensor((raw < 0) | (raw >= EP_LEN))


def test_chunk_disagreement_window_compares_only_those_steps():
    label = torch.zeros(3, 8, 2)
    pred = label.clone()
    pred[:, 5:] = 1.0  # the prediction is right for steps 0..4, wrong afterwards
    full = chunk_disagreement(pred, label)
    assert torch.all(full > 0.5)
    np.testing.assert_allclose(chunk_disagreement(pred, label, window=slice(1, 5)).numpy(), 0.0)
    np.testing.assert_allclose(chunk_disagreement(pred, label, window=slice(4, 8)).numpy(), np.sqrt(3 / 4))
    # Padding inside the window is still masked and normalised over the window's valid steps only.
    pad = torch.zeros(3, 8, dtype=torch.bool)
    pad[:, 6:] = True
    np.testing.assert_allclose(chunk_disagreement(pred, label, pad, slice(4, 8)).numpy(), np.sqrt(1 / 2))
    with pytest.raises(ValueError, match="selects no step"):
        chunk_disagreement(pred, label, window=slice(8, 12))


def test_planted_late_conflict_is_localised_by_a_short_window():
    """Old task carries to +y, the new one to -y after the same approach; the old policy is exact on its task.

    Full chunk: the new task's early frames already disagree (their chunk reaches the carry), so the
    disagreement set starts at frame 0. Window of 2 steps from the current frame: only frames whose next
    two actions are goal-dependent disagree, i.e. frames >= SPLIT - 1.
    """
    rng = np.random.default_rng(0)
    n_ep = 6
    old_pred = torch.as_tensor(_chunks(_actions(+1.0)))  # pi^{n-1}'s chunk at each frame of either task
    new_label = torch.as_tensor(_chunks(_actions(-1.0)))
    pad = _pads()
    # Latents: position along the shared approach, identical for both tasks before the split, apart after.
    t = np.arange(EP_LEN, dtype=np.float32)
    old_lat = np.stack([np.minimum(t, SPLIT), np.maximum(t - SPLIT, 0)], 1)
    new_lat = np.stack([np.minimum(t, SPLIT), -np.maximum(t - SPLIT, 0)], 1)
    old = np.concatenate([old_lat + rng.normal(0, 0.05, old_lat.shape) for _ in range(n_ep)]).astype(np.float32)
    new = np.concatenate([new_lat + rng.normal(0, 0.05, new_lat.shape) for _ in range(n_ep)]).astype(np.float32)
    frame_of_new = np.tile(np.arange(EP_LEN), n_ep)

    def disagreement(window):
        noise = torch.as_tensor(rng.normal(0, 0.01, (n_ep, EP_LEN, H, 2)), dtype=torch.float32)
        own = chunk_disagreement(old_pred + noise[0], old_pred, pad, window).numpy()  # held-out old frames
        d_new = np.concatenate(
            [chunk_disagreement(old_pred + noise[i], new_label, pad, window).numpy() for i in range(n_ep)]
        )
        return d_new, np.tile(own, 2)

    frames = {}
    for name, window in (("full", None), ("k2", slice(START, START + 2))):
        d_new, heldout = disagreement(window)
        res = mine_anchors(old, new, d_new, heldout_disagreement=heldout, k=3, seed=0)
        assert res.fallback is None
        frames[name] = frame_of_new[res.disagreement_indices]
    assert frames["full"].min() == 0  # the degenerate case: episode-start frames pass step 2
    assert frames["k2"].min() >= SPLIT - 1 and len(frames["k2"]) > 0
    assert len(frames["k2"]) < len(frames["full"])


def test_diffusion_window_starts_at_the_current_frame_and_encode_frames_uses_it(tiny_dataset):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_anchors.adapters.encode import frame_generators

    repo, root = tiny_dataset
    cfg = DiffusionConfig(
        n_obs_steps=2, horizon=8, n_action_steps=4, down_dims=(16, 32), diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM", num_inference_steps=4, device="cpu",
    )  # fmt: skip
    meta = LeRobotDataset(repo, root=root).meta
    ds = LeRobotDataset(repo, root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    adapter = make_adapter(policy)
    assert adapter.first_action_step == 1
    assert adapter.disagreement_window(None) is None and adapter.disagreement_window(0) is None
    assert adapter.disagreement_window(3) == slice(1, 4)
    assert adapter.disagreement_window(100) == slice(1, 8)  # clipped to the chunk
    with pytest.raises(ValueError, match="disagreement_steps"):
        adapter.disagreement_window(-2)

    idx = np.array([0, 1, 17, 29, 30])  # episode starts (padded past step) and an episode end included
    full = encode_frames(adapter, ds, idx, preprocessor=pre, level=0.4, generator_seed=3)
    zero = encode_frames(adapter, ds, idx, preprocessor=pre, level=0.4, generator_seed=3, disagreement_steps=0)
    win = encode_frames(adapter, ds, idx, preprocessor=pre, level=0.4, generator_seed=3, disagreement_steps=3)
    np.testing.assert_array_equal(zero["disagreement"], full["disagreement"])
    batch = pre(torch.utils.data.default_collate([ds[int(i)] for i in idx]))
    pred = adapter.denoise_from(batch, 0.4, generator=frame_generators(idx, 3))
    expected = chunk_disagreement(pred, batch["action"], batch["action_is_pad"], slice(1, 4)).numpy()
    np.testing.assert_allclose(win["disagreement"], expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(win["disagreement"], full["disagreement"])
    with pytest.raises(ValueError, match="disagreement_steps"):
        encode_frames(adapter, ds, idx, preprocessor=pre, level=0.4, disagreement_steps=-1)


def test_miner_config_rejects_a_negative_window_naming_the_flag():
    MinerConfig(disagreement_steps=8).validate()
    for bad in (-1, 2.5, True):
        with pytest.raises(ContinualConfigError, match="--continual.miner.disagreement_steps"):
            MinerConfig(disagreement_steps=bad).validate()
