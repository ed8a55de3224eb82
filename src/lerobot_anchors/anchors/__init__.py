"""Memory Anchors: the miner of paper §4 / Algorithm 1 (pure numpy, FAISS and scikit-learn)."""

from lerobot_anchors.anchors.miner import EMPTY_DISAGREEMENT_FALLBACK, MiningResult, mine_anchors

__all__ = ["EMPTY_DISAGREEMENT_FALLBACK", "MiningResult", "mine_anchors"]
