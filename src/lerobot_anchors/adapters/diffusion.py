"""Adapter for LeRobot's ``DiffusionPolicy`` (``lerobot.policies.diffusion``).

Observation latent: ``DiffusionModel._prepare_global_conditioning``, the flattened per-obs-step
concatenation of state, RGB-encoder features and environment state that the U-Net receives through FiLM.

Action disagreement (paper Appendix B.1, Step 2): the label chunk is noised with the policy's own forward
process to an intermediate timestep and denoised back with the policy's own scheduler (DDPM or DDIM) and
inference step count, on a *copy* of the scheduler so the policy's inference state is untouched.
"""

from __future__ import annotations

import copy
import logging

import torch
from torch import Tensor, nn

from .base import (
    AdapterBase,
    GeneratorLike,
    bind_policy,
    check_level,
    deterministic_augmentations,
    eval_mode,
    randn,
    scheduler_generator,
)

logger = logging.getLogger(__name__)

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGES = "observation.images"


class DiffusionAdapter(AdapterBase):
    """:class:`~lerobot_anchors.adapters.base.PolicyAdapter` for ``DiffusionPolicy``.

    Args:
        policy: a LeRobot ``DiffusionPolicy`` (wrappers with ``.module`` / ``._orig_mod`` are unwrapped).
    """

    def __init__(self, policy: nn.Module) -> None:
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        self.policy = policy = bind_policy(self, policy, DiffusionPolicy)
        self.model = policy.diffusion
        self.config = policy.config

    # ----- sizes -----
    @property
    def num_obs_features(self) -> int:
        cfg = self.config
        n = cfg.robot_state_feature.shape[0]
        if cfg.image_features:
            encoder = self.model.rgb_encoder
            feat = encoder[0].feature_dim if isinstance(encoder, nn.ModuleList) else encoder.feature_dim
            n += feat * len(cfg.image_features)
        if cfg.env_state_feature:
            n += cfg.env_state_feature.shape[0]
        return int(n)

    @property
    def latent_dim(self) -> int:
        return int(self.config.n_obs_steps * self.num_obs_features)

    @property
    def horizon(self) -> int:
        return int(self.config.horizon)

    @property
    def action_dim(self) -> int:
        return int(self.config.action_feature.shape[0])

    @property
    def num_train_timesteps(self) -> int:
        return int(self.model.noise_scheduler.config.num_train_timesteps)

    # ----- schedule -----
    def _inference_scheduler(self):
        """A copy of the policy's scheduler with its inference timesteps set (the policy's is not touched)."""
        scheduler = copy.deepcopy(self.model.noise_scheduler)
        scheduler.set_timesteps(self.model.num_inference_steps)
        return scheduler

    def denoise_timesteps(self, level: float) -> list[int]:
        """Timesteps the partial denoise visits for ``level``, first = the timestep the label is noised to.

        ``level < 1``: the inference timesteps (``scheduler.timesteps`` after ``set_timesteps(num_inference_
        steps)``) that are ``<= round(level * T)`` (capped at ``T - 1``). The label is noised to exactly the
        first of them, so noise level and schedule agree even when ``level * T`` is off the inference grid
        (DDIM, 10 steps, level 0.25 → ``[20, 10, 0]``). ``level == 1``: the full schedule from pure noise.
        """
        level = check_level(level)
        timesteps = [int(t) for t in self._inference_scheduler().timesteps]
        if level >= 1.0:
            return timesteps
        n_train = self.num_train_timesteps
        start = min(round(level * n_train), n_train - 1)
        chosen = [t for t in timesteps if t <= start]
        if not chosen:
            raise ValueError(
                f"`level`={level} asks to start at timestep {start}, below every inference timestep "
                f"{timesteps}; use level >= {min(timesteps) / n_train:g}"
            )
        return chosen

    # ----- batch handling -----
    def _prepare(self, batch: dict) -> dict:
        """Policy-internal batch: on device, obs with a time dim, cameras stacked as ``policy.forward`` does."""
        cfg = self.config
        if OBS_STATE not in batch:
            raise KeyError(
                f"batch has no '{OBS_STATE}': pass a LeRobot batch run through the policy's preprocessor "
                "(make_pre_post_processors)"
            )
        batch = self._to_device(batch)
        n_obs = cfg.n_obs_steps
        keys = [OBS_STATE] + ([OBS_ENV_STATE] if cfg.env_state_feature else [])
        for key in keys:
            if key not in batch:
                raise KeyError(f"batch has no '{key}', which this policy conditions on")
            if batch[key].ndim == 2 and n_obs == 1:
                batch[key] = batch[key].unsqueeze(1)
            if batch[key].ndim != 3 or batch[key].shape[1] != n_obs:
                raise ValueError(
                    f"batch['{key}'] must be (B, n_obs_steps={n_obs}, dim), got {tuple(batch[key].shape)}: "
                    "load the dataset with delta_timestamps from resolve_delta_timestamps(policy.config, meta)"
                )
        if cfg.image_features and OBS_IMAGES not in batch:
            images = []
            for key in cfg.image_features:
                if key not in batch:
                    raise KeyError(f"batch has no '{key}', a camera this policy conditions on")
                img = batch[key]
                if img.ndim == 4 and n_obs == 1:
                    img = img.unsqueeze(1)
                if img.ndim != 5 or img.shape[1] != n_obs:
                    raise ValueError(
                        f"batch['{key}'] must be (B, n_obs_steps={n_obs}, C, H, W), got {tuple(img.shape)}"
                    )
                images.append(img)
            batch[OBS_IMAGES] = torch.stack(images, dim=-4)
        return batch

    # ----- protocol -----
    def encode(self, batch: dict) -> Tensor:
        """(B, latent_dim) global conditioning of the U-Net, in eval mode (center crop, BN running stats)."""
        with eval_mode(self.policy), torch.inference_mode():
            return self.model._prepare_global_conditioning(self._prepare(batch))

    def denoise_from(self, batch: dict, level: float, generator: GeneratorLike = None) -> Tensor:
        """Noise ``batch["action"]`` to ``level`` of the schedule and denoise it to t=0 (B, H, A).

        ``level == 1`` starts from pure noise and runs the whole inference schedule: with the same generator
        this reproduces ``policy.diffusion.conditional_sample`` exactly. Otherwise the label chunk ``x0`` is
        noised with ``scheduler.add_noise(x0, eps, t0)``, ``t0 = denoise_timesteps(level)[0]``, and the
        scheduler steps from ``t0`` down to 0. ``generator`` draws ``eps`` first, then any per-step noise
        (DDPM), so results are deterministic for a fixed seed.
        """
        level = check_level(level)
        with eval_mode(self.policy), torch.inference_mode():
            prepared = self._prepare(batch)
            global_cond = self.model._prepare_global_conditioning(prepared)
            return self._denoise(prepared, global_cond, level, generator)

    @property
    def first_action_step(self) -> int:
        """The chunk starts ``n_obs_steps - 1`` frames before the current one (LeRobot's action window)."""
        return int(self.config.n_obs_steps) - 1

    def encode_and_disagreement(
        self, batch: dict, level: float, generator: GeneratorLike = None, *, steps: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """``(encode(batch), action_disagreement(batch, level, generator, steps=steps))`` with one
        observation encoding.

        Why: with cameras the ResNet pass dominates; the miner needs both outputs for the new task's frames.
        """
        level = check_level(level)
        window = self.disagreement_window(steps)
        with eval_mode(self.policy), torch.inference_mode():
            prepared = self._prepare(batch)
            global_cond = self.model._prepare_global_conditioning(prepared)
            pred = self._denoise(prepared, global_cond, level, generator)
            return global_cond, self._disagreement(pred, prepared, window)

    def loss_per_sample(self, batch: dict, generator: GeneratorLike = None) -> Tensor:
        """(B,) the training loss of each frame (DiffusionModel.compute_loss without the batch mean).

        Noise and timestep are drawn from ``generator`` (one per row for frame-wise determinism), so two
        calls with equally seeded generators score the same noised samples: what MIR needs to compare a
        frame's loss before and after a virtual update, and what GSS needs for per-frame gradients.
        Gradients flow (no inference mode); the policy's train/eval mode is left as it is, except that the
        random crop of the image encoders is replaced by their eval-mode center crop (and dropout is off,
        BatchNorm running stats are restored: :func:`~lerobot_anchors.adapters.base.deterministic_augmentations`),
        so two calls with equal generators score exactly the same inputs even in train mode.
        """
        with deterministic_augmentations(self.policy, self.augmentation_modules()):
            return self._loss_per_sample(batch, generator)

    def augmentation_modules(self) -> list[nn.Module]:
        """The modules whose own ``training`` flag switches on a random augmentation (RandomCrop)."""
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionRgbEncoder

        return [m for m in self.policy.modules() if isinstance(m, DiffusionRgbEncoder)]

    def _loss_per_sample(self, batch: dict, generator: GeneratorLike) -> Tensor:
        prepared = self._prepare(batch)
        global_cond = self.model._prepare_global_conditioning(prepared)
        trajectory = self._label_chunk(prepared)
        b = trajectory.shape[0]
        eps = randn(trajectory.shape, generator, self.device, trajectory.dtype)
        n_train = self.num_train_timesteps
        if generator is None:
            timesteps = torch.randint(0, n_train, (b,), device=self.device)
        else:
            gens = [generator] * b if isinstance(generator, torch.Generator) else list(generator)
            timesteps = torch.cat(
                [torch.randint(0, n_train, (1,), generator=g, device=g.device) for g in gens]
            )
            timesteps = timesteps.to(self.device)
        noisy = self.model.noise_scheduler.add_noise(trajectory, eps, timesteps)
        pred = self.model.unet(noisy, timesteps, global_cond=global_cond)
        target = eps if self.config.prediction_type == "epsilon" else trajectory
        loss = torch.nn.functional.mse_loss(pred, target, reduction="none")
        if self.config.do_mask_loss_for_padding and "action_is_pad" in prepared:
            mask = (~prepared["action_is_pad"]).unsqueeze(-1).to(loss.dtype)
            return (loss * mask).sum(dim=(1, 2)) / (mask.sum(dim=(1, 2)) * loss.shape[-1]).clamp_min(1)
        return loss.mean(dim=(1, 2))

    def _denoise(self, prepared: dict, global_cond: Tensor, level: float, generator: GeneratorLike) -> Tensor:
        timesteps = self.denoise_timesteps(level)
        scheduler = self._inference_scheduler()
        step_generator = scheduler_generator(generator)
        device, dtype = self.device, self.dtype
        batch_size = global_cond.shape[0]
        shape = (batch_size, self.horizon, self.action_dim)
        if level >= 1.0:
            sample = randn(shape, generator, device, dtype)
        else:
            label = self._label_chunk(prepared)
            if label.shape[0] != batch_size:
                raise ValueError(
                    f"batch['action'] has {label.shape[0]} rows but the observations have {batch_size}"
                )
            eps = randn(shape, generator, device, dtype)
            t0 = torch.full((batch_size,), timesteps[0], dtype=torch.long, device=device)
            sample = scheduler.add_noise(label, eps, t0)
        for t in timesteps:
            model_output = self.model.unet(
                sample,
                torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device),
                global_cond=global_cond,
            )
            sample = scheduler.step(model_output, t, sample, generator=step_generator).prev_sample
        return sample
