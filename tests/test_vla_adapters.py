"""Adapters for the flow-matching VLAs (pi0, pi0.5, SmolVLA) against real, tiny, offline LeRobot policies.

Integration tier (the module builds and trains three real VLAs). Every test is independent of the global
RNG state other tests leave: the policies are built under ``torch.manual_seed``, trained with seeded
generators (``vla_helpers.train_briefly``) and every disagreement draws from per-frame generators.

Skipped where LeRobot's VLA dependencies (the ``[vla]`` extra: transformers, num2words, scipy) are absent.
Tiny configs, local tokenizers and the pi0/pi0.5 size patches live in ``tests/vla_helpers.py``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("num2words")
pytest.importorskip("scipy")

import vla_helpers as H  # noqa: E402

from lerobot_anchors.adapters import (  # noqa: E402
    ADAPTERS,
    DEFAULT_DISAGREEMENT_THRESHOLD,
    PolicyAdapter,
    adapter_dependency_error,
    encode_frames,
    make_adapter,
)
from lerobot_anchors.adapters.base import randn  # noqa: E402
from lerobot_anchors.adapters.flow import FlowMatchingAdapter  # noqa: E402

torch.set_num_threads(1)

# Integration: three real tiny VLAs (transformers' Gemma / SmolVLM) built, preprocessed and trained per module.
pytestmark = pytest.mark.integration

POLICY_TYPES = ("pi0", "pi05", "smolvla")
REPO = "local/vla_tiny"
TOKENS, TOKEN_MASK = "observation.language.tokens", "observation.language.attention_mask"


def _gens(n: int, offset: int = 0) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(offset + i) for i in range(n)]


def _tensors(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}


def _rows(batch: dict, rows) -> dict:
    return {k: v[rows] for k, v in batch.items()}


# ----------------------------------------------------------------------------------------------------------
# fixtures
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("vla_assets")


@pytest.fixture(scope="module")
def vla_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("vla") / "ds"
    H.write_camera_dataset(root, REPO, episodes_per_task=2, length=16)
    return root


@pytest.fixture(scope="module", params=POLICY_TYPES)
def vla(request, vla_root, assets):
    """(policy_type, dataset, untrained tiny policy, preprocessor, all 64 frames preprocessed)."""
    ds, policy, pre = H.load(vla_root, REPO, request.param, assets)
    full = _tensors(H.preprocess(ds, pre, range(len(ds))))
    return request.param, ds, policy, pre, full


@pytest.fixture(scope="module")
def trained(vla):
    """A copy of the policy after 40 Adam steps on the whole dataset (5-10 s each on one busy core).

    Seeded inside ``train_briefly`` (rows and the policy's noise/time draws): the same policy whichever
    tests ran before. 40 steps, not 20: after 20 the policy reads the task for most training seeds but not
    all (pi0.5, 1 of 8 seeds: flipped/normal 1.5x, 89 % of flipped frames above the normal median).
    """
    _, _, policy, _, full = vla
    return H.train_briefly(copy.deepcopy(policy), full, steps=40, lr=5e-3, seed=0)


# ----------------------------------------------------------------------------------------------------------
# dispatch, defaults, errors
# ----------------------------------------------------------------------------------------------------------
def test_registry_defaults_and_dependencies():
    for name in POLICY_TYPES:
        assert name in ADAPTERS
        assert DEFAULT_DISAGREEMENT_THRESHOLD[name] == "top_share"  # the paper's VLA setting
        assert adapter_dependency_error(name) is None  # this venv has the [vla] extra
    assert DEFAULT_DISAGREEMENT_THRESHOLD["diffusion"] == "heldout"
    assert set(DEFAULT_DISAGREEMENT_THRESHOLD) == set(ADAPTERS)
    assert "supported policy types: diffusion, pi0, pi05, smolvla" in adapter_dependency_error("act")


def test_make_adapter_picks_the_flow_adapter(vla):
    policy_type, _, policy, _, _ = vla
    adapter = make_adapter(policy)
    assert isinstance(adapter, FlowMatchingAdapter) and isinstance(adapter, PolicyAdapter)
    assert adapter.policy_type == policy_type == policy.name
    assert (adapter.horizon, adapter.action_dim, adapter.max_action_dim) == (H.CHUNK, 2, H.MAX_DIM)
    assert adapter.device == torch.device("cpu")
    others = [ADAPTERS[t] for t in POLICY_TYPES if t != policy_type]
    for path in others:
        module, cls = path.split(":")
        with pytest.raises(TypeError, match="make_adapter"):
            getattr(__import__(module, fromlist=[cls]), cls)(policy)


def test_bad_batches_get_clear_errors(vla):
    _, _, policy, _, full = vla
    adapter = make_adapter(policy)
    batch = _rows(full, slice(0, 4))
    with pytest.raises(KeyError, match="preprocessor"):
        adapter.encode({k: v for k, v in batch.items() if k != TOKENS})
    with pytest.raises(KeyError, match=H.IMAGE_KEY):
        adapter.encode({k: v for k, v in batch.items() if k != H.IMAGE_KEY})
    adapter.encode({k: v for k, v in batch.items() if k != "action"})  # the latent needs no label
    with pytest.raises(KeyError, match="delta_timestamps"):
        adapter.action_disagreement({k: v for k, v in batch.items() if k != "action"}, 0.2)
    with pytest.raises(ValueError, match="horizon"):
        adapter.denoise_from(dict(batch, action=batch["action"][:, :3]), 0.2)
    with pytest.raises(ValueError, match="level"):
        adapter.denoise_from(batch, 0.0)


# ----------------------------------------------------------------------------------------------------------
# encode
# ----------------------------------------------------------------------------------------------------------
def test_latent_shape_layout_and_batch_size_determinism(vla):
    policy_type, _, policy, _, full = vla
    adapter = make_adapter(policy)
    z = adapter.encode(full)
    names = [name for name, _, _ in adapter.latent_layout]
    assert names == ["camera0", "language"] + ([] if policy_type == "pi05" else ["state"])
    assert z.shape == (64, adapter.latent_dim) and z.dtype == torch.float32 and z.device.type == "cpu"
    assert adapter.latent_dim == 64 * len(names) == adapter.num_obs_features
    # A frame's latent does not depend on the batch it is encoded in.
    rows = [0, 17, 40, 63]
    torch.testing.assert_close(adapter.encode(_rows(full, rows)), z[rows], rtol=0, atol=1e-6)
    torch.testing.assert_close(adapter.encode(_rows(full, slice(5, 6))), z[5:6], rtol=0, atol=1e-6)
    # Both tasks' instructions are in the latent (and, for pi0.5, the discretised state).
    lang = {name: (a, b) for name, a, b in adapter.latent_layout}["language"]
    first, second = full["task_index"] == 0, full["task_index"] == 1
    assert not torch.allclose(z[first][0, slice(*lang)], z[second][0, slice(*lang)])


def test_latent_blocks_are_masked_means_of_the_prefix(vla):
    """Independent re-computation from the policy's embedding layers, and padding-token invariance."""
    policy_type, _, policy, _, full = vla
    adapter = make_adapter(policy)
    batch = _rows(full, slice(0, 6))
    z = adapter.encode(batch)
    blocks = {name: z[:, a:b] for name, a, b in adapter.latent_layout}
    m = policy.model
    tokens, mask = batch[TOKENS], batch[TOKEN_MASK]
    with torch.no_grad():
        if policy_type == "smolvla":
            emb = m.vlm_with_expert.embed_language_tokens(tokens) * math.sqrt(adapter.token_dim)
        else:
            emb = m.paligemma_with_expert.embed_language_tokens(tokens)
        w = mask.float().unsqueeze(-1)
        torch.testing.assert_close(blocks["language"], (emb * w).sum(1) / w.sum(1), rtol=1e-5, atol=1e-6)
        if policy_type != "pi05":
            state = torch.nn.functional.pad(batch["observation.state"].reshape(6, -1), (0, H.MAX_DIM - 4))
            torch.testing.assert_close(blocks["state"], m.state_proj(state), rtol=1e-5, atol=1e-6)
    # Extra padding tokens (mask False) change neither the language mean nor anything else.
    padded = dict(
        batch,
        **{
            TOKENS: torch.cat([tokens, torch.zeros(6, 5, dtype=tokens.dtype)], 1),
            TOKEN_MASK: torch.cat([mask, torch.zeros(6, 5, dtype=mask.dtype)], 1),
        },
    )
    torch.testing.assert_close(adapter.encode(padded), z, rtol=1e-5, atol=1e-6)
    # Different pixels move the camera block only.
    flipped = adapter.encode(dict(batch, **{H.IMAGE_KEY: batch[H.IMAGE_KEY].flip(-1)}))
    cam = {name: (a, b) for name, a, b in adapter.latent_layout}["camera0"]
    assert not torch.allclose(flipped[:, slice(*cam)], blocks["camera0"])
    torch.testing.assert_close(flipped[:, cam[1] :], z[:, cam[1] :], rtol=0, atol=0)


# ----------------------------------------------------------------------------------------------------------
# denoise_from
# ----------------------------------------------------------------------------------------------------------
def test_level_one_equals_the_policys_own_sampling(vla):
    _, _, policy, _, full = vla
    adapter = make_adapter(policy)
    batch = _rows(full, slice(0, 64, 5))
    b = len(batch["action"])
    ours = adapter.denoise_from(batch, 1.0, _gens(b, 7))
    noise = randn((b, H.CHUNK, H.MAX_DIM), _gens(b, 7), adapter.device, torch.float32)
    ref = policy.predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-6)
    assert not torch.allclose(ours, adapter.denoise_from(batch, 1.0, _gens(b, 8)))
    assert adapter.euler_steps(1.0) == adapter.num_inference_steps == 10


