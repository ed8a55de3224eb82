"""Memory Anchors: the miner of paper §4 / Algorithm 1 (numpy, FAISS, scikit-learn; torch at scale / on GPU)."""

from lerobot_anchors.anchors.index import IndexRecord
from lerobot_anchors.anchors.latent_cache import LatentCache, policy_fingerprint
from lerobot_anchors.anchors.memory import (
    MEMORY_LIMIT_FLAG,
    MiningMemoryError,
    check_memory_limit,
    estimate_mining_bytes,
)
from lerobot_anchors.anchors.miner import EMPTY_DISAGREEMENT_FALLBACK, MiningResult, mine_anchors

__all__ = [
    "EMPTY_DISAGREEMENT_FALLBACK",
    "MEMORY_LIMIT_FLAG",
    "IndexRecord",
    "LatentCache",
    "MiningMemoryError",
    "MiningResult",
    "check_memory_limit",
    "estimate_mining_bytes",
    "mine_anchors",
    "policy_fingerprint",
]
