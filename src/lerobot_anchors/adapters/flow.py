"""Shared adapter logic for LeRobot's flow-matching VLAs: pi0, pi0.5 (``pi05``) and SmolVLA.

The three policies share one flow-matching scheme (openpi's; ``lerobot.policies.common.flow_matching``):
time ``t`` in [0, 1] with **t = 1 noise and t = 0 data**, ``x_t = t * noise + (1 - t) * a``, a network that
predicts the velocity ``v = noise - a``, and forward-Euler sampling from t = 1 to 0 in ``N`` steps. The
observation is a *prefix* of tokens (camera tokens, language tokens, and for SmolVLA a state token) whose
key/value cache is computed once; every Euler step runs only the action expert over the *suffix*
(``model.denoise_step``). Actions are zero-padded to ``config.max_action_dim`` inside the model.

Everything policy-specific lives in the small subclasses (:mod:`.pi0`, :mod:`.pi05`, :mod:`.smolvla`):
which LeRobot class they accept, the number of Euler steps, and how the prefix is laid out
(:meth:`FlowMatchingAdapter.prefix_segments`). The rest is here:

* **Prefix and KV cache from the policy's own code.** :meth:`FlowMatchingAdapter._run_prefix` calls the
  policy's ``predict_action_chunk`` (its image preprocessing, state padding, prefix embedding, attention
  masks, position ids, dtype handling and KV-cache forward, whatever the LeRobot version) and stops it at
  the first ``model.denoise_step`` call, keeping that call's arguments (prefix pad mask, KV cache, and for
  pi0 the padded state). Nothing is integrated by the policy; our own Euler loop then calls the policy's
  ``denoise_step`` with those arguments. So "t0 = 1" *is* the policy's sampling, and a partial denoise
  differs from it only in the start point, which is what the tests check (bit-exactly for t0 = 1).
* **Observation latent** (:meth:`FlowMatchingAdapter.encode`): the prefix embedding *before* the LLM
  backbone (``model.embed_prefix``'s output, the paper's VLA latent), pooled as **per-modality masked
  means, concatenated**: one mean per camera over that camera's image tokens, one mean over the valid
  (non-padding) language tokens, and the state token where the policy has one (SmolVLA's prefix state
  token; pi0's suffix state token ``state_proj(state)``, see :mod:`.pi0`). Why not one mean over all
  tokens: token counts are very unbalanced (a 224 px camera gives 256 SigLIP tokens, the instruction
  ~10-48, the state 1), so a single mean is ~90% image and the instruction, which is what tells tasks in
  one scene apart, or the state would barely move the latent. Per-modality means give each modality a
  fixed share of the L2 distance the miner uses, whatever the prompt length or padding. Why per camera:
  views carry different information (a wrist view averaged with a third-person view is neither). A
  camera whose tokens are all masked (a LeRobot "empty camera") contributes zeros. Returned as float32 on
  CPU; the layout is :attr:`FlowMatchingAdapter.latent_layout`.
* **Partial denoise** (:meth:`FlowMatchingAdapter.denoise_from`): ``x_t0 = t0 * noise + (1 - t0) * a``
  with ``a`` the normalised label chunk zero-padded to ``max_action_dim`` (as in training) and ``noise``
  drawn at the padded shape, then ``k = ceil(t0 * N)`` Euler steps of size ``t0 / k`` to t = 0 (never a
  larger step than the policy's own ``1 / N``; ``t0 = 1`` gives exactly the policy's schedule).
* **Disagreement**: :func:`~lerobot_anchors.adapters.base.chunk_disagreement` on the real action
  dimensions only (``[..., :action_dim]``; the padding to ``max_action_dim`` is neither a label nor a
  prediction) over the valid steps (``action_is_pad``).
* **Per-frame loss** (:meth:`FlowMatchingAdapter.loss_per_sample`): the policy's own
  ``forward(batch, reduction="none")`` with its ``sample_noise``/``sample_time`` replaced, for that call,
  by noise and flow times drawn from per-frame generators (time from the policy's own Beta sampler), and
  random augmentations/dropout off.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from .base import (
    ACTION_KEY,
    AdapterBase,
    GeneratorLike,
    bind_policy,
    check_level,
    deterministic_augmentations,
    eval_mode,
    randn,
)

logger = logging.getLogger(__name__)

#: The pip extra that installs what these policies need (LeRobot's ``pi`` and ``smolvla`` extras).
VLA_EXTRA = "vla"


@dataclass(frozen=True)
class Segment:
    """One pooled block of the latent: ``name`` and the prefix-token range ``[start, stop)`` it averages."""

    name: str
    start: int
    stop: int


class _PrefixReady(Exception):  # noqa: N818  (control flow, not an error)
    """Raised inside the policy's sampling to stop it once the prefix (and KV cache) exist."""


