"""The Memory Anchor miner: paper §4 and Appendix B.1, Algorithm 1.

Given the old policy's observation latents of every past-task frame (``old``) and of every new-task frame
(``new``), plus the old policy's action disagreement on the new frames, the miner returns a ranking of
the old frames by how much they look like the new frames that conflict with them:

1. **Observation overlap.** Each new frame is described by lower-tail statistics of its L2 distances to
   *all* old latents (nearest, 1 %, 5 %, 10 % quantiles). 2-means on these 4-d features; the cluster with
   the smaller mean feature is the overlap set (clustering rather than a threshold because tasks differ
   in how much they overlap).
2. **Action disagreement.** The overlap frames whose disagreement exceeds ``mu + 2 sigma`` of the
   disagreement on held-out *old* frames (no quota: the set may be empty or everything), or, without a
   held-out set, the top ``top_share`` of the overlap frames.
3. **Retrieval.** Each old frame is scored by the median of its ``k`` nearest L2 distances to the
   disagreement set; anchors are the old frames with the lowest scores.

The module knows nothing of training or LeRobot: latents and disagreements are plain arrays. It is built
to run on millions of frames: distances are only ever materialised for one batch of frames at a time, the
old latents are streamed block by block (never copied whole), the step-1 quantiles of large pasts use a
seeded reference subsample of the old latents (while the nearest distance stays exact through a FAISS
flat search over all of them), and all arrays handed to FAISS are float32 and C-contiguous. FAISS / scikit-learn are imported lazily so that importing this module (for
:class:`MiningResult`, e.g. when loading a checkpoint) stays cheap. Thread counts are the caller's
business (``OMP_NUM_THREADS`` / ``faiss.omp_set_num_threads``): nothing here changes them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

logger = logging.getLogger(__name__)
# faiss logs every SIMD variant it fails to load at INFO; only the one it loads matters.
logging.getLogger("faiss.loader").setLevel(logging.WARNING)

# Purpose constant of the reference-subsample generator: ``np.random.default_rng([seed, _REFERENCE_RNG])``.
_REFERENCE_RNG = 0xA1
# Upper bound on the number of float32 entries of one (batch x reference) distance block: 2^24 floats
# = 64 MiB, so the step-1 memory stays bounded whatever ``batch_size`` and ``reference_size`` are.
_MAX_BLOCK_ELEMENTS = 1 << 24
# Old latents streamed through the exact nearest-neighbour search per chunk: 2^22 floats = 16 MiB.
_CHUNK_ELEMENTS = 1 << 22
# k-means restarts on the 4-d features (the brief asks for >= 4; 2-means on 4-d data is cheap).
_KMEANS_N_INIT = 8

EMPTY_DISAGREEMENT_FALLBACK = "empty disagreement set: used the overlap set"


@dataclass
class MiningResult:
    """Everything the miner decided, with enough context to audit it later.

    Index arrays are int64 positions: ``anchor_indices`` and ``scores`` index the *old* latents (the
    caller maps them to global frame indices), ``overlap_indices`` / ``disagreement_indices`` index the
    *new* latents.
    """

    anchor_indices: np.ndarray  # (M_A,) int64, best anchor first
    scores: np.ndarray  # (N_old,) float64, lower = more anchor-like
    overlap_indices: np.ndarray  # (|S_ID|,) int64, ascending
    disagreement_indices: np.ndarray  # (|S_OD|,) int64, ascending
    thresholds: dict[str, float]  # step-1 cluster means; step-2 mu / sigma / threshold or top_share
    quantile_features: np.ndarray  # (N_new, len(quantiles)) float32, the step-1 features
    fallback: str | None = None  # why step 2 fell back to the overlap set (None: it did not)
    quantiles: tuple[float, ...] = (0.0, 0.01, 0.05, 0.10)
    disagreement_rule: str = "heldout"  # "heldout" (mu + 2 sigma), "top_share" or "skip" (the ablation)
    exact_quantiles: bool = True  # False when step-1 quantiles came from a reference subsample
    k: int = 10  # effective k of step 3 (min(k, |S_OD|))
    seed: int = 0
    notes: list[str] = field(default_factory=list)  # degenerate cases that were handled

    @property
    def skip_disagreement(self) -> bool:
        """True for the no-disagreement ablation (the disagreement set *is* the overlap set)."""
        return self.disagreement_rule == "skip"

    @property
    def n_old(self) -> int:
        return int(len(self.scores))

    @property
    def n_new(self) -> int:
        return int(len(self.quantile_features))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form (lists, NaN as None); :meth:`from_dict` inverts it."""
        return {
            "anchor_indices": self.anchor_indices.astype(np.int64).tolist(),
            "scores": _nan_to_none(self.scores),
            "overlap_indices": self.overlap_indices.astype(np.int64).tolist(),
            "disagreement_indices": self.disagreement_indices.astype(np.int64).tolist(),
            "thresholds": {k: _float_or_none(v) for k, v in self.thresholds.items()},
            "quantile_features": [_nan_to_none(row) for row in self.quantile_features],
            "fallback": self.fallback,
            "quantiles": [float(q) for q in self.quantiles],
            "disagreement_rule": self.disagreement_rule,
            "exact_quantiles": bool(self.exact_quantiles),
            "k": int(self.k),
            "seed": int(self.seed),
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MiningResult:
        """Rebuild a result saved with :meth:`to_dict` (e.g. next to a checkpoint)."""
        n_q = len(data["quantiles"])
        feats = np.asarray(
            [[np.nan if v is None else v for v in row] for row in data["quantile_features"]], dtype=np.float32
        ).reshape(-1, n_q)
        return cls(
            anchor_indices=np.asarray(data["anchor_indices"], dtype=np.int64),
            scores=np.asarray([np.nan if v is None else v for v in data["scores"]], dtype=np.float64),
            overlap_indices=np.asarray(data["overlap_indices"], dtype=np.int64),
            disagreement_indices=np.asarray(data["disagreement_indices"], dtype=np.int64),
            thresholds={k: (np.nan if v is None else float(v)) for k, v in data["thresholds"].items()},
            quantile_features=feats,
            fallback=data.get("fallback"),
            quantiles=tuple(float(q) for q in data["quantiles"]),
            disagreement_rule=data.get("disagreement_rule", "heldout"),
            exact_quantiles=bool(data.get("exact_quantiles", True)),
            k=int(data.get("k", 10)),
            seed=int(data.get("seed", 0)),
            notes=list(data.get("notes", [])),
        )

    def summary(self) -> dict[str, Any]:
        """Small JSON-safe dict for logs: set sizes, thresholds and the fallback, no per-frame arrays."""
        return {
            "n_old": self.n_old,
            "n_new": self.n_new,
            "n_overlap": int(len(self.overlap_indices)),
            "n_disagreement": int(len(self.disagreement_indices)),
            "n_anchors": int(len(self.anchor_indices)),
            "disagreement_rule": self.disagreement_rule,
            "thresholds": {k: _float_or_none(v) for k, v in self.thresholds.items()},
            "fallback": self.fallback,
            "exact_quantiles": bool(self.exact_quantiles),
            "k": int(self.k),
            "notes": list(self.notes),
        }


def _float_or_none(v: float) -> float | None:
    v = float(v)
    return None if not math.isfinite(v) else v


def _nan_to_none(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else v for v in np.asarray(a, dtype=np.float64).tolist()]


# --------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------


def _check_latents(name: str, x: Any) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-d array (frames, latent_dim); got shape {arr.shape}.")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {arr.shape}); the miner needs at least one frame.")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name} must hold real numbers; got dtype {arr.dtype}.")
    if not _all_finite(arr):
        raise ValueError(f"{name} contains NaN or inf; check the encoder outputs before mining.")
    return arr


