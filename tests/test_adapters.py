"""Policy adapters against real LeRobot objects: a tiny on-disk LeRobotDataset and a real DiffusionPolicy."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from lerobot_anchors.adapters import (
    DiffusionAdapter,
    PolicyAdapter,
    check_level,
    chunk_disagreement,
    encode_frames,
    make_adapter,
)

torch.set_num_threads(1)

pytestmark = pytest.mark.unit  # the diffusion adapter on a tiny in-process policy (no run, no process)

from lerobot.datasets.factory import resolve_delta_timestamps  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.factory import make_policy, make_pre_post_processors  # noqa: E402

REPO = "local/adapters_tiny"
GOAL_CENTRES = np.array([[1.5, 0.0], [-1.5, 0.0], [0.0, 1.5]])
N_EPISODES, EP_LEN = 10, 30


# ----------------------------------------------------------------------------------------------------------
# helpers (kept here on purpose: no shared fixtures)
# ----------------------------------------------------------------------------------------------------------
def _write_lowdim_dataset(root: Path) -> None:
    """Reach-the-goal episodes: the action (unit vector to the goal) is a function of the observation, so a
    briefly trained policy predicts it and a flipped label is a real disagreement."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(REPO, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(N_EPISODES):
        k = ep % 3
        goal = GOAL_CENTRES[k] + rng.uniform(-0.3, 0.3, 2)
        pos, vel = rng.uniform(-0.5, 0.5, 2), np.zeros(2)
        for _ in range(EP_LEN):
            delta = goal - pos
            act = delta / max(np.linalg.norm(delta), 1e-6)
            ds.add_frame(
                {
                    "observation.state": np.r_[pos, vel].astype(np.float32),
                    "observation.environment_state": np.r_[goal, np.eye(3)[k], 0.0].astype(np.float32),
                    "action": act.astype(np.float32),
                    "task": f"reach goal {k}",
                }
            )
            pos, vel = pos + 0.05 * act, act
        ds.save_episode()
    ds.finalize()


