"""The `PolicyAdapter` protocol and the pieces every adapter shares.

Adapters are the only code that touches a policy's internals. The miner needs two things from a policy
(paper §4, Appendix B.1): the observation latent the action head conditions on (Steps 1 and 3) and the
"noise the label, denoise it back" action disagreement (Step 2). Both are expressed here in terms that hold
for the diffusion family (DDPM/DDIM timesteps) *and* for flow matching (pi0, pi0.5, SmolVLA: time t in
[0, 1], t=1 is noise), so those adapters can be added without changing any caller:

* ``level`` is a fraction of the noise schedule in (0, 1]: diffusion starts at timestep
  ``round(level * num_train_timesteps)``, flow matching at time ``t0 = level``. ``level = 1.0`` always means
  "sample from pure noise", i.e. the policy's ordinary inference distribution.
* Batches are LeRobot-preprocessed (normalised, on the policy's device) with delta-timestamp windows, and
  all outputs live in the *normalised* action space, so disagreement is comparable across action dims.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn

ACTION_KEY = "action"
ACTION_PAD_KEY = "action_is_pad"

#: One generator for the whole batch, or one per batch element (makes a frame's noise independent of
#: which other frames share its batch: see :func:`lerobot_anchors.adapters.encode.encode_frames`).
GeneratorLike = torch.Generator | Sequence[torch.Generator] | None


@runtime_checkable
class PolicyAdapter(Protocol):
    """What the anchor miner and the trainer may ask of a policy.

    Implementations must run the latent and the disagreement in eval mode under ``torch.inference_mode()``
    (``loss_per_sample`` keeps the mode and gradients) and leave the policy exactly as they found it (training flags, scheduler state, RNG-free unless a generator is given).
    Optional fast path used by ``encode_frames`` when present:
    ``encode_and_disagreement(batch, level, generator, steps=None) -> (latents, disagreement)`` (one
    observation pass). ``steps`` (keyword) is only passed when the user set
    ``--continual.miner.disagreement_steps``, so adapters written before it keep working by default.
    """

    policy: nn.Module

    @property
    def device(self) -> torch.device:
        """Device of the policy's parameters (batches must be, or are moved, there)."""
        ...

    @property
    def latent_dim(self) -> int:
        """D of :meth:`encode`'s output."""
        ...

    @property
    def num_obs_features(self) -> int:
        """Features per observation step (``latent_dim = n_obs_steps * num_obs_features`` for diffusion)."""
        ...

    @property
    def horizon(self) -> int:
        """Length H of the action chunk the policy denoises."""
        ...

    @property
    def action_dim(self) -> int:
        """A, the action size of the (unpadded) chunk."""
        ...

    def encode(self, batch: dict) -> Tensor:
        """(B, D) float observation latent the action head conditions on."""
        ...

    def denoise_from(self, batch: dict, level: float, generator: GeneratorLike = None) -> Tensor:
        """(B, H, A) chunk obtained by noising ``batch["action"]`` to ``level`` and denoising to t=0."""
        ...

    def action_disagreement(
        self, batch: dict, level: float, generator: GeneratorLike = None, *, steps: int | None = None
    ) -> Tensor:
        """(B,) distance between :meth:`denoise_from` and the label chunk (see :func:`chunk_disagreement`),
        over the whole chunk or, with ``steps=k``, over the ``k`` steps from the current frame's action
        (:meth:`AdapterBase.disagreement_window`)."""
        ...

    def loss_per_sample(self, batch: dict, generator: GeneratorLike = None) -> Tensor:
        """(B,) training loss per frame, noise fixed by ``generator`` (MIR, GSS); gradients flow, random
        augmentations off (:func:`deterministic_augmentations`), the policy's train/eval mode otherwise kept."""
        ...


def bind_policy(adapter: object, policy: nn.Module, cls: type) -> nn.Module:
    """The unwrapped ``policy`` if it is a ``cls``; a TypeError pointing at ``make_adapter`` otherwise."""
    policy = unwrap_policy(policy)
    if not isinstance(policy, cls):
        raise TypeError(
            f"{type(adapter).__name__} needs a lerobot {cls.__name__}, got {type(policy).__name__}; use "
            "lerobot_anchors.adapters.make_adapter(policy) to pick the adapter for other policy types"
        )
    return policy