@contextlib.contextmanager
def _instance_override(obj: Any, name: str, value: Any) -> Iterator[None]:
    """Shadow ``obj.name`` with ``value`` on this instance only, for the duration of the context.

    Why instance attributes: the policies call ``self.model.denoise_step`` / ``self.sample_noise`` /
    ``self.embed_prefix`` through the instance, so this reaches exactly one policy object and leaves the
    class (and every other policy) alone; the original is restored even if the call raises.
    """
    had = name in obj.__dict__
    previous = obj.__dict__.get(name)
    object.__setattr__(obj, name, value)
    try:
        yield
    finally:
        if had:
            object.__setattr__(obj, name, previous)
        else:
            object.__delattr__(obj, name)


def masked_mean(tokens: Tensor, mask: Tensor) -> Tensor:
    """(B, D) float32 mean of ``tokens`` (B, T, D) over positions where ``mask`` (B, T) is true; 0 if none."""
    weight = mask.to(device=tokens.device, dtype=torch.float32).unsqueeze(-1)
    total = (tokens.float() * weight).sum(dim=1)
    return total / weight.sum(dim=1).clamp_min(1.0)


def vla_import_error(policy_type: str, err: Exception) -> ImportError:
    """The error raised when a VLA adapter cannot import LeRobot's policy code (missing extra)."""
    return ImportError(
        f"the {policy_type!r} adapter needs LeRobot's policy code for {policy_type}, which failed to import "
        f"({err}). Install the VLA extra: pip install 'lerobot_policy_anchors[{VLA_EXTRA}]' (LeRobot's "
        "'pi' and 'smolvla' extras: transformers, num2words, scipy)"
    )