def _write_image_dataset(root: Path) -> None:
    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.images.cam": {
            "dtype": "image",
            "shape": (64, 64, 3),
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(REPO + "_img", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(1)
    for ep in range(2):
        for _ in range(5):
            ds.add_frame(
                {
                    "observation.state": rng.normal(size=4).astype(np.float32),
                    "observation.images.cam": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                    "action": rng.normal(size=2).astype(np.float32),
                    "task": f"look {ep}",
                }
            )
        ds.save_episode()
    ds.finalize()


def _config(scheduler: str = "DDIM", num_inference_steps: int | None = 10, **kw) -> DiffusionConfig:
    return DiffusionConfig(
        n_obs_steps=2,
        horizon=8,
        n_action_steps=4,
        down_dims=(32, 64),
        diffusion_step_embed_dim=32,
        noise_scheduler_type=scheduler,
        num_inference_steps=num_inference_steps,
        device="cpu",
        **kw,
    )


def _load(root: Path, repo: str, cfg: DiffusionConfig, seed: int = 0):
    """(dataset with the policy's windows, policy, preprocessor)."""
    meta = LeRobotDataset(repo, root=root, video_backend="pyav").meta
    ds = LeRobotDataset(
        repo, root=root, video_backend="pyav", delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return ds, policy, pre


def _batch(ds, pre, indices) -> dict:
    return pre(torch.utils.data.default_collate([ds[int(i)] for i in indices]))


def _tensors(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class _Wrapper(nn.Module):
    """Stands in for accelerate/DDP's wrapper: the real policy sits in ``.module``."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module


# ----------------------------------------------------------------------------------------------------------
# fixtures
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lowdim_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("adapters") / "lowdim"
    _write_lowdim_dataset(root)
    return root


@pytest.fixture(scope="module")
def lowdim(lowdim_root):
    """Untrained DDIM policy (10 inference steps) on the low-dim dataset."""
    return _load(lowdim_root, REPO, _config())


@pytest.fixture(scope="module")
def eval_batch(lowdim) -> dict:
    ds, _, pre = lowdim
    return _tensors(_batch(ds, pre, range(0, len(ds), 3)))  # 100 frames, all episodes, padded ends included


@pytest.fixture(scope="module")
def trained(lowdim_root):
    """A DDIM policy briefly trained (150 Adam steps, ~5 s on an idle core) on the whole low-dim dataset."""
    ds, policy, pre = _load(lowdim_root, REPO, _config(), seed=0)
    full = _tensors(_batch(ds, pre, range(len(ds))))
    opt = torch.optim.Adam(policy.parameters(), lr=4e-3)
    gen = torch.Generator().manual_seed(0)
    policy.train()
    for _ in range(150):
        rows = torch.randint(0, len(ds), (64,), generator=gen)
        loss, _ = policy.forward({k: v[rows] for k, v in full.items()})
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    return policy


# ----------------------------------------------------------------------------------------------------------
# encode
# ----------------------------------------------------------------------------------------------------------
def test_lowdim_latent_is_the_flattened_global_conditioning(lowdim, eval_batch):
    _, policy, _ = lowdim
    adapter = make_adapter(policy)
    assert isinstance(adapter, DiffusionAdapter) and isinstance(adapter, PolicyAdapter)
    z = adapter.encode(eval_batch)
    assert adapter.num_obs_features == 4 + 6
    assert z.shape == (100, 2 * (4 + 6)) == (100, adapter.latent_dim)
    assert z.dtype == torch.float32
    # Per obs step: normalised state then env state, steps concatenated (what the U-Net's FiLM sees).
    per_step = torch.cat([eval_batch["observation.state"], eval_batch["observation.environment_state"]], -1)
    torch.testing.assert_close(z, per_step.flatten(1))
    assert adapter.device == torch.device("cpu")


def test_image_latent_shape_and_eval_mode_center_crop(tmp_path):
    root = tmp_path / "img"
    _write_image_dataset(root)
    cfg = _config(
        crop_shape=(56, 56),  # layer4 map 2x2: at <=32 px it is 1x1 and spatial softmax is constant
        crop_is_random=True,
        pretrained_backbone_weights=None,
        use_group_norm=True,
        spatial_softmax_num_keypoints=8,
    )
    ds, policy, pre = _load(root, REPO + "_img", cfg)
    batch = _batch(ds, pre, range(len(ds)))
    assert batch["observation.images.cam"].shape == (10, 2, 3, 64, 64)
    adapter = make_adapter(policy)
    policy.train()  # random crop in train mode: the adapter must still be deterministic (eval: center crop)
    z1, z2 = adapter.encode(batch), adapter.encode(batch)
    assert z1.shape == (10, 2 * (4 + 2 * 8)) == (10, adapter.latent_dim)
    torch.testing.assert_close(z1, z2, rtol=0, atol=0)
    assert policy.training and policy.diffusion.rgb_encoder.training  # restored
    # Image features are in the latent: changing the pixels changes it, the state part stays.
    other = dict(batch, **{"observation.images.cam": batch["observation.images.cam"].flip(-1)})
    z3 = adapter.encode(other)
    assert not torch.allclose(z1, z3)
    torch.testing.assert_close(z1[:, :4], z3[:, :4])
    assert adapter.denoise_from(batch, 0.2, _gen(0)).shape == (10, 8, 2)


def test_loss_per_sample_is_deterministic_in_train_mode_with_random_crop(tmp_path):
    """MIR's before/after pair: in train mode RandomCrop (and BatchNorm stats) must not differ between calls."""
    root = tmp_path / "img"
    _write_image_dataset(root)
    cfg = _config(
        crop_shape=(56, 56),
        crop_is_random=True,
        pretrained_backbone_weights=None,
        use_group_norm=False,  # keep ResNet's BatchNorm: its running stats must survive a scoring pass
        spatial_softmax_num_keypoints=8,
    )
    ds, policy, pre = _load(root, REPO + "_img", cfg)
    batch = _tensors(_batch(ds, pre, range(len(ds))))
    adapter = make_adapter(policy)
    policy.train()
    gens = lambda: [_gen(i) for i in range(10)]  # noqa: E731
    # Without the adapter's switch, two train-mode passes see different random crops.
    raw1, raw2 = adapter._loss_per_sample(batch, gens()), adapter._loss_per_sample(batch, gens())
    assert not torch.allclose(raw1, raw2)
    bn = next(m for m in policy.modules() if isinstance(m, nn.BatchNorm2d))
    stats = bn.running_mean.clone(), bn.running_var.clone(), bn.num_batches_tracked.clone()
    first = adapter.loss_per_sample(batch, gens())
    second = adapter.loss_per_sample(batch, gens())
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    assert first.shape == (10,) and first.requires_grad  # gradients still flow (GSS)
    assert torch.equal(bn.running_mean, stats[0]) and torch.equal(bn.running_var, stats[1])
    assert torch.equal(bn.num_batches_tracked, stats[2])
    # Still the train-mode loss otherwise: BatchNorm normalises with batch statistics, as in training.
    assert bn.training and policy.diffusion.rgb_encoder.training
    policy.eval()
    assert not torch.allclose(adapter.loss_per_sample(batch, gens()), first)


def test_deterministic_augmentations_switches_only_dropout_and_the_named_modules():
    from lerobot_anchors.adapters import deterministic_augmentations

    net = nn.Sequential(nn.Linear(4, 4), nn.Dropout(0.5), nn.Sequential(nn.BatchNorm1d(4), nn.Dropout(0.5)))
    owner = net[2]
    net.train()
    x = torch.randn(8, 4)
    with deterministic_augmentations(net, [owner]):
        assert not net[1].training and not owner[1].training and not owner.training
        assert net.training and owner[0].training  # not recursive: BatchNorm keeps train mode
        a, b = net(x), net(x)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert all(m.training for m in net.modules())
    torch.testing.assert_close(owner[0].running_mean, torch.zeros(4))  # the scoring passes left no trace


def test_default_threshold_table_and_dependency_messages():
    from lerobot_anchors.adapters import ADAPTERS, DEFAULT_DISAGREEMENT_THRESHOLD, adapter_dependency_error

    assert set(DEFAULT_DISAGREEMENT_THRESHOLD) == set(ADAPTERS)
    assert DEFAULT_DISAGREEMENT_THRESHOLD["diffusion"] == "heldout"
    assert {DEFAULT_DISAGREEMENT_THRESHOLD[t] for t in ("pi0", "pi05", "smolvla")} == {"top_share"}
    assert adapter_dependency_error("diffusion") is None
    message = adapter_dependency_error("act")
    assert "supported policy types: diffusion, pi0, pi05, smolvla" in message
    import importlib.util

    if importlib.util.find_spec("transformers") is None:  # e.g. the main venv without the [vla] extra
        assert "lerobot_policy_anchors[vla]" in adapter_dependency_error("pi0")
    else:
        assert adapter_dependency_error("pi0") is None


# ----------------------------------------------------------------------------------------------------------
# schedule / denoise_from
# ----------------------------------------------------------------------------------------------------------
def test_denoise_timesteps_follow_the_policy_scheduler(lowdim_root, lowdim):
    adapter = make_adapter(lowdim[1])  # DDIM, 10 inference steps: [90, 80, ..., 0]
    assert adapter.denoise_timesteps(0.2) == [20, 10, 0]  # paper: step 20 of 100
    assert adapter.denoise_timesteps(0.25) == [20, 10, 0]  # off-grid: start (and noise) at 20
    assert adapter.denoise_timesteps(1 / 100) == [0]
    assert adapter.denoise_timesteps(1.0) == list(range(90, -1, -10))
    meta = LeRobotDataset(REPO, root=lowdim_root, video_backend="pyav").meta
    ddpm = make_adapter(make_policy(_config("DDPM", None), ds_meta=meta))  # default: all 100 steps
    assert ddpm.denoise_timesteps(0.2) == list(range(20, -1, -1))
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="level"):
            adapter.denoise_from({}, bad)
    with pytest.raises(TypeError, match="level"):
        check_level("high")


@pytest.mark.parametrize("scheduler", ["DDIM", "DDPM"])
def test_level_one_equals_policy_conditional_sample(lowdim_root, scheduler):
    ds, policy, pre = _load(lowdim_root, REPO, _config(scheduler))
    batch = _tensors(_batch(ds, pre, range(0, 300, 15)))
    adapter = make_adapter(policy)
    ours = adapter.denoise_from(batch, 1.0, _gen(7))
    gc = policy.diffusion._prepare_global_conditioning(batch)
    with torch.no_grad():
        ref = policy.diffusion.conditional_sample(20, global_cond=gc, generator=_gen(7))
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-6)
    assert not torch.allclose(ours, adapter.denoise_from(batch, 1.0, _gen(8)))


@pytest.mark.parametrize("scheduler", ["DDIM", "DDPM"])
def test_partial_denoise_matches_reference_loop(lowdim_root, scheduler):
    """Independent re-implementation of the verified snippet (lerobot-notes §3.2), started at t=20."""
    ds, policy, pre = _load(lowdim_root, REPO, _config(scheduler))
    batch = _tensors(_batch(ds, pre, range(5, 300, 30)))
    ours = make_adapter(policy).denoise_from(batch, 0.2, _gen(3))
    model = policy.diffusion
    s = copy.deepcopy(model.noise_scheduler)
    s.set_timesteps(model.num_inference_steps)
    k = int((s.timesteps == 20).nonzero()[0, 0])
    gen = _gen(3)
    label = batch["action"]
    eps = torch.randn(label.shape, generator=gen)
    with torch.no_grad():
        gc = model._prepare_global_conditioning(batch)
        x = s.add_noise(label, eps, torch.full((len(label),), 20))
        for t in s.timesteps[k:]:
            x = s.step(model.unet(x, torch.full((len(label),), int(t)), global_cond=gc), t, x, generator=gen)
            x = x.prev_sample
    torch.testing.assert_close(ours, x, rtol=0, atol=1e-6)


def test_policy_state_is_left_untouched(lowdim, eval_batch):
    _, policy, _ = lowdim
    sched = policy.diffusion.noise_scheduler
    before = (sched.timesteps.clone(), sched.num_inference_steps)
    policy.train()
    policy.diffusion.unet.down_modules[0].eval()  # a mixed-mode model (e.g. a frozen part) must survive
    adapter = make_adapter(_Wrapper(policy))
    assert adapter.policy is policy
    out = adapter.action_disagreement(eval_batch, 0.2, _gen(0))
    assert out.shape == (100,) and not out.requires_grad
    assert torch.equal(sched.timesteps, before[0]) and sched.num_inference_steps == before[1]
    assert policy.training and policy.diffusion.unet.training
    assert not policy.diffusion.unet.down_modules[0].training
    assert all(p.grad is None for p in policy.parameters())
    policy.eval()


def test_determinism_and_per_frame_generators(lowdim, eval_batch):
    adapter = make_adapter(lowdim[1])
    a = adapter.denoise_from(eval_batch, 0.2, _gen(11))
    torch.testing.assert_close(a, adapter.denoise_from(eval_batch, 0.2, _gen(11)), rtol=0, atol=0)
    assert not torch.allclose(a, adapter.denoise_from(eval_batch, 0.2, _gen(12)))
    # One generator per row: a frame's result does not depend on its batch-mates.
    gens = [_gen(100 + i) for i in range(100)]
    full = adapter.action_disagreement(eval_batch, 0.2, gens)
    rows = [3, 50, 97]
    sub = {k: v[rows] for k, v in eval_batch.items()}
    part = adapter.action_disagreement(sub, 0.2, [_gen(100 + i) for i in rows])
    torch.testing.assert_close(part, full[rows], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="one generator per batch element"):
        adapter.denoise_from(eval_batch, 0.2, gens[:5])


def test_low_noise_is_near_label_pure_noise_is_far(lowdim, eval_batch, trained):
    untrained = make_adapter(lowdim[1])
    near = untrained.action_disagreement(eval_batch, 1 / 100, _gen(0))
    far = untrained.action_disagreement(eval_batch, 1.0, _gen(0))
    assert far.mean() > 10 * near.mean()
    assert near.max() < 0.1  # t=0 keeps ~99% of the signal: even an untrained net cannot move it far
    assert make_adapter(trained).action_disagreement(eval_batch, 1 / 100, _gen(0)).mean() < 0.03


def test_disagreement_is_high_on_flipped_labels(trained, eval_batch):
    adapter = make_adapter(trained)
    normal = adapter.action_disagreement(eval_batch, 0.2, _gen(0))
    flipped_batch = dict(eval_batch, action=-eval_batch["action"])
    flipped = adapter.action_disagreement(flipped_batch, 0.2, _gen(0))
    assert flipped.mean() > 2 * normal.mean()  # seeds 0-2 give 2.6-3.0x
    assert flipped.mean() - normal.mean() > 0.1
    # Per frame, too: most flipped frames score above the normal frames' median.
    assert (flipped > normal.median()).float().mean() > 0.9


def test_chunk_disagreement_masks_padding_and_normalises():
    label = torch.zeros(2, 4, 2)
    pred = torch.full((2, 4, 2), 0.5)
    pad = torch.tensor([[False] * 4, [False, False, True, True]])
    pred[1, 2:] = 100.0  # padded steps carry no label information
    d = chunk_disagreement(pred, label, pad)
    torch.testing.assert_close(d, torch.tensor([0.5, 0.5]))  # RMS: same per-element error, same score
    torch.testing.assert_close(chunk_disagreement(pred[:1], label[:1]), torch.tensor([0.5]))
    with pytest.raises(ValueError, match="action_is_pad"):
        chunk_disagreement(pred, label, pad[:, :3])


def test_uses_action_is_pad_from_the_batch(lowdim, eval_batch):
    adapter = make_adapter(lowdim[1])
    assert eval_batch["action_is_pad"].any()  # episode starts pad the t=-1 action
    with_pad = adapter.action_disagreement(eval_batch, 0.2, _gen(0))
    no_pad = adapter.action_disagreement(
        {k: v for k, v in eval_batch.items() if k != "action_is_pad"}, 0.2, _gen(0)
    )
    padded_rows = eval_batch["action_is_pad"].any(1)
    assert torch.equal(with_pad[~padded_rows], no_pad[~padded_rows])
    assert not torch.allclose(with_pad[padded_rows], no_pad[padded_rows])


# ----------------------------------------------------------------------------------------------------------
# errors and dispatch
# ----------------------------------------------------------------------------------------------------------
def test_make_adapter_rejects_unsupported_policies(lowdim):
    with pytest.raises(TypeError, match="supported policy types: diffusion"):
        make_adapter(nn.Linear(2, 2))
    with pytest.raises(TypeError, match="DiffusionPolicy"):
        DiffusionAdapter(nn.Linear(2, 2))
    assert make_adapter(_Wrapper(_Wrapper(lowdim[1]))).policy is lowdim[1]


def test_bad_batches_get_clear_errors(lowdim, eval_batch):
    adapter = make_adapter(lowdim[1])
    no_action = {k: v for k, v in eval_batch.items() if k != "action"}
    adapter.encode(no_action)  # the latent does not need the label
    with pytest.raises(KeyError, match="delta_timestamps"):
        adapter.action_disagreement(no_action, 0.2)
    with pytest.raises(ValueError, match=r"horizon"):
        adapter.denoise_from(dict(eval_batch, action=eval_batch["action"][:, :4]), 0.2)
    with pytest.raises(ValueError, match="n_obs_steps"):
        adapter.encode(dict(eval_batch, **{"observation.state": eval_batch["observation.state"][:, :1]}))
    with pytest.raises(KeyError, match="observation.environment_state"):
        adapter.encode({k: v for k, v in eval_batch.items() if k != "observation.environment_state"})


# ----------------------------------------------------------------------------------------------------------
# encode_frames
# ----------------------------------------------------------------------------------------------------------
def test_encode_frames_order_shards_and_seeds(lowdim):
    ds, policy, pre = lowdim
    adapter = make_adapter(policy)
    indices = np.random.default_rng(0).permutation(len(ds))[:70]
    out = encode_frames(adapter, ds, indices, preprocessor=pre, batch_size=32, level=0.2, generator_seed=5)
    assert out["latents"].shape == (70, 20) and out["latents"].dtype == np.float32
    assert out["disagreement"].shape == (70,) and out["disagreement"].dtype == np.float32
    np.testing.assert_array_equal(out["indices"], indices)
    # Rows follow `indices`: compare with a direct encode of the frames in that order.
    direct = adapter.encode(_batch(ds, pre, indices[:10])).numpy()
    np.testing.assert_allclose(out["latents"][:10], direct, rtol=0, atol=1e-6)
    # Sharded runs (other batch size) gather into the same arrays, disagreement included.
    lat, dis = np.full_like(out["latents"], np.nan), np.full_like(out["disagreement"], np.nan)
    for rank in range(3):
        part = encode_frames(
            adapter, ds, indices, preprocessor=pre, batch_size=9, level=0.2, generator_seed=5, shard=(rank, 3)
        )
        np.testing.assert_array_equal(part["positions"], np.arange(rank, 70, 3))
        np.testing.assert_array_equal(part["indices"], indices[rank::3])
        lat[part["positions"]], dis[part["positions"]] = part["latents"], part["disagreement"]
    np.testing.assert_allclose(lat, out["latents"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(dis, out["disagreement"], rtol=1e-5, atol=1e-6)
    again = encode_frames(
        adapter, ds, indices[:20], preprocessor=pre, batch_size=64, level=0.2, generator_seed=5
    )
    np.testing.assert_allclose(again["disagreement"], out["disagreement"][:20], rtol=1e-5, atol=1e-6)
    other = encode_frames(adapter, ds, indices[:20], preprocessor=pre, level=0.2, generator_seed=6)
    assert not np.allclose(other["disagreement"], out["disagreement"][:20])
    assert "disagreement" not in encode_frames(adapter, ds, indices[:3], preprocessor=pre)


def test_encode_frames_rejects_bad_arguments(lowdim):
    ds, policy, pre = lowdim
    adapter = make_adapter(policy)
    with pytest.raises(IndexError):  # the dataset's own range check
        encode_frames(adapter, ds, [0, len(ds)], preprocessor=pre)
    with pytest.raises(ValueError, match="1-D"):
        encode_frames(adapter, ds, [[0, 1]], preprocessor=pre)
    with pytest.raises(ValueError, match="shard"):
        encode_frames(adapter, ds, [0, 1], preprocessor=pre, shard=(3, 3))
    with pytest.raises(ValueError, match="level"):
        encode_frames(adapter, ds, [0, 1], preprocessor=pre, level=2.0)
    empty = encode_frames(adapter, ds, np.array([], dtype=np.int64), preprocessor=pre, level=0.2)
    assert empty["latents"].shape == (0, 20) and empty["disagreement"].shape == (0,)


def test_encode_frames_uses_the_in_memory_window_fast_path(lowdim):
    """The team's InMemoryWindowDataset (vectorised ``get_batch``) gives the same rows as LeRobotDataset."""
    from lerobot_anchors.data.windows import InMemoryWindowDataset

    ds, policy, pre = lowdim
    adapter = make_adapter(policy)
    windows = InMemoryWindowDataset(ds, progress=False)
    indices = np.arange(len(ds))[::-7]
    ref = encode_frames(adapter, ds, indices, preprocessor=pre, batch_size=16, level=0.2)
    fast = encode_frames(adapter, windows, indices, preprocessor=pre, batch_size=16, level=0.2)
    np.testing.assert_allclose(fast["latents"], ref["latents"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast["disagreement"], ref["disagreement"], rtol=1e-5, atol=1e-6)
