"""The dataset card (``README.md``) of an exported buffer: LeRobot's card with the published provenance."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from lerobot_anchors.data.export.common import CARD_TAGS

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset


def provenance_markdown(prov: Mapping[str, Any]) -> str:
    """The provenance as the card's description: a summary table, then the JSON (without the manifest)."""
    counts = prov.get("counts", {})
    lines = [
        "Replay buffer exported by [lerobot-anchors](https://pypi.org/project/lerobot-policy-anchors/) "
        f"{prov.get('plugin_version', '?')} (Memory Anchors / AnchorER experience replay).",
        "",
        "Selected frames have `anchors.selected = True`; the other frames are context for the policy's "
        "delta-timestamp windows. `anchors.source_dataset` / `anchors.source_index` point back to the "
        "source frame, `anchors.reason` uses the code table below.",
        "",
        "| field | value |",
        "|---|---|",
    ]
    summary = {
        "sampler": prov.get("sampler"),
        "seed": prov.get("seed"),
        "task_index": prov.get("task_index"),
        "budget": json.dumps(prov.get("budget")),
        "selected frames": counts.get("selected"),
        "context frames": counts.get("context"),
        "episodes": counts.get("episodes"),
        "by reason": json.dumps(counts.get("by_reason")),
        "reason codes": json.dumps(prov.get("reason_codes")),
        "sources": ", ".join(
            f"`{s.get('repo_id')}` ({s.get('revision')}, {s.get('content_hash')})"
            for s in prov.get("sources", [])
        ),
        "policy checkpoint": json.dumps(prov.get("policy_checkpoint")),
        "created": prov.get("created"),
    }
    lines += [f"| {k} | {v} |" for k, v in summary.items()]
    light = {k: v for k, v in prov.items() if k != "manifest"}
    lines += ["", "Provenance (`meta/anchors_provenance.json`, without the manifest arrays):", ""]
    lines += ["```json", json.dumps(light, indent=2), "```"]
    return "\n".join(lines)


def make_card(ds: LeRobotDataset, prov: Mapping[str, Any], *, repo_id: str, license: str | None):
    """LeRobot's ``create_lerobot_dataset_card`` with the anchors tags and :func:`provenance_markdown`."""
    from lerobot.datasets.utils import create_lerobot_dataset_card

    return create_lerobot_dataset_card(
        tags=list(CARD_TAGS),
        dataset_info=ds.meta.info,
        license=license,
        repo_id=repo_id,
        dataset_description=provenance_markdown(prov),
    )
