"""Reason labels: one table (``lerobot_anchors.reasons``) for manifests and exported buffers.

The strings and integer codes are a file format (manifest JSON, the ``anchors.reason`` column and the
provenance's ``reason_codes``), so these tests pin them byte for byte and check the committed result
manifests against them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_anchors.data.export import common
from lerobot_anchors.reasons import REASON_CODES, REASON_NAMES, SELECTABLE_REASONS, Reason
from lerobot_anchors.samplers import manifest
from lerobot_anchors.samplers.budget import Budget

pytestmark = pytest.mark.unit

DOCS = Path(__file__).resolve().parents[1] / "docs" / "results"


def test_the_table_is_pinned():
    assert [r.value for r in Reason] == ["anchor", "random", "episode", "gss", "context"]
    assert REASON_CODES == {"anchor": 0, "random": 1, "episode": 2, "gss": 3, "context": -1}
    assert list(REASON_CODES) == ["anchor", "random", "episode", "gss", "context"]  # provenance key order
    assert REASON_NAMES == {0: "anchor", 1: "random", 2: "episode", 3: "gss", -1: "context"}
    assert SELECTABLE_REASONS == {"anchor", "random", "episode", "gss"}
    # Plain strings in what is written to JSON, not enum members.
    assert all(type(k) is str for k in REASON_CODES) and all(type(v) is str for v in REASON_NAMES.values())
    assert json.dumps({str(v): k for k, v in REASON_CODES.items()}) == (
        '{"0": "anchor", "1": "random", "2": "episode", "3": "gss", "-1": "context"}'
    )


def test_manifests_and_exports_share_the_table():
    assert manifest.Reason is Reason and manifest.REASONS is SELECTABLE_REASONS
    assert common.REASON_CODES is REASON_CODES and common.REASON_NAMES is REASON_NAMES
    assert common.SELECTABLE_REASONS is SELECTABLE_REASONS
    # A manifest takes every selectable reason, as a string or enum member, and refuses "context".
    m = manifest.BufferManifest(
        indices=np.arange(4),
        reasons=np.asarray([Reason.ANCHOR, "random", Reason.EPISODE, "gss"], dtype=str),
        scores=np.full(4, np.nan),
        episode_ids=np.zeros(4, dtype=np.int64),
        task_ids=np.zeros(4, dtype=np.int64),
        sampler="test",
        seed=0,
        task_index=1,
        budget=Budget(4, "frames"),
    )
    assert m.to_dict()["reasons"] == ["anchor", "random", "episode", "gss"]
    with pytest.raises(ValueError, match="unknown values"):
        manifest.BufferManifest(**{**m.__dict__, "reasons": np.asarray(["context"] * 4)})


def test_committed_manifests_use_the_table():
    paths = sorted(DOCS.rglob("buffer_manifest.json"))
    assert paths, f"no committed buffer_manifest.json under {DOCS}"
    seen = set()
    for path in paths:
        reasons = json.loads(path.read_text())["reasons"]
        seen |= set(reasons)
    assert seen and seen <= SELECTABLE_REASONS, seen