class FlowMatchingAdapter(AdapterBase):
    """:class:`~lerobot_anchors.adapters.base.PolicyAdapter` for LeRobot's flow-matching VLAs.

    Subclasses set :attr:`policy_class` (``"module:Class"``) and :attr:`policy_type`, and implement
    :attr:`num_inference_steps`, :attr:`token_dim` and :meth:`prefix_segments` (plus
    :meth:`_extra_latents` where the policy conditions on something outside its prefix).

    Batches are the policy's preprocessed batches, as for training: normalised state/action, camera
    images in [0, 1], and ``observation.language.tokens`` / ``observation.language.attention_mask`` from
    the policy's tokenizer step (``make_pre_post_processors``), on any device.
    """

    policy_class: str = ""
    policy_type: str = ""

    def __init__(self, policy: nn.Module) -> None:
        module_name, cls_name = self.policy_class.split(":")
        try:
            cls = getattr(importlib.import_module(module_name), cls_name)
        except ImportError as err:
            raise vla_import_error(self.policy_type, err) from err
        self.policy = policy = bind_policy(self, policy, cls)
        self.model = policy.model
        self.config = policy.config

    # ----- sizes -----
    @property
    def dtype(self) -> torch.dtype:
        """Actions, noise and velocities are float32 in all three policies, also with ``dtype=bfloat16``
        (only the backbones are cast), so labels are compared in float32."""
        return torch.float32

    @property
    def horizon(self) -> int:
        return int(self.config.chunk_size)

    @property
    def action_dim(self) -> int:
        return int(self.config.output_features[ACTION_KEY].shape[0])

    @property
    def max_action_dim(self) -> int:
        """Width of the model's (zero-padded) action vectors."""
        return int(self.config.max_action_dim)

    @property
    def num_cameras(self) -> int:
        """Cameras in the prefix: the configured image features (LeRobot's "empty cameras" included)."""
        return len(self.config.image_features)

    @property
    def num_inference_steps(self) -> int:
        """N, the Euler steps of the policy's own sampling (t = 1 to 0)."""
        raise NotImplementedError

    @property
    def token_dim(self) -> int:
        """Width of the prefix tokens (the VLM's text hidden size)."""
        raise NotImplementedError

    def _extra_latent_dims(self) -> list[tuple[str, int]]:
        """(name, width) of latent blocks computed outside the prefix (see :meth:`_extra_latents`)."""
        return []

    @property
    def latent_layout(self) -> list[tuple[str, int, int]]:
        """``(name, start, stop)`` columns of :meth:`encode`'s output, in order."""
        blocks = [(f"camera{i}", self.token_dim) for i in range(self.num_cameras)]
        blocks += [("language", self.token_dim)]
        blocks += [(name, dim) for name, dim in self._prefix_state_dims()]
        blocks += self._extra_latent_dims()
        out, start = [], 0
        for name, dim in blocks:
            out.append((name, start, start + dim))
            start += dim
        return out

    def _prefix_state_dims(self) -> list[tuple[str, int]]:
        """Prefix blocks after the language (SmolVLA's state token); none for pi0/pi0.5."""
        return []

    @property
    def latent_dim(self) -> int:
        return int(self.latent_layout[-1][2])

    @property
    def num_obs_features(self) -> int:
        return self.latent_dim  # one observation step

    # ----- policy-specific layout -----
    def prefix_segments(
        self, n_cameras: int, n_image_tokens: int, n_language: int, length: int
    ) -> list[Segment]:
        """Token ranges of the prefix to pool, in latent order (cameras, language, state).

        Args:
            n_cameras: cameras embedded in this batch.
            n_image_tokens: tokens per camera returned by the vision tower.
            n_language: length of ``observation.language.tokens`` in this batch.
            length: total prefix length (``embed_prefix`` output, padding included).
        """
        raise NotImplementedError

    def _vision(self) -> nn.Module:
        """The object whose ``embed_image`` the prefix embedding calls (to count image tokens)."""
        raise NotImplementedError

    def _extra_latents(self, batch: dict) -> list[Tensor]:
        """Latent blocks from outside the prefix (pi0's state token); batch is on the policy's device."""
        return []

    # ----- running the policy up to the prefix -----
    def _run_prefix(self, batch: dict, noise: Tensor | None, with_cache: bool) -> dict:
        """Run the policy's ``predict_action_chunk`` until the prefix (and, if asked, its KV cache) exist.

        Returns ``{"prefix": (embs, pad_masks, att_masks), "image_tokens": [(rows, tokens) per
        embed_image call], "step_kwargs": denoise_step's keyword arguments minus x_t/timestep}``
        (``step_kwargs`` only with ``with_cache``). ``noise`` must be (B, H, max_action_dim) when given;
        it is never integrated here.
        """
        captured: dict[str, Any] = {"image_tokens": []}
        model, vision = self.model, self._vision()
        real_embed_prefix = model.embed_prefix
        real_embed_image = vision.embed_image

        def embed_image(*args, **kwargs):
            out = real_embed_image(*args, **kwargs)
            captured["image_tokens"].append((int(out.shape[0]), int(out.shape[1])))
            return out

        def embed_prefix(*args, **kwargs):
            out = real_embed_prefix(*args, **kwargs)
            captured["prefix"] = out
            if not with_cache:
                raise _PrefixReady
            return out

        def denoise_step(*args, **kwargs):
            if args:
                raise RuntimeError(
                    f"{self.policy_type}: sample_actions called denoise_step with positional arguments; this "
                    "LeRobot version is not supported by the adapter (expected keyword arguments)"
                )
            captured["step_kwargs"] = {k: v for k, v in kwargs.items() if k not in ("x_t", "timestep")}
            raise _PrefixReady

        if noise is None:
            b = self._batch_size(batch)
            noise = torch.zeros(b, self.horizon, self.max_action_dim, device=self.device)
        with contextlib.ExitStack() as stack:
            stack.enter_context(_instance_override(vision, "embed_image", embed_image))
            stack.enter_context(_instance_override(model, "embed_prefix", embed_prefix))
            stack.enter_context(_instance_override(model, "denoise_step", denoise_step))
            try:
                self.policy.predict_action_chunk(batch, noise=noise)  # keyword: 0.7.1 made it keyword-only
            except _PrefixReady:
                pass
            else:
                raise RuntimeError(
                    f"{self.policy_type}: predict_action_chunk returned without calling embed_prefix/"
                    "denoise_step; this LeRobot version is not supported by the adapter"
                )
        if "prefix" not in captured or (with_cache and "step_kwargs" not in captured):
            raise RuntimeError(f"{self.policy_type}: could not capture the prefix from the policy's sampling")
        return captured

    def _batch_size(self, batch: dict) -> int:
        from lerobot.utils.constants import OBS_LANGUAGE_TOKENS

        if OBS_LANGUAGE_TOKENS not in batch:
            raise KeyError(
                f"batch has no '{OBS_LANGUAGE_TOKENS}': {self.policy_type} batches must go through the policy's "
                "preprocessor (make_pre_post_processors, whose tokenizer step turns batch['task'] into tokens)"
            )
        return int(batch[OBS_LANGUAGE_TOKENS].shape[0])

    def _prepare(self, batch: dict) -> dict:
        """Shallow copy on the policy's device, with the inputs every adapter call needs checked."""
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK

        self._batch_size(batch)
        if OBS_LANGUAGE_ATTENTION_MASK not in batch:
            raise KeyError(
                f"batch has no '{OBS_LANGUAGE_ATTENTION_MASK}': run the policy's preprocessor "
                "(make_pre_post_processors) on the batch"
            )
        if not any(key in batch for key in self.config.image_features):
            raise KeyError(
                f"batch has none of the cameras {list(self.config.image_features)} that this "
                f"{self.policy_type} policy conditions on"
            )
        return self._to_device(batch)

    # ----- latent -----
    def _pool(self, captured: dict, batch: dict) -> Tensor:
        from lerobot.utils.constants import OBS_LANGUAGE_TOKENS

        embs, pad_masks, _ = captured["prefix"]
        b = embs.shape[0]
        calls = captured["image_tokens"]
        n_tokens = {tokens for _, tokens in calls}
        if len(n_tokens) != 1:
            raise RuntimeError(f"{self.policy_type}: cameras gave different token counts {sorted(n_tokens)}")
        n_cameras = sum(rows for rows, _ in calls) // b
        if n_cameras != self.num_cameras:
            raise ValueError(
                f"the prefix holds {n_cameras} cameras but the policy is configured with {self.num_cameras} "
                f"({list(self.config.image_features)}): pass every camera in the batch (or configure "
                "empty_cameras) so that every frame's latent has the same layout"
            )
        segments = self.prefix_segments(
            n_cameras, n_tokens.pop(), int(batch[OBS_LANGUAGE_TOKENS].shape[1]), int(embs.shape[1])
        )
        parts = [masked_mean(embs[:, s.start : s.stop], pad_masks[:, s.start : s.stop]) for s in segments]
        parts += [x.float() for x in self._extra_latents(batch)]
        latent = torch.cat(parts, dim=1)
        if latent.shape[1] != self.latent_dim:
            raise RuntimeError(
                f"{self.policy_type}: latent has {latent.shape[1]} columns, expected {self.latent_dim}"
            )
        return latent.cpu()

    def encode(self, batch: dict) -> Tensor:
        """(B, latent_dim) float32 CPU latent: per-modality masked means of the prefix embedding.

        See the module docstring for the pooling and why; :attr:`latent_layout` names the column blocks.
        Computed in eval mode under inference mode; the LLM backbone is not run.
        """
        with eval_mode(self.policy), torch.inference_mode():
            prepared = self._prepare(batch)
            return self._pool(self._run_prefix(prepared, None, with_cache=False), prepared)

    # ----- partial denoise -----
    def euler_steps(self, level: float) -> int:
        """k, the Euler steps from ``t0 = level`` to 0: ``ceil(level * N)``, at least 1 (step <= 1/N)."""
        level = check_level(level)
        return max(1, math.ceil(level * self.num_inference_steps - 1e-9))

    def _start(self, batch: dict, level: float, generator: GeneratorLike) -> Tensor:
        """x_t0 at the padded shape (B, H, max_action_dim): noise at level 1, else t0*noise + (1-t0)*a."""
        b = self._batch_size(batch)
        noise = randn((b, self.horizon, self.max_action_dim), generator, self.device, torch.float32)
        if level >= 1.0:
            return noise
        label = self._padded_label(batch)
        if label.shape[0] != b:
            raise ValueError(f"batch['action'] has {label.shape[0]} rows but the observations have {b}")
        return level * noise + (1.0 - level) * label

    def _padded_label(self, batch: dict) -> Tensor:
        label = self._label_chunk(batch).float()
        pad = self.max_action_dim - label.shape[-1]
        return torch.nn.functional.pad(label, (0, pad)) if pad > 0 else label

    def _integrate(self, step_kwargs: dict, x: Tensor, level: float) -> Tensor:
        """Euler from ``t0 = level`` to 0 with the policy's ``denoise_step`` (the arithmetic of LeRobot's
        ``euler_integrate``: ``dt = -t0/k``, ``t = t0 + i*dt``, ``x += dt*v``, so t0 = 1 reproduces it)."""
        k = self.euler_steps(level)
        dt = -level / k
        b = x.shape[0]
        for step in range(k):
            time = level + step * dt
            timestep = torch.tensor(time, dtype=torch.float32, device=x.device).expand(b)
            v_t = self.model.denoise_step(x_t=x, timestep=timestep, **step_kwargs)
            x = x + dt * v_t
        return x

    def denoise_padded(self, batch: dict, level: float, generator: GeneratorLike = None) -> Tensor:
        """(B, H, max_action_dim) partial denoise, padding dimensions included (for inspection/tests)."""
        level = check_level(level)
        with eval_mode(self.policy), torch.inference_mode():
            prepared = self._prepare(batch)
            x = self._start(prepared, level, generator)
            captured = self._run_prefix(prepared, x, with_cache=True)
            return self._integrate(captured["step_kwargs"], x, level)

    def denoise_from(self, batch: dict, level: float, generator: GeneratorLike = None) -> Tensor:
        """(B, H, action_dim): noise the label chunk to flow time ``t0 = level`` and integrate to t = 0.

        ``level == 1`` starts from pure noise and runs the policy's own N-step schedule: with the same
        noise (``generator`` draws a (B, H, max_action_dim) standard normal, one row per generator if a
        list is given) it equals ``policy.predict_action_chunk(batch, noise=noise)``.
        """
        return self.denoise_padded(batch, level, generator)[..., : self.action_dim]

    def encode_and_disagreement(
        self, batch: dict, level: float, generator: GeneratorLike = None, *, steps: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Both outputs from one prefix pass (the vision tower and the prefix KV cache run once); ``steps``
        as in :meth:`~lerobot_anchors.adapters.base.AdapterBase.disagreement_window`."""
        level = check_level(level)
        window = self.disagreement_window(steps)
        with eval_mode(self.policy), torch.inference_mode():
            prepared = self._prepare(batch)
            x = self._start(prepared, level, generator)
            captured = self._run_prefix(prepared, x, with_cache=True)
            latent = self._pool(captured, prepared)
            pred = self._integrate(captured["step_kwargs"], x, level)[..., : self.action_dim]
            return latent, self._disagreement(pred, prepared, window)

    # ----- per-frame loss -----
    def _flow_times(self, b: int, generator: GeneratorLike) -> Tensor:
        """(B,) flow times from the policy's own ``sample_time`` (its Beta schedule), one per generator.

        ``sample_time`` draws from torch's global CPU RNG (``torch.distributions.Beta`` takes no generator),
        so each frame's draw runs under ``torch.random.fork_rng`` with the CPU generator seeded from that
        frame's generator; the global RNG state is restored afterwards.
        """
        sample_time: Callable[[int, Any], Tensor] = self.model.sample_time
        if generator is None:
            return sample_time(b, self.device).float()
        gens = [generator] * b if isinstance(generator, torch.Generator) else list(generator)
        if len(gens) != b:
            raise ValueError(
                f"`generator` is a list of {len(gens)} generators but the batch has {b} rows: pass one "
                "generator per batch element, or a single torch.Generator"
            )
        seeds = [int(torch.randint(0, 2**62, (1,), generator=g, device=g.device)) for g in gens]
        times = []
        with torch.random.fork_rng(devices=[]):
            for seed in seeds:
                torch.default_generator.manual_seed(seed)
                times.append(sample_time(1, torch.device("cpu")).reshape(1).float())
        return torch.cat(times).to(self.device)

    def augmentation_modules(self) -> list[nn.Module]:
        """Modules whose own training flag enables a random augmentation: none in pi0/pi0.5/SmolVLA's
        modeling code (their image preprocessing is a deterministic resize-with-pad)."""
        return []

    def loss_per_sample(self, batch: dict, generator: GeneratorLike = None) -> Tensor:
        """(B,) the policy's training loss per frame, with noise and flow time fixed by ``generator``.

        Runs ``policy.forward(batch, reduction="none")`` (LeRobot's own padding, masking and reduction)
        while the model's ``sample_noise``/``sample_time`` return, for this call only, noise drawn from
        ``generator`` (one row per generator) and times from :meth:`_flow_times`. Each generator draws its
        frame's noise first, then its time. Gradients flow; the train/eval mode is kept, with random
        augmentations and dropout off (:func:`~lerobot_anchors.adapters.base.deterministic_augmentations`),
        so two calls with equally seeded generators give identical losses (MIR's before/after pair).
        """
        prepared = self._prepare(batch)
        label = self._label_chunk(prepared)
        b = label.shape[0]
        shape = (b, self.horizon, self.max_action_dim)
        noise = randn(shape, generator, self.device, torch.float32)
        times = self._flow_times(b, generator)

        def sample_noise(shape_: Sequence[int], device: Any) -> Tensor:
            if tuple(shape_) != shape:
                raise RuntimeError(
                    f"{self.policy_type}: forward asked for noise {tuple(shape_)}, expected {shape}"
                )
            return noise.to(device)

        def sample_time(bsize: int, device: Any) -> Tensor:
            if int(bsize) != b:
                raise RuntimeError(f"{self.policy_type}: forward asked for {bsize} flow times, expected {b}")
            return times.to(device)

        with contextlib.ExitStack() as stack:
            stack.enter_context(deterministic_augmentations(self.policy, self.augmentation_modules()))
            stack.enter_context(_instance_override(self.model, "sample_noise", sample_noise))
            stack.enter_context(_instance_override(self.model, "sample_time", sample_time))
            losses, _ = self.policy.forward(prepared, reduction="none")
        return losses