def _check_vector(name: str, x: Any, length: int | None) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-d array (one value per frame); got shape {arr.shape}.")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name} has {arr.shape[0]} values but new_latents has {length} frames.")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty; pass at least one value (or None).")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf.")
    return arr


def _all_finite(arr: np.ndarray, chunk: int = 65536) -> bool:
    """Finite check in row chunks, so a million-frame array does not allocate a full boolean copy."""
    if np.issubdtype(arr.dtype, np.integer):
        return True
    return all(np.isfinite(arr[i : i + chunk]).all() for i in range(0, arr.shape[0], chunk))


def _prepare(x: np.ndarray, center: np.ndarray) -> np.ndarray:
    """A float32 C-contiguous copy of ``x`` (rows or a gathered subset), centred on the old mean.

    Centring does not change any L2 distance but removes the common offset that makes
    ``|a|^2 + |b|^2 - 2 a.b`` (what BLAS-based FAISS and our blocks compute) lose precision in float32
    when latents sit far from the origin relative to their spread. The *old* latents are only ever
    prepared a block at a time, so the miner never holds a second full copy of the past.
    """
    out = np.array(x, dtype=np.float32, order="C", copy=True)
    out -= center
    return out


# --------------------------------------------------------------------------------------------------
# step 1
# --------------------------------------------------------------------------------------------------


