"""Why a frame is in a replay buffer: the one table of reason labels and their export codes.

A buffer manifest labels each frame with a reason string (``"anchor"``, ``"random"``, ...), and an
exported buffer stores the same label as the integer column ``anchors.reason``. Both are written into
files that outlive a release (manifest JSON, a dataset's parquet and provenance), so the strings and
codes here are a file format: never rename or renumber one, only add new ones. The samplers and the
export both read this module, which imports nothing of the package, so neither layer owns the other's
vocabulary.
"""

from __future__ import annotations

from enum import StrEnum


class Reason(StrEnum):
    """Why a frame is in a buffer (one label per strategy family; export codes them as integers)."""

    ANCHOR = "anchor"  # a mined Memory Anchor
    RANDOM = "random"  # drawn uniformly (RandER, the fill of AnchorER)
    EPISODE = "episode"  # part of a whole stored episode (FixedER)
    GSS = "gss"  # kept by GSS for gradient diversity
    # Exported only because a selected frame's delta window reads it; never a manifest reason.
    CONTEXT = "context"


# The reasons a manifest (a selected frame) can carry: every label but CONTEXT.
SELECTABLE_REASONS: frozenset[str] = frozenset(r.value for r in Reason if r is not Reason.CONTEXT)

# ``anchors.reason`` code of each reason (plain ``str`` keys: they are written into provenance JSON).
REASON_CODES: dict[str, int] = {
    Reason.ANCHOR.value: 0,
    Reason.RANDOM.value: 1,
    Reason.EPISODE.value: 2,
    Reason.GSS.value: 3,
    Reason.CONTEXT.value: -1,
}
REASON_NAMES: dict[int, str] = {v: k for k, v in REASON_CODES.items()}
assert set(REASON_CODES) == {r.value for r in Reason}, "every reason needs an anchors.reason code"
