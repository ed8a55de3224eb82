"""Miner defaults live in one place: the kNN search's constants in ``anchors.index``, which
``MinerConfig`` (the ``--continual.miner.*`` flags) takes as its defaults; the miner never imports config."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from lerobot_anchors.anchors import index as knn
from lerobot_anchors.anchors import miner
from lerobot_anchors.config import ContinualConfigError, MinerConfig

pytestmark = pytest.mark.unit

# (MinerConfig field, anchors.index constant, the value runs and committed results were made with)
SHARED = [
    ("index", "DEFAULT_INDEX", "auto"),
    ("recall_target", "DEFAULT_RECALL_TARGET", 0.95),
    ("recall_rtol", "DEFAULT_RECALL_RTOL", 0.01),
    ("probe_size", "DEFAULT_PROBE_SIZE", 128),
]


@pytest.mark.parametrize("field,constant,value", SHARED)
def test_config_defaults_are_the_search_constants(field, constant, value):
    defaults = {f.name: f.default for f in dataclasses.fields(MinerConfig)}
    assert defaults[field] == getattr(knn, constant) == value
    # The search and the miner take the same defaults when called without the config.
    for fn in (knn.search, miner.mine_anchors):
        params = inspect.signature(fn).parameters
        if field in params:
            assert params[field].default == value, (fn.__name__, field)


def test_index_choices_are_the_search_choices():
    assert knn.INDEX_CHOICES == ("auto", "flat", "ivf") and knn.DEFAULT_INDEX in knn.INDEX_CHOICES
    for choice in knn.INDEX_CHOICES:
        MinerConfig(index=choice).validate()
    with pytest.raises(ContinualConfigError, match="continual.miner.index"):
        MinerConfig(index="hnsw").validate()