def _block_rows(batch_size: int, n_cols: int) -> int:
    return max(1, min(batch_size, _MAX_BLOCK_ELEMENTS // max(1, n_cols)))


def _sq_norms(x: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, x, dtype=np.float32)


def _quantile_features(
    new: np.ndarray,
    ref: np.ndarray,
    quantiles: Sequence[float],
    *,
    batch_size: int,
    progress: bool,
) -> np.ndarray:
    """Quantiles of the L2 distances of every new frame to every reference latent, one block at a time."""
    out = np.empty((new.shape[0], len(quantiles)), dtype=np.float32)
    ref_sq = _sq_norms(ref)
    rows = _block_rows(batch_size, ref.shape[0])
    q = np.asarray(quantiles, dtype=np.float64)
    for start in tqdm(
        range(0, new.shape[0], rows), desc="miner step 1: distance quantiles", disable=not progress
    ):
        block = new[start : start + rows]
        d = block @ ref.T  # (b, N_ref) float32
        d *= -2.0
        d += _sq_norms(block)[:, None]
        d += ref_sq[None, :]
        np.maximum(d, 0.0, out=d)
        np.sqrt(d, out=d)
        out[start : start + rows] = np.quantile(d, q, axis=1).T
        del d
    return out


def _exact_nearest(
    old_raw: np.ndarray, center: np.ndarray, queries: np.ndarray, *, progress: bool
) -> np.ndarray:
    """Exact L2 distance of each query to its nearest old latent, over *all* old latents.

    The old latents are streamed through a FAISS ``IndexFlatL2`` one chunk (~16 MiB) at a time, keeping
    a running minimum, so neither a full centred copy nor a full index of the past is ever built.
    """
    import faiss

    n_old, dim = old_raw.shape
    rows = max(1, _CHUNK_ELEMENTS // dim)
    best = np.full(queries.shape[0], np.inf, dtype=np.float32)
    index = faiss.IndexFlatL2(dim)
    for start in tqdm(range(0, n_old, rows), desc="miner step 1: exact nearest", disable=not progress):
        index.reset()
        index.add(_prepare(old_raw[start : start + rows], center))
        d2, _ = index.search(queries, 1)
        np.minimum(best, d2[:, 0], out=best)
    np.maximum(best, 0.0, out=best)
    return np.sqrt(best)


def _median_knn_scores(
    old_raw: np.ndarray, center: np.ndarray, targets: np.ndarray, k: int, *, batch_size: int, progress: bool
) -> np.ndarray:
    """Median of each old latent's ``k`` nearest L2 distances to ``targets`` (FAISS flat index)."""
    import faiss

    index = faiss.IndexFlatL2(targets.shape[1])
    index.add(targets)
    n_old = old_raw.shape[0]
    scores = np.empty(n_old, dtype=np.float64)
    for start in tqdm(range(0, n_old, batch_size), desc="miner step 3: anchor scores", disable=not progress):
        d2, _ = index.search(_prepare(old_raw[start : start + batch_size], center), k)
        np.maximum(d2, 0.0, out=d2)
        scores[start : start + batch_size] = np.median(np.sqrt(d2), axis=1)
    return scores


def _two_means_overlap(features: np.ndarray, seed: int) -> tuple[np.ndarray, dict[str, float], list[str]]:
    """Overlap set = the 2-means cluster with the smaller mean feature (mean over the quantiles)."""
    notes: list[str] = []
    if not np.any(features != features[0]):
        # k-means cannot split fewer than two distinct points; every new frame is then equally close to
        # the old data, so the only consistent choice is to call all of them overlapping.
        note = f"{len(features)} new frame(s) with fewer than 2 distinct step-1 features: all are overlap"
        logger.warning("Memory Anchor miner: %s.", note)
        notes.append(note)
        mean = float(features.mean()) if features.size else float("nan")
        return np.arange(len(features), dtype=np.int64), {"overlap_mean_feature": mean}, notes

    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=2, n_init=_KMEANS_N_INIT, random_state=seed)
    labels = km.fit_predict(features.astype(np.float64))
    row_mean = features.mean(axis=1, dtype=np.float64)
    means = [float(row_mean[labels == c].mean()) if np.any(labels == c) else np.inf for c in (0, 1)]
    overlap_label = int(np.argmin(means))
    overlap = np.flatnonzero(labels == overlap_label).astype(np.int64)
    thresholds = {
        "overlap_mean_feature": means[overlap_label],
        "other_mean_feature": means[1 - overlap_label],
    }
    return overlap, thresholds, notes


# --------------------------------------------------------------------------------------------------
# the miner
# --------------------------------------------------------------------------------------------------


def mine_anchors(
    old_latents: np.ndarray,
    new_latents: np.ndarray,
    new_disagreement: np.ndarray | None,
    *,
    n_anchors: int | None = None,
    anchor_share: float | None = None,
    heldout_disagreement: np.ndarray | None = None,
    top_share: float = 0.1,
    skip_disagreement: bool = False,
    k: int = 10,
    quantiles: Sequence[float] = (0.0, 0.01, 0.05, 0.10),
    reference_size: int = 20_000,
    batch_size: int = 4096,
    seed: int = 0,
    progress: bool = False,
) -> MiningResult:
    """Rank old frames as Memory Anchors (paper Algorithm 1).

    Args:
        old_latents: (N_old, D) observation latents of all past-task frames under the old policy.
        new_latents: (N_new, D) latents of the new task's frames under the same policy.
        new_disagreement: (N_new,) action disagreement of the old policy on each new frame (the
            noise -> denoise probe). May be None only with ``skip_disagreement=True``.
        n_anchors / anchor_share: how many anchors to return (a count, or a share of N_old rounded up);
            pass at most one. With neither, every old frame is returned, ranked.
        heldout_disagreement: disagreement on held-out *old-task* frames; its ``mu + 2 sigma``
            (population sigma) is the step-2 threshold. None: keep the top ``top_share`` (rounded up)
            of the overlap frames instead.
        skip_disagreement: the no-disagreement ablation: the disagreement set is the overlap set.
        k: neighbours of the step-3 median-kNN score (capped at the size of the disagreement set).
        quantiles: lower-tail quantiles of the step-1 features; 0.0 means the nearest distance.
        reference_size: above this many old frames, the step-1 quantiles are computed over a seeded
            random subsample of this size (the nearest distance stays exact over all old frames).
        batch_size: frames per distance block / FAISS query batch (memory is bounded per batch).
        seed: seeds the reference subsample and k-means.
        progress: show tqdm bars.

    Returns:
        A :class:`MiningResult`. Degenerate inputs are handled, not rejected: fewer than two distinct
        step-1 features make every new frame overlapping (noted in ``notes``); an empty step-2 set falls
        back to the overlap set (``fallback``).
    """
    old_raw = _check_latents("old_latents", old_latents)
    new_raw = _check_latents("new_latents", new_latents)
    n_old, dim = old_raw.shape
    n_new = new_raw.shape[0]
    if new_raw.shape[1] != dim:
        raise ValueError(
            f"new_latents has latent dim {new_raw.shape[1]} but old_latents has {dim}; encode both with the "
            "same policy and encoder."
        )
    if skip_disagreement:
        disagreement = (
            None if new_disagreement is None else _check_vector("new_disagreement", new_disagreement, n_new)
        )
        heldout = None
    else:
        if new_disagreement is None:
            raise ValueError(
                "new_disagreement is None; pass the action disagreement of every new frame, or "
                "skip_disagreement=True for the no-disagreement ablation."
            )
        disagreement = _check_vector("new_disagreement", new_disagreement, n_new)
        heldout = (
            None
            if heldout_disagreement is None
            else _check_vector("heldout_disagreement", heldout_disagreement, None)
        )
    if n_anchors is not None and anchor_share is not None:
        raise ValueError("pass n_anchors or anchor_share, not both.")
    if n_anchors is not None and (int(n_anchors) != n_anchors or not 0 <= n_anchors <= n_old):
        raise ValueError(f"n_anchors={n_anchors!r} must be a whole number in [0, {n_old}] (the old frames).")
    if anchor_share is not None and not (math.isfinite(anchor_share) and 0 <= anchor_share <= 1):
        raise ValueError(f"anchor_share={anchor_share!r} must be in [0, 1].")
    if not (math.isfinite(top_share) and 0 < top_share <= 1):
        raise ValueError(f"top_share={top_share!r} must be in (0, 1].")
    if int(k) != k or k < 1:
        raise ValueError(f"k={k!r} must be a whole number >= 1.")
    qs = tuple(float(q) for q in quantiles)
    if not qs or any(not (0.0 <= q <= 1.0) for q in qs):
        raise ValueError(f"quantiles={quantiles!r} must be a non-empty list of values in [0, 1].")
    if reference_size < 1 or batch_size < 1:
        raise ValueError(f"reference_size={reference_size!r} and batch_size={batch_size!r} must be >= 1.")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer.")
    k, seed, batch_size = int(k), int(seed), int(batch_size)

    center = old_raw.mean(axis=0, dtype=np.float64).astype(np.float32)
    new = _prepare(new_raw, center)

    # ---- step 1: observation overlap -------------------------------------------------------------
    exact = n_old <= reference_size
    if exact:
        ref = _prepare(old_raw, center)  # at most reference_size rows
    else:
        rng = np.random.default_rng([seed, _REFERENCE_RNG])
        ref = _prepare(old_raw[np.sort(rng.choice(n_old, size=int(reference_size), replace=False))], center)
    features = _quantile_features(new, ref, qs, batch_size=batch_size, progress=progress)
    del ref
    nearest_cols = [i for i, q in enumerate(qs) if q == 0.0]
    if not exact and nearest_cols:
        # The nearest distance is the one statistic a subsample gets badly wrong (it can only be
        # larger), so it comes from an exact search over every old latent.
        nn = _exact_nearest(old_raw, center, new, progress=progress)
        for c in nearest_cols:
            features[:, c] = nn
    overlap, thresholds, notes = _two_means_overlap(features, seed)

    # ---- step 2: action disagreement -------------------------------------------------------------
    fallback: str | None = None
    if skip_disagreement:
        rule = "skip"
        selected = overlap
    elif heldout is not None:
        rule = "heldout"
        mu = float(heldout.mean())
        sigma = float(heldout.std())
        threshold = mu + 2.0 * sigma
        thresholds.update({"mu": mu, "sigma": sigma, "threshold": threshold})
        selected = overlap[disagreement[overlap] > threshold]
    else:
        rule = "top_share"
        n_top = math.ceil(top_share * len(overlap) - 1e-9)
        # Highest disagreement first, ties broken by the lower index (stable sort on the negation).
        order = np.argsort(-disagreement[overlap], kind="stable")[:n_top]
        selected = np.sort(overlap[order])
        # The overlap set is never empty, so n_top >= 1 and the effective cut-off is well defined.
        thresholds.update({"top_share": float(top_share), "threshold": float(disagreement[selected].min())})
    if len(selected) == 0:
        fallback = EMPTY_DISAGREEMENT_FALLBACK
        logger.warning(
            "Memory Anchor miner: no overlap frame exceeds the disagreement threshold (%s); %s.",
            thresholds.get("threshold"),
            fallback,
        )
        selected = overlap

    # ---- step 3: median-kNN retrieval ------------------------------------------------------------
    k_eff = min(k, len(selected))
    scores = _median_knn_scores(
        old_raw, center, np.ascontiguousarray(new[selected]), k_eff, batch_size=batch_size, progress=progress
    )
    ranking = np.argsort(scores, kind="stable").astype(np.int64)
    if n_anchors is not None:
        n_keep = int(n_anchors)
    elif anchor_share is not None:
        n_keep = math.ceil(anchor_share * n_old - 1e-9)
    else:
        n_keep = n_old

    result = MiningResult(
        anchor_indices=ranking[:n_keep],
        scores=scores,
        overlap_indices=overlap,
        disagreement_indices=np.asarray(selected, dtype=np.int64),
        thresholds=thresholds,
        quantile_features=features,
        fallback=fallback,
        quantiles=qs,
        disagreement_rule=rule,
        exact_quantiles=exact,
        k=k_eff,
        seed=seed,
        notes=notes,
    )
    logger.info("Memory Anchor miner: %s", result.summary())
    return result