def unwrap_policy(policy: nn.Module) -> nn.Module:
    """Strip accelerate/DDP (``.module``) and ``torch.compile`` (``._orig_mod``) wrappers.

    Why: the trainer hands over whatever ``accelerator.prepare`` returned; the adapter needs the LeRobot
    policy object itself to reach ``policy.diffusion`` and friends.
    """
    seen: set[int] = set()
    while id(policy) not in seen:
        seen.add(id(policy))
        inner = getattr(policy, "module", None)
        if isinstance(inner, nn.Module):
            policy = inner
            continue
        inner = getattr(policy, "_orig_mod", None)
        if isinstance(inner, nn.Module):
            policy = inner
    return policy


def check_level(level: float) -> float:
    """Validate a noise level; return it as a float.

    Why a fraction and not a timestep: the same number then means "how much of the schedule" for diffusion
    (step ``level * T``) and for flow matching (time ``level``), so configs carry over between policy types.
    """
    try:
        value = float(level)
    except (TypeError, ValueError) as err:
        raise TypeError(f"`level` must be a float in (0, 1], got {level!r}") from err
    if not math.isfinite(value) or not (0.0 < value <= 1.0):
        raise ValueError(
            f"`level` must be in (0, 1] (a fraction of the noise schedule; the paper's step 20 of 100 is "
            f"level=0.2, and 1.0 means sampling from pure noise), got {level!r}"
        )
    return value


def randn(shape: Sequence[int], generator: GeneratorLike, device: torch.device, dtype: torch.dtype) -> Tensor:
    """Standard normal noise drawn from ``generator`` (one, a list with one per row, or None).

    Noise is drawn on the generator's device and moved, so a CPU generator gives the same numbers whether
    the policy runs on CPU or GPU (this mirrors ``diffusers.utils.torch_utils.randn_tensor``, which the
    DDPM scheduler uses for its per-step noise).
    """
    shape = tuple(int(s) for s in shape)
    if generator is None:
        return torch.randn(shape, device=device, dtype=dtype)
    if isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype).to(device)
    generators = list(generator)
    if len(generators) != shape[0]:
        raise ValueError(
            f"`generator` is a list of {len(generators)} generators but the batch has {shape[0]} rows: "
            "pass one generator per batch element, or a single torch.Generator"
        )
    rows = [torch.randn((1, *shape[1:]), generator=g, device=g.device, dtype=dtype) for g in generators]
    return torch.cat(rows).to(device)


def scheduler_generator(generator: GeneratorLike) -> torch.Generator | list[torch.Generator] | None:
    """Form that diffusers' ``randn_tensor`` accepts (a list of length one is treated as a single one)."""
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    return list(generator)