def test_partial_denoise_matches_a_reference_loop(vla):
    """Independent re-implementation of lerobot-notes §3.3's verified snippet (own prefix + KV cache)."""
    import importlib

    policy_type, _, policy, _, full = vla
    adapter = make_adapter(policy)
    batch = _rows(full, slice(3, 64, 9))
    b, t0 = len(batch["action"]), 0.5
    ours = adapter.denoise_padded(batch, t0, _gens(b, 3))
    m = policy.model
    vla_utils = importlib.import_module("lerobot.policies.common.vla_utils")
    with torch.no_grad():
        tokens, masks = batch[TOKENS], batch[TOKEN_MASK]
        if policy_type == "smolvla":
            images, img_masks = policy.prepare_images(batch)
            state = policy.prepare_state(batch)
            pe, ppad, patt = m.embed_prefix(images, img_masks, tokens, masks, state=state)
            att = vla_utils.make_att_2d_masks(ppad, patt)
            backbone, extra = m.vlm_with_expert, {}
        else:
            images, img_masks = policy._preprocess_images(batch)
            pe, ppad, patt = m.embed_prefix(images, img_masks, tokens, masks)
            att = vla_utils.prepare_attention_masks_4d(vla_utils.make_att_2d_masks(ppad, patt))
            backbone = m.paligemma_with_expert
            extra = {"state": policy.prepare_state(batch)} if policy_type == "pi0" else {}
        _, kv = backbone.forward(
            attention_mask=att,
            position_ids=torch.cumsum(ppad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[pe, None],
            use_cache=True,
        )
        gen = _gens(b, 3)
        noise = torch.cat([torch.randn(1, H.CHUNK, H.MAX_DIM, generator=g) for g in gen])
        label = torch.nn.functional.pad(batch["action"], (0, H.MAX_DIM - 2))
        x, k = t0 * noise + (1 - t0) * label, 5  # ceil(0.5 * 10) steps of 0.1
        for i in range(k):
            t = torch.full((b,), t0 - i * t0 / k)
            x = x + (-t0 / k) * m.denoise_step(
                prefix_pad_masks=ppad, past_key_values=kv, x_t=x, timestep=t, **extra
            )
    torch.testing.assert_close(ours, x, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(adapter.denoise_from(batch, t0, _gens(b, 3)), ours[..., :2], rtol=0, atol=0)


def test_euler_steps_never_exceed_the_policy_step():
    class Steps(FlowMatchingAdapter):
        num_inference_steps = 10

        def __init__(self) -> None:  # only the schedule arithmetic is exercised
            pass

    s = Steps()
    assert [s.euler_steps(x) for x in (0.2, 0.25, 0.01, 0.5, 1.0)] == [2, 3, 1, 5, 10]


def test_disagreement_near_zero_at_tiny_level_and_high_for_flipped_labels(vla, trained):
    _, _, _, _, full = vla
    adapter = make_adapter(trained)
    near = adapter.action_disagreement(full, 0.01, _gens(64))
    far = adapter.action_disagreement(full, 1.0, _gens(64))
    # Margins, measured over 28 training seeds (pi0 8, pi0.5 12, SmolVLA 8; 40 steps): near.max 0.013-0.020,
    # far/near 18-32x, flipped/normal 4.0-7.8x, flipped frames above the normal median 100 % every time.
    assert near.shape == (64,) and near.max() < 0.05  # t0 = 0.01 keeps 99 % of the label
    assert far.mean() > 5 * near.mean()
    normal = adapter.action_disagreement(full, 0.2, _gens(64))
    flipped = adapter.action_disagreement(dict(full, action=-full["action"]), 0.2, _gens(64))
    # The flipped label is the other task's action: only a policy that reads the task pulls it back.
    assert flipped.mean() > 2 * normal.mean()
    assert (flipped > normal.median()).float().mean() > 0.9


def test_padding_dimensions_do_not_change_disagreement(vla):
    """The model's outputs in the max_action_dim padding are neither label nor prediction."""
    _, _, policy, _, full = vla
    batch = _rows(full, slice(0, 64, 4))
    base = copy.deepcopy(policy)
    with torch.no_grad():  # padded input dims no longer feed back into the real ones
        base.model.action_in_proj.weight[:, 2:] = 0.0
    loud = copy.deepcopy(base)
    with torch.no_grad():  # ... and the padded outputs become large
        loud.model.action_out_proj.weight[2:] = torch.randn_like(loud.model.action_out_proj.weight[2:]) * 10
        loud.model.action_out_proj.bias[2:] = 10.0
    quiet_adapter, loud_adapter = make_adapter(base), make_adapter(loud)
    b = len(batch["action"])
    quiet_pred = quiet_adapter.denoise_padded(batch, 0.5, _gens(b))
    loud_pred = loud_adapter.denoise_padded(batch, 0.5, _gens(b))
    assert (loud_pred[..., 2:] - quiet_pred[..., 2:]).abs().mean() > 1.0
    torch.testing.assert_close(loud_pred[..., :2], quiet_pred[..., :2], rtol=0, atol=1e-5)
    d_quiet = quiet_adapter.action_disagreement(batch, 0.5, _gens(b))
    d_loud = loud_adapter.action_disagreement(batch, 0.5, _gens(b))
    torch.testing.assert_close(d_loud, d_quiet, rtol=0, atol=1e-5)
    # A metric over all max_action_dim columns would have told them apart.
    label = torch.nn.functional.pad(batch["action"], (0, H.MAX_DIM - 2))
    assert not torch.allclose(
        (loud_pred - label).pow(2).mean((1, 2)), (quiet_pred - label).pow(2).mean((1, 2))
    )


def test_disagreement_is_rms_over_valid_steps_and_real_dims(vla):
    _, _, policy, _, full = vla
    adapter = make_adapter(policy)
    pad = full["action_is_pad"]
    assert pad.any()  # the last frames of each episode have copy-padded steps
    rows = torch.cat([torch.nonzero(pad.any(1)).flatten()[:4], torch.nonzero(~pad.any(1)).flatten()[:4]])
    batch = _rows(full, rows)
    pred = adapter.denoise_from(batch, 0.2, _gens(8))
    assert pred.shape == (8, H.CHUNK, 2)
    valid = (~batch["action_is_pad"]).unsqueeze(-1).float()
    rms = (((pred - batch["action"]).pow(2) * valid).sum((1, 2)) / (valid.sum((1, 2)) * 2)).sqrt()
    d = adapter.action_disagreement(batch, 0.2, _gens(8))
    torch.testing.assert_close(d, rms, rtol=1e-5, atol=1e-6)
    unmasked = (pred - batch["action"]).pow(2).mean((1, 2)).sqrt()
    assert not torch.allclose(d[:4], unmasked[:4])  # padded steps are left out ...
    torch.testing.assert_close(d[4:], unmasked[4:], rtol=1e-5, atol=1e-6)  # ... and only they


# ----------------------------------------------------------------------------------------------------------
# per-frame loss
# ----------------------------------------------------------------------------------------------------------
def test_loss_per_sample_is_reproducible_and_the_policys_loss(vla):
    policy_type, _, policy, _, full = vla
    adapter = make_adapter(policy)
    rows = torch.nonzero(~full["action_is_pad"].any(1)).flatten()[:8]  # no padded steps: versions agree
    batch = _rows(full, rows)
    policy.train()
    try:
        first = adapter.loss_per_sample(batch, _gens(8))
        second = adapter.loss_per_sample(batch, _gens(8))
        assert first.shape == (8,) and first.requires_grad
        torch.testing.assert_close(first, second, rtol=0, atol=0)
        assert not torch.allclose(first, adapter.loss_per_sample(batch, _gens(8, 100)))
        # Per-frame generators: a frame's loss does not depend on its batch-mates.
        torch.testing.assert_close(
            adapter.loss_per_sample(_rows(batch, [2, 5]), [_gens(8)[2], _gens(8)[5]]),
            first[[2, 5]],
            atol=1e-5,
            rtol=1e-5,
        )
        first.sum().backward()  # GSS needs gradients
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
        policy.zero_grad(set_to_none=True)
    finally:
        policy.eval()
    # The same number as the model's own loss with that noise and flow time (drawn in the same order).
    gens = _gens(8)
    noise = torch.cat([torch.randn(1, H.CHUNK, H.MAX_DIM, generator=g) for g in gens])
    times = adapter._flow_times(8, gens)
    assert ((times >= 0.001) & (times <= 1.0)).all()
    m = policy.model
    actions = torch.nn.functional.pad(batch["action"], (0, H.MAX_DIM - 2))
    with torch.no_grad():
        if policy_type == "smolvla":
            ref, _ = policy.forward(batch, noise=noise, time=times, reduction="none")
        else:
            images, img_masks = policy._preprocess_images(batch)
            args = [images, img_masks, batch[TOKENS], batch[TOKEN_MASK]]
            args += [policy.prepare_state(batch)] if policy_type == "pi0" else []
            ref = m.forward(*args, actions, noise, times)[:, :, :2].mean((1, 2))
        ours = adapter.loss_per_sample(batch, _gens(8))
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)


def test_adapter_leaves_the_policy_and_global_rng_untouched(vla):
    _, _, policy, _, full = vla
    adapter = make_adapter(policy)
    batch = _rows(full, slice(0, 8))
    policy.train()
    rng = torch.get_rng_state()
    try:
        adapter.encode(batch)
        adapter.action_disagreement(batch, 0.2, _gens(8))
        adapter.encode_and_disagreement(batch, 0.2, _gens(8))
        with torch.no_grad():
            adapter.loss_per_sample(batch, _gens(8))
        assert torch.equal(torch.get_rng_state(), rng)  # noise and flow times came from the generators
        assert policy.training
        for name in ("denoise_step", "embed_prefix", "sample_noise", "sample_time"):
            assert name not in policy.model.__dict__  # the per-call overrides are gone
        assert all(p.grad is None for p in policy.parameters())
    finally:
        policy.eval()


# ----------------------------------------------------------------------------------------------------------
# encode_frames (what the miner calls)
# ----------------------------------------------------------------------------------------------------------
def test_encode_frames_with_a_vla(vla):
    _, ds, policy, pre, full = vla
    adapter = make_adapter(policy)
    indices = np.random.default_rng(0).permutation(len(ds))[:24]
    out = encode_frames(adapter, ds, indices, preprocessor=pre, batch_size=10, level=0.2, generator_seed=1)
    assert out["latents"].shape == (24, adapter.latent_dim) and out["disagreement"].shape == (24,)
    np.testing.assert_allclose(
        out["latents"], adapter.encode(_rows(full, indices)).numpy(), rtol=0, atol=1e-5
    )
    again = encode_frames(
        adapter, ds, indices[:7], preprocessor=pre, batch_size=3, level=0.2, generator_seed=1
    )
    np.testing.assert_allclose(again["disagreement"], out["disagreement"][:7], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(again["latents"], out["latents"][:7], rtol=0, atol=1e-5)


def test_mir_and_gss_scores_run_and_repeat_with_a_vla(vla):
    """The baselines only use loss_per_sample: same seed, same choice; GSS gets unit-norm head gradients."""
    try:  # the baselines moved from train/baselines.py to samplers/strategies/
        from lerobot_anchors.samplers.strategies.gss import frame_gradients
        from lerobot_anchors.samplers.strategies.mir import mir_select
    except ImportError:
        from lerobot_anchors.train.baselines import frame_gradients, mir_select

    _, _, policy, _, full = vla
    policy = copy.deepcopy(policy)
    adapter = make_adapter(policy)
    current, candidates = _rows(full, slice(0, 8)), _rows(full, slice(32, 44))
    idx = np.arange(32, 44)
    policy.train()
    picks = []
    for _ in range(2):  # the virtual update's current-task loss is policy.forward: global-RNG noise
        torch.manual_seed(0)
        picks.append(mir_select(adapter, policy, current, candidates, idx, n_select=4, lr=0.1, seed=3))
    np.testing.assert_array_equal(picks[0], picks[1])
    assert len(picks[0]) == 4
    grads = frame_gradients(adapter, policy, lambda ix: _rows(full, torch.as_tensor(ix)), idx[:3], seed=0)
    assert grads.shape[0] == 3 and np.allclose(np.linalg.norm(grads, axis=1), 1.0, atol=1e-5)
    policy.eval()
