"""Adapters for LeRobot's PaliGemma-based flow policies: ``PI0Policy`` (``pi0``) and ``PI05Policy`` (``pi05``).

Prefix (``PI0Pytorch.embed_prefix`` / ``PI05Pytorch.embed_prefix``): for each camera its SigLIP tokens
(projected to the Gemma width), then the language tokens of ``observation.language.tokens`` (right-padded to
``tokenizer_max_length``; ``observation.language.attention_mask`` marks the real ones). Latent, in order:
one masked mean per camera, the masked mean of the language tokens, and for pi0 the state token.

* **pi0** feeds the state to the action expert as the first *suffix* token, ``state_proj(state)``, not
  through the prefix. It is part of the observation the action head conditions on, so the pi0 latent
  appends it (width of the action expert): without it two frames with the same images and instruction but
  a different arm pose would share a latent.
* **pi0.5** has no state input of its own: its processor discretises the normalised state into 256 bins and
  writes it into the prompt (``Task: ..., State: 12 200 ...;\\nAction: ``), so the state is inside the
  language mean and nothing is appended.

Everything else (partial denoise, disagreement, per-frame loss) is :mod:`lerobot_anchors.adapters.flow`.
"""

from __future__ import annotations

from torch import Tensor, nn

from .flow import FlowMatchingAdapter, Segment


class _PaliGemmaFlowAdapter(FlowMatchingAdapter):
    """pi0 / pi0.5: prefix = [camera tokens ...] + [language tokens], nothing after the language."""

    @property
    def num_inference_steps(self) -> int:
        return int(self.config.num_inference_steps)

    @property
    def token_dim(self) -> int:
        return int(self.model.paligemma_with_expert.paligemma.config.text_config.hidden_size)

    def _vision(self) -> nn.Module:
        return self.model.paligemma_with_expert

    def prefix_segments(
        self, n_cameras: int, n_image_tokens: int, n_language: int, length: int
    ) -> list[Segment]:
        if n_cameras * n_image_tokens + n_language != length:
            raise ValueError(
                f"{self.policy_type}: the prefix has {length} tokens, not {n_cameras} cameras x "
                f"{n_image_tokens} image tokens + {n_language} language tokens; prefixes with extra tokens "
                "(e.g. pi0.5's visual/proprioceptive memory in LeRobot 0.7) are not supported by the adapter"
            )
        segments = [
            Segment(f"camera{i}", i * n_image_tokens, (i + 1) * n_image_tokens) for i in range(n_cameras)
        ]
        return segments + [Segment("language", length - n_language, length)]


class PI0Adapter(_PaliGemmaFlowAdapter):
    """:class:`~lerobot_anchors.adapters.base.PolicyAdapter` for ``PI0Policy``; latent = cameras, language,
    state token (see the module docstring)."""

    policy_class = "lerobot.policies.pi0.modeling_pi0:PI0Policy"
    policy_type = "pi0"

    def _extra_latent_dims(self) -> list[tuple[str, int]]:
        return [("state", int(self.model.state_proj.out_features))]

    def _extra_latents(self, batch: dict) -> list[Tensor]:
        state = self.policy.prepare_state(batch)  # padded to max_state_dim, as the policy does
        return [self.model.state_proj(state.to(self.model.state_proj.weight.dtype))]


class PI05Adapter(_PaliGemmaFlowAdapter):
    """:class:`~lerobot_anchors.adapters.base.PolicyAdapter` for ``PI05Policy``; latent = cameras, language
    (the discretised state is part of the prompt)."""

    policy_class = "lerobot.policies.pi05.modeling_pi05:PI05Policy"
    policy_type = "pi05"