def chunk_disagreement(
    pred: Tensor, label: Tensor, action_is_pad: Tensor | None = None, window: slice | None = None
) -> Tensor:
    """Per-frame distance between a predicted and a label action chunk, both (B, H, A).

    Definition (kept identical across adapters so thresholds are comparable):
    ``d = sqrt( sum_{valid h, a} (pred - label)^2 / (n_valid_steps * A) )``, i.e. the paper's
    ``||â - a||_2`` over the non-padded steps divided by ``sqrt(#valid elements)`` (an RMS error).

    Why normalise: frames near an episode's end have copy-padded action steps (``action_is_pad``) that
    carry no label information; dividing by the number of valid elements keeps those frames on the same
    scale as full-window ones. For unpadded frames it is the paper's L2 times the constant
    ``1/sqrt(H*A)``, which leaves the μ+2σ / top-share selection of Step 2 unchanged. A frame whose
    whole chunk is padded (cannot happen with LeRobot windows, whose current step is always valid) gets 0.

    ``window`` (a slice of chunk steps, e.g. from :meth:`AdapterBase.disagreement_window`) restricts the
    distance to those steps, with the same normalisation over the valid steps inside it. Why: when an
    episode is short compared with the chunk, every frame's full chunk reaches into the part of the task
    that differs between old and new tasks, so step 2 cannot tell the shared part from the conflicting
    one; comparing only the first steps from the current frame localises the disagreement in time.
    """
    if pred.shape != label.shape or pred.ndim != 3:
        raise ValueError(
            f"pred and label must both be (B, H, A), got {tuple(pred.shape)} and {tuple(label.shape)}"
        )
    if window is not None:
        if not isinstance(window, slice):
            raise TypeError(f"`window` must be a slice of chunk steps or None, got {window!r}")
        if len(range(pred.shape[1])[window]) == 0:
            raise ValueError(f"`window`={window} selects no step of a chunk of {pred.shape[1]} steps")
        pred, label = pred[:, window], label[:, window]
        if action_is_pad is not None and action_is_pad.ndim == 2:
            action_is_pad = action_is_pad[:, window]
    sq = (pred.float() - label.float()).pow(2).sum(dim=-1)  # (B, H)
    if action_is_pad is None:
        valid = torch.ones_like(sq, dtype=torch.bool)
    else:
        if action_is_pad.shape != sq.shape:
            raise ValueError(
                f"`action_is_pad` must be (B, H) = {tuple(sq.shape)} to match the action chunk, "
                f"got {tuple(action_is_pad.shape)}"
            )
        valid = ~action_is_pad.to(device=sq.device, dtype=torch.bool)
    n_elem = valid.sum(dim=1).to(sq.dtype) * pred.shape[-1]
    return torch.sqrt((sq * valid).sum(dim=1) / n_elem.clamp_min(1.0))


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Put ``module`` in eval mode, and restore every submodule's own training flag afterwards.

    Why per submodule: trainers sometimes keep parts frozen in eval mode (e.g. a vision backbone) while the
    rest trains; ``module.train(previous)`` alone would flip those too.
    """
    flags = [(m, m.training) for m in module.modules()]
    module.eval()
    try:
        yield
    finally:
        for m, was_training in flags:
            m.training = was_training


@contextlib.contextmanager
def deterministic_augmentations(module: nn.Module, augmenters: Sequence[nn.Module] = ()) -> Iterator[None]:
    """Switch ``module``'s random augmentations and dropout to their eval behaviour; keep everything else.

    Why: MIR scores a candidate frame by the change of its loss across a virtual update, and GSS compares
    per-frame gradients. In train mode an image policy draws a new random crop (and dropout masks) on
    every pass, so the "before" and "after" losses of one frame were computed on different inputs; the
    difference then measures the augmentation, not the interference. Inside this context:

    * every ``augmenters`` module gets ``training = False`` on *that module only* (e.g. diffusion's
      ``DiffusionRgbEncoder``, whose own flag chooses RandomCrop vs CenterCrop), so its sub-modules keep
      their mode (a train-mode BatchNorm still normalises with batch statistics, as in training);
    * every dropout layer (``nn.Dropout*``) behaves as in eval (identity);
    * BatchNorm running statistics updated by a train-mode pass are put back afterwards: a scoring pass
      is not a training step.

    Gradients are untouched (no ``no_grad``), so GSS can still back-propagate the loss computed inside.
    """
    chosen = {id(m): m for m in augmenters}
    for m in module.modules():
        if isinstance(m, nn.modules.dropout._DropoutNd):
            chosen[id(m)] = m
    flags = [(m, m.training) for m in chosen.values()]
    bn_stats = [
        (m, {k: v.detach().clone() for k, v in m.named_buffers(recurse=False) if v is not None})
        for m in module.modules()
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training and m.track_running_stats
    ]
    for m, _ in flags:
        m.training = False
    try:
        yield
    finally:
        for m, was_training in flags:
            m.training = was_training
        with torch.no_grad():
            for m, buffers in bn_stats:
                for name, value in buffers.items():
                    getattr(m, name).copy_(value)


class AdapterBase(ABC):
    """Shared plumbing for concrete adapters: device handling, label checks, the disagreement metric."""

    policy: nn.Module

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.policy.parameters()).dtype

    @property
    @abstractmethod
    def latent_dim(self) -> int: ...

    @property
    @abstractmethod
    def num_obs_features(self) -> int: ...

    @property
    @abstractmethod
    def horizon(self) -> int: ...

    @property
    @abstractmethod
    def action_dim(self) -> int: ...

    @abstractmethod
    def encode(self, batch: dict) -> Tensor: ...

    @abstractmethod
    def denoise_from(self, batch: dict, level: float, generator: GeneratorLike = None) -> Tensor: ...

    @property
    def first_action_step(self) -> int:
        """Index, in the predicted chunk, of the action taken at the current frame.

        0 for policies whose chunk starts at the current frame (pi0, SmolVLA); diffusion's chunk starts
        ``n_obs_steps - 1`` frames in the past (LeRobot executes ``chunk[n_obs_steps - 1:][:n_action_steps]``).
        """
        return 0

    def disagreement_window(self, steps: int | None) -> slice | None:
        """Chunk steps the disagreement compares: None / 0 = the whole chunk (the paper's ``||â - a||``),
        ``k >= 1`` = the ``k`` steps from the current frame's action (:attr:`first_action_step`), clipped to
        the chunk's end.

        Why from the current frame: the steps before it are already executed (and padded at an episode's
        start), the near future is the part the new task can share with an old one (the approach to a
        grasp), the far end of the chunk is where goal-dependent motion differs (e.g. the carry after it).
        """
        if steps is None or steps == 0:
            return None
        if isinstance(steps, bool) or int(steps) != steps or steps < 0:
            raise ValueError(
                f"disagreement steps={steps!r} must be a whole number >= 0 (0 = the whole chunk); set it with "
                "--continual.miner.disagreement_steps"
            )
        start = self.first_action_step
        return slice(start, min(self.horizon, start + int(steps)))

    def action_disagreement(
        self, batch: dict, level: float, generator: GeneratorLike = None, *, steps: int | None = None
    ) -> Tensor:
        """(B,) :func:`chunk_disagreement` between the denoised chunk and ``batch["action"]`` (over
        :meth:`disagreement_window` of ``steps``)."""
        window = self.disagreement_window(steps)
        with torch.inference_mode():
            return self._disagreement(self.denoise_from(batch, level, generator=generator), batch, window)

    def encode_and_disagreement(
        self, batch: dict, level: float, generator: GeneratorLike = None, *, steps: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Both outputs at once; adapters override this to encode the observation only once."""
        return self.encode(batch), self.action_disagreement(batch, level, generator=generator, steps=steps)

    def _disagreement(self, pred: Tensor, batch: dict, window: slice | None = None) -> Tensor:
        label = self._label_chunk(batch)
        pad = batch.get(ACTION_PAD_KEY)
        if pad is not None:
            pad = pad.to(pred.device)
        return chunk_disagreement(pred, label, pad, window)

    # ----- helpers for subclasses -----
    def _to_device(self, batch: dict) -> dict:
        """Shallow copy of ``batch`` with tensors on the policy's device (no copy if already there)."""
        device = self.device
        return {
            k: v.to(device) if isinstance(v, Tensor) and v.device != device else v for k, v in batch.items()
        }

    def _label_chunk(self, batch: dict) -> Tensor:
        """The normalised ground-truth chunk ``batch["action"]`` as (B, H, A), validated."""
        if ACTION_KEY not in batch:
            raise KeyError(
                f"batch has no '{ACTION_KEY}': denoise_from/action_disagreement need the (normalised) label "
                "chunk; build the dataset with the policy's delta_timestamps "
                "(lerobot.datasets.factory.resolve_delta_timestamps) and run the preprocessor"
            )
        action = batch[ACTION_KEY]
        expected = (self.horizon, self.action_dim)
        if action.ndim != 3 or tuple(action.shape[1:]) != expected:
            raise ValueError(
                f"batch['{ACTION_KEY}'] must be (B, {expected[0]}, {expected[1]}) (horizon, action_dim), got "
                f"{tuple(action.shape)}: load the dataset with delta_timestamps from "
                "resolve_delta_timestamps(policy.config, ds_meta)"
            )
        return action.to(device=self.device, dtype=self.dtype)
