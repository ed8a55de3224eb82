"""How much memory mining takes, and a clear error *before* any work when it will not fit.

The miner's memory is dominated by the latents themselves (a million 512-d float32 latents are 2 GiB);
everything else it allocates is bounded by blocks (``anchors.index.BLOCK_ELEMENTS``) or is a few int64 /
float64 values per frame. :func:`estimate_mining_bytes` adds those up so that a run can refuse to start
encoding a past that would not fit, instead of being killed by the OOM killer an hour later.
"""

from __future__ import annotations

import logging
import os

from lerobot_anchors.anchors.index import BLOCK_ELEMENTS
from lerobot_anchors.errors import UsageError

logger = logging.getLogger(__name__)

MEMORY_LIMIT_FLAG = "--continual.miner.memory_limit_gb"
GB = 1e9


class MiningMemoryError(UsageError, MemoryError):
    """The latents of a task boundary (plus the miner's working memory) exceed the memory limit.

    A usage error (exit 2): the message names ``--continual.miner.memory_limit_gb`` and the flags that
    shrink the latents; nothing was mined when it is raised."""


def estimate_mining_bytes(
    n_old: int,
    n_new: int,
    dim: int,
    *,
    reference_size: int = 20_000,
    k: int = 10,
    latent_itemsize: int = 4,
) -> dict[str, int]:
    """Bytes mining ``n_old`` old x ``n_new`` new latents of ``dim`` dims needs, by component.

    Counted: the latents as the encoder returns them (float32: ``latent_itemsize=4``); the centred float32
    copy of the new latents and of the step-1 reference subsample; per-old-frame arrays (scores, ranking,
    IVF assignment and list ids: 8 bytes each); the step-3 targets (at most every new latent); the
    distance blocks and IVF search buffers (a fixed number of :data:`BLOCK_ELEMENTS`-float blocks);
    the (n_new, 4) features. Not counted: the Python process itself (imports, the policy).
    """
    n_old, n_new, dim = int(n_old), int(n_new), int(dim)
    latents = (n_old + n_new) * dim * latent_itemsize
    working = {
        "new_centred": n_new * dim * 4,
        "reference": min(int(reference_size), n_old) * dim * 4,
        "step3_targets": n_new * dim * 4,
        "per_old_frame": n_old * 8 * 5,
        "per_new_frame": n_new * (4 * 4 + 8 * 4),
        # A distance block, its selection and the IVF pair buffers (float32 + int64) live at once.
        "blocks": 3 * BLOCK_ELEMENTS * 4 + BLOCK_ELEMENTS * 8,
        # Step 3 takes old frames in blocks of 2^14 queries: their centred copy and kNN results.
        "step3_queries": (1 << 14) * (dim * 4 + int(k) * 12 * 2),
    }
    out = {"latents": latents, **working}
    out["total"] = sum(out.values())
    return out


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (Linux), else None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory_limit(
    n_old: int,
    n_new: int,
    dim: int,
    memory_limit_gb: float | None,
    *,
    reference_size: int = 20_000,
    k: int = 10,
    latent_itemsize: int = 4,
) -> dict[str, int]:
    """Raise :class:`MiningMemoryError` when mining would exceed ``memory_limit_gb``; return the estimate.

    Call it before encoding the past (the trainer) and it is called again by ``mine_anchors`` before any
    mining work. ``memory_limit_gb`` None or 0 means no limit.
    """
    est = estimate_mining_bytes(
        n_old, n_new, dim, reference_size=reference_size, k=k, latent_itemsize=latent_itemsize
    )
    if memory_limit_gb is None or memory_limit_gb == 0:
        return est
    if not memory_limit_gb > 0:
        raise UsageError(f"{MEMORY_LIMIT_FLAG}={memory_limit_gb!r} must be > 0 (or 0 for no limit).")
    limit = float(memory_limit_gb) * GB
    if est["total"] > limit:
        working = est["total"] - est["latents"]
        raise MiningMemoryError(
            f"Mining {n_old:,} old + {n_new:,} new frames of {dim}-d latents needs about "
            f"{est['total'] / GB:.2f} GB ({est['latents'] / GB:.2f} GB of latents + {working / GB:.2f} GB "
            f"working memory), above {MEMORY_LIMIT_FLAG}={memory_limit_gb:g}. Raise {MEMORY_LIMIT_FLAG} "
            f"if the machine has the memory, or mine fewer new frames with --continual.miner.max_frames "
            f"(every old frame is mined, so the old latents alone need {n_old * dim * latent_itemsize / GB:.2f} "
            "GB)."
        )
    logger.debug("mining memory estimate %.2f GB <= limit %.2f GB", est["total"] / GB, limit / GB)
    return est
