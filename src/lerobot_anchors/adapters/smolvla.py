"""Adapter for LeRobot's ``SmolVLAPolicy`` (``smolvla``).

Prefix (``VLAFlowMatching.embed_prefix``): per camera, optionally ``<fake_image><global_image>`` before and
``<fake_image>`` after (``add_image_special_tokens``), the SmolVLM image tokens (scaled by sqrt(width));
then the language tokens (scaled by sqrt(width), padded to the longest prompt of the batch by default,
``observation.language.attention_mask`` marks the real ones); then one state token ``state_proj(state)``;
then zero padding up to ``prefix_length`` if that is set. Latent, in order: one masked mean per camera over
its image tokens only (the special tokens are the same for every frame), the masked mean of the language
tokens, and the state token.

Everything else (partial denoise with SmolVLA's ``num_steps``, disagreement, per-frame loss) is
:mod:`lerobot_anchors.adapters.flow`.
"""

from __future__ import annotations

from torch import nn

from .flow import FlowMatchingAdapter, Segment


class SmolVLAAdapter(FlowMatchingAdapter):
    """:class:`~lerobot_anchors.adapters.base.PolicyAdapter` for ``SmolVLAPolicy``."""

    policy_class = "lerobot.policies.smolvla.modeling_smolvla:SmolVLAPolicy"
    policy_type = "smolvla"

    @property
    def num_inference_steps(self) -> int:
        return int(self.config.num_steps)

    @property
    def token_dim(self) -> int:
        return int(self.model.vlm_with_expert.config.text_config.hidden_size)

    def _prefix_state_dims(self) -> list[tuple[str, int]]:
        return [("state", int(self.model.state_proj.out_features))]

    def _vision(self) -> nn.Module:
        return self.model.vlm_with_expert

    def prefix_segments(
        self, n_cameras: int, n_image_tokens: int, n_language: int, length: int
    ) -> list[Segment]:
        before, after = (2, 1) if self.config.add_image_special_tokens else (0, 0)
        block = before + n_image_tokens + after
        lang_start = n_cameras * block
        state_start = lang_start + n_language
        if state_start + 1 > length:
            raise ValueError(
                f"smolvla: the prefix has {length} tokens, fewer than {n_cameras} cameras x {block} + "
                f"{n_language} language tokens + 1 state token"
            )
        segments = [
            Segment(f"camera{i}", i * block + before, i * block + before + n_image_tokens)
            for i in range(n_cameras)
        ]
        return segments + [
            Segment("language", lang_start, state_start),
            Segment("state", state_start, state_start + 1),
        ]
