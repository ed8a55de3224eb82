"""``anchor_no_disagreement``: the paper's "Ours-ActionDis" ablation: AnchorER whose miner skips step 2
(action disagreement), so anchors are old frames that merely overlap the new task's observations."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_anchors.checks import check_share
from lerobot_anchors.samplers.manifest import BufferManifest
from lerobot_anchors.samplers.strategies.anchor import anchor_buffer
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy


@dataclass
class NoDisagreementOptions:
    """Options of the no-disagreement ablation (``--continual.anchor_no_disagreement.*``)."""

    # Share of the buffer filled with the top (overlap-only) anchors; the rest is RandER.
    anchor_share: float = 0.2

    def validate(self, prefix: str) -> None:
        check_share(f"{prefix}.anchor_share", self.anchor_share, allow_zero=True)


class AnchorNoDisagreement(ReplayStrategy):
    name = "anchor_no_disagreement"
    summary = "ablation: AnchorER whose miner skips step 2 (overlap only, no action disagreement)"
    Options = NoDisagreementOptions
    needs_adapter = True
    needs_mining = True
    mining_skips_disagreement = True

    def build(self, b: Boundary) -> BufferManifest:
        return anchor_buffer(b, self.name, self.options.anchor_share, skip_expected=True)
