"""Multi-dataset offsets: one convention (``data.tasks.dataset_offsets``, documented on ``GlobalFrames``).

Before issue 25 the export plan, the task split, the multi-dataset index, the loaded buffer and the tasks
CLI each computed offsets themselves, in two conventions (one start per dataset, or starts plus the total).
These tests pin the shared functions to what each former copy computed, on sizes that include empty
datasets (the case where ``searchsorted`` conventions differ), so the refactor changed no index.
"""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_anchors.data.tasks import (
    MultiDatasetIndex,
    dataset_offsets,
    offsets_to_global,
    offsets_to_local,
)

pytestmark = pytest.mark.unit

SIZES = [
    (5,),
    (5, 7),
    (0, 4, 3),
    (5, 0, 3, 7, 0),
    (0, 0, 2),
    (3, 0, 0),
]


def _former_starts(sizes):
    """export/plan.py and GlobalFrames.from_metas (episodes) before: starts, one per dataset."""
    return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)


def _former_bounds(sizes):
    """MultiDatasetIndex.offsets and TaskSplit.episode_offsets before: starts plus the total."""
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


@pytest.mark.parametrize("sizes", SIZES)
def test_offsets_are_the_former_starts(sizes):
    offsets = dataset_offsets(sizes)
    assert offsets.dtype == np.int64 and len(offsets) == len(sizes)
    np.testing.assert_array_equal(offsets, _former_starts(sizes))
    np.testing.assert_array_equal(offsets, _former_bounds(sizes)[:-1])
    index = MultiDatasetIndex(sizes)
    np.testing.assert_array_equal(index.offsets, offsets)
    assert index.total == int(_former_bounds(sizes)[-1]) == sum(sizes)


@pytest.mark.parametrize("sizes", SIZES)
def test_to_local_matches_every_former_copy(sizes):
    total = sum(sizes)
    g = np.arange(total, dtype=np.int64)
    pos, local = offsets_to_local(dataset_offsets(sizes), np.asarray(sizes), g)
    # export/plan.py before: searchsorted on the ends, local = g - start.
    starts = _former_starts(sizes)
    ends = starts + np.asarray(sizes, dtype=np.int64)
    plan_pos = np.searchsorted(ends, g, side="right")
    np.testing.assert_array_equal(pos, plan_pos)
    np.testing.assert_array_equal(local, g - starts[plan_pos])
    # MultiDatasetIndex.to_local before: searchsorted on starts-plus-total, minus one.
    bounds = _former_bounds(sizes)
    np.testing.assert_array_equal(pos, np.searchsorted(bounds, g, side="right") - 1)
    # cli/tasks.py's dataset of each episode before (episode counts as sizes).
    np.testing.assert_array_equal(pos, np.searchsorted(bounds[1:], g, side="right"))
    # Every id lands in a non-empty dataset, inside its range, and maps back.
    sizes_arr = np.asarray(sizes)
    assert np.all(sizes_arr[pos] > 0) and np.all((local >= 0) & (local < sizes_arr[pos]))
    np.testing.assert_array_equal(offsets_to_global(dataset_offsets(sizes), pos, local), g)
    # MultiDatasetIndex agrees (and keeps its range checks).
    index = MultiDatasetIndex(sizes)
    if total:
        got_pos, got_local = index.to_local(g)
        np.testing.assert_array_equal(got_pos, pos)
        np.testing.assert_array_equal(got_local, local)
    with pytest.raises(IndexError):
        index.to_local(total)


def test_explicit_offsets_keep_the_plan_behaviour():
    """A trainer's own index space may leave gaps: an id in a gap maps to the next source with a
    negative own id (which the export's row lookup refuses), as the plan always did."""
    offsets = np.asarray([0, 10], dtype=np.int64)
    sizes = np.asarray([5, 3], dtype=np.int64)
    pos, local = offsets_to_local(offsets, sizes, np.asarray([0, 4, 7, 10, 12]))
    assert pos.tolist() == [0, 0, 1, 1, 1] and local.tolist() == [0, 4, -3, 0, 2]


def test_to_global_is_offset_plus_local():
    """load.py's ``table[source_dataset] + source_index`` and GlobalFrames.global_episode."""
    offsets = np.asarray([0, 100, 250], dtype=np.int64)
    pos = np.asarray([2, 0, 1, 1], dtype=np.int64)
    local = np.asarray([3, 4, 0, 99], dtype=np.int64)
    got = offsets_to_global(offsets, pos, local)
    assert got.dtype == np.int64 and got.tolist() == [253, 4, 100, 199]
    assert int(offsets_to_global(offsets, 1, 5)) == 105
