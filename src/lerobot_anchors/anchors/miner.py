"""The Memory Anchor miner: paper §4 and Appendix B.1, Algorithm 1.

Given the old policy's observation latents of every past-task frame (``old``) and of every new-task frame
(``new``), plus the old policy's action disagreement on the new frames, the miner returns a ranking of
the old frames by how much they look like the new frames that conflict with them:

1. **Observation overlap** (:func:`observation_overlap`). Each new frame is described by lower-tail
   statistics of its L2 distances to *all* old latents (nearest, 1 %, 5 %, 10 % quantiles). 2-means on
   these 4-d features; the cluster with the smaller mean feature is the overlap set (clustering rather
   than a threshold because tasks differ in how much they overlap).
2. **Action disagreement** (:func:`action_disagreement`). The overlap frames whose disagreement exceeds
   ``mu + 2 sigma`` of the disagreement on held-out *old* frames (no quota: the set may be empty or
   everything), or, without a held-out set, the top ``top_share`` of the overlap frames.
3. **Anchor retrieval** (:func:`anchor_retrieval`). Each old frame is scored by the median of its ``k``
   nearest L2 distances to the disagreement set; anchors are the old frames with the lowest scores.

The module knows nothing of training or LeRobot: latents and disagreements are plain arrays. It is built
to run on millions of frames: distances are only ever materialised for one block of frames at a time, the
old latents are streamed block by block (never copied whole), the step-1 quantiles of large pasts use a
seeded reference subsample of the old latents, and the step-1 nearest distance and the step-3 kNN go
through the index :mod:`lerobot_anchors.anchors.index` picks by size: an exact search (FAISS flat, as
always, for small problems) or, above ``FLAT_MAX_WORK`` multiply-adds, an IVF whose ``nprobe`` meets a
recall target on a probe sample. Every search is recorded in :attr:`MiningResult.index`.

:func:`mine_anchors` checks its inputs and runs the three steps on one array backend: numpy / FAISS on
the CPU (:class:`NumpyBackend`, small problems, the results the miner has always given) or torch on a
device (:class:`TorchBackend`: with ``device=...``, CUDA when the policy is there, and at the IVF's
scale). The kernels (:func:`l2_distances`, :func:`quantile_features`, :func:`median_knn_scores`) are
written once against the backend, which supplies only the primitives whose arithmetic differs. FAISS /
scikit-learn / torch are imported lazily so that importing this module (for :class:`MiningResult`, e.g.
when loading a checkpoint) stays cheap. Thread counts are the caller's business (``OMP_NUM_THREADS`` /
``faiss.omp_set_num_threads`` / ``torch.set_num_threads``): nothing here changes them.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from lerobot_anchors.anchors.index import (
    DEFAULT_INDEX,
    DEFAULT_PROBE_SIZE,
    DEFAULT_RECALL_RTOL,
    DEFAULT_RECALL_TARGET,
    FLAT_MAX_WORK,
    INDEX_CHOICES,
    IndexRecord,
    IVFIndex,
    Vectors,
    choose_kind,
    count_macs,
    default_nlist,
    exact_knn,
    gemm_macs,
    tune_nprobe,
)
from lerobot_anchors.anchors.index import search as knn_search
from lerobot_anchors.anchors.memory import check_memory_limit

logger = logging.getLogger(__name__)

# The miner's own defaults (the paper's settings), which ``config.MinerConfig``'s flags take: one place.
DEFAULT_K = 10  # neighbours of step 3's median-kNN score
DEFAULT_REFERENCE_SIZE = 20_000  # old latents for step 1's quantiles before a seeded subsample is used
DEFAULT_TOP_SHARE = 0.1  # step 2's ``top_share`` rule: the share of overlap frames kept

# faiss logs every SIMD variant it fails to load at INFO; only the one it loads matters.
logging.getLogger("faiss.loader").setLevel(logging.WARNING)

# Purpose constant of the reference-subsample generator: ``np.random.default_rng([seed, _REFERENCE_RNG])``.
_REFERENCE_RNG = 0xA1
# ... and of the step-3 recall-probe sample of old frames.
_STEP3_PROBE_RNG = 0xA2
# ... and of the order in which frames with equal scores are ranked (see :func:`rank_scores`).
_RANK_TIES_RNG = 0xA3
# Upper bound on the number of float32 entries of one (batch x reference) distance block: 2^24 floats
# = 64 MiB, so the step-1 memory stays bounded whatever ``batch_size`` and ``reference_size`` are.
_MAX_BLOCK_ELEMENTS = 1 << 24
# Old latents streamed through the exact nearest-neighbour search per chunk: 2^22 floats = 16 MiB.
_CHUNK_ELEMENTS = 1 << 22
# k-means restarts on the 4-d features (the brief asks for >= 4; 2-means on 4-d data is cheap).
_KMEANS_N_INIT = 8

EMPTY_DISAGREEMENT_FALLBACK = "empty disagreement set: used the overlap set"


def rank_scores(scores: np.ndarray, seed: int) -> np.ndarray:
    """Positions of ``scores`` from the most anchor-like (lowest) to the least, NaN last.

    Frames with equal scores are ranked in a random order drawn from ``default_rng([seed,
    _RANK_TIES_RNG])``, not by position: duplicated observations (an episode's first frames, a robot at
    rest) get identical scores, and a stable sort would always rank the earliest task's copies first. The
    ranking stays a pure function of (scores, seed); the miner passes its own seed (derived from the run
    seed and the boundary), and everything that re-ranks the same scores (the samplers' continuation of a
    short ``anchor_indices``, the anchor set of the concentration metric) calls this with the same seed.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    tie_order = np.random.default_rng([int(seed), _RANK_TIES_RNG]).permutation(len(scores))
    return tie_order[np.argsort(scores[tie_order], kind="stable")].astype(np.int64)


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
    # One record per search (see anchors.index.IndexRecord.to_dict): exact or IVF, nlist / nprobe, the
    # recall target and the recall measured on a probe sample, seconds.
    index: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage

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
            "index": [dict(r) for r in self.index],
            "timings": {k: float(v) for k, v in self.timings.items()},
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
            index=[dict(r) for r in data.get("index", [])],
            timings={k: float(v) for k, v in data.get("timings", {}).items()},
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
            "index": [dict(r) for r in self.index],
            "timings": {k: round(float(v), 4) for k, v in self.timings.items()},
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


def _check_data(
    old_latents: Any,
    new_latents: Any,
    new_disagreement: Any,
    heldout_disagreement: Any,
    skip_disagreement: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(old, new, new disagreement, held-out disagreement) as checked arrays; None where not used."""
    old_raw = _check_latents("old_latents", old_latents)
    new_raw = _check_latents("new_latents", new_latents)
    n_new, dim = new_raw.shape[0], old_raw.shape[1]
    if new_raw.shape[1] != dim:
        raise ValueError(
            f"new_latents has latent dim {new_raw.shape[1]} but old_latents has {dim}; encode both with the "
            "same policy and encoder."
        )
    if skip_disagreement:
        disagreement = (
            None if new_disagreement is None else _check_vector("new_disagreement", new_disagreement, n_new)
        )
        return old_raw, new_raw, disagreement, None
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
    return old_raw, new_raw, disagreement, heldout


def _check_options(
    n_old: int,
    *,
    n_anchors: int | None,
    anchor_share: float | None,
    top_share: float,
    k: int,
    quantiles: Sequence[float],
    reference_size: int,
    batch_size: int,
    seed: int,
    index: str,
    recall_target: float,
    recall_rtol: float,
    probe_size: int,
) -> tuple[float, ...]:
    """Refuse bad options with the one that is wrong and its range; return the quantiles as floats."""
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
    if index not in INDEX_CHOICES:
        raise ValueError(f"index={index!r} must be one of {INDEX_CHOICES}.")
    if not (math.isfinite(recall_target) and 0 < recall_target <= 1):
        raise ValueError(f"recall_target={recall_target!r} must be in (0, 1].")
    if not (math.isfinite(recall_rtol) and recall_rtol >= 0):
        raise ValueError(f"recall_rtol={recall_rtol!r} must be >= 0.")
    if int(probe_size) != probe_size or probe_size < 1:
        raise ValueError(f"probe_size={probe_size!r} must be a whole number >= 1.")
    return qs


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
# array backends
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SearchOptions:
    """How the kNN searches of steps 1 and 3 are made. The field names are the keywords of
    :func:`lerobot_anchors.anchors.index.search`, so ``search(..., **options.kwargs())`` passes them all."""

    index: str = DEFAULT_INDEX
    recall_target: float = DEFAULT_RECALL_TARGET
    recall_rtol: float = DEFAULT_RECALL_RTOL
    probe_size: int = DEFAULT_PROBE_SIZE
    seed: int = 0
    progress: bool = False

    def kwargs(self) -> dict[str, Any]:
        return asdict(self)


class CentredRows:
    """numpy twin of :class:`~lerobot_anchors.anchors.index.Vectors`: rows of an (N, D) array served as
    centred float32 blocks, never copied whole. ``center=None``: ``data`` is already a centred float32
    array, and blocks are views of it."""

    def __init__(self, data: np.ndarray, center: np.ndarray | None) -> None:
        self.data, self.center = data, center
        self.n, self.dim = int(data.shape[0]), int(data.shape[1])

    def rows(self, start: int, stop: int) -> np.ndarray:
        block = self.data[start:stop]
        return block if self.center is None else _prepare(block, self.center)

    def take(self, ids: np.ndarray) -> np.ndarray:
        if self.center is None:
            return np.ascontiguousarray(self.data[ids])
        return _prepare(self.data[ids], self.center)


class NumpyBackend:
    """numpy, FAISS and scikit-learn on the CPU: the miner's backend for every problem whose searches are
    all exact when no ``device`` is named.

    The miner's kernels (:func:`l2_distances`, :func:`quantile_features`, the step-3 scoring loop) are
    written once against a backend; a backend only supplies the primitives that differ between numpy
    and torch. They cannot be shared, because the results must stay what they always were (saved runs
    were mined with them): ``np.quantile`` interpolates in float64 over a partition of the whole row,
    the torch path in float32 over a ``topk`` tail; ``np.median`` averages the middle pair in float32,
    the torch path in float64; FAISS and the torch kNN accumulate differently.
    """

    name = "numpy"
    label = "cpu (numpy)"  # the device recorded for the step-1 quantiles
    search_label = "cpu (faiss)"  # ... and for the FAISS searches

    def source(self, data: np.ndarray, center: np.ndarray | None) -> CentredRows:
        return CentredRows(data, center)

    def queries(self, new_raw: np.ndarray, center: np.ndarray) -> CentredRows:
        """The new latents as one centred float32 copy (they are the small side; FAISS takes them whole)."""
        return CentredRows(_prepare(new_raw, center), None)

    def array(self, x: np.ndarray) -> np.ndarray:
        return x

    def to_numpy(self, x: np.ndarray) -> np.ndarray:
        return x

    def sq_norms(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", x, x, dtype=np.float32)

    def clamp_sqrt_(self, d: np.ndarray) -> np.ndarray:
        np.maximum(d, 0.0, out=d)
        return np.sqrt(d, out=d)

    def row_quantiles(self, d: np.ndarray, quantiles: Sequence[float]) -> np.ndarray:
        return np.quantile(d, np.asarray(quantiles, dtype=np.float64), axis=1).T

    def nearest(
        self, old_raw: np.ndarray, center: np.ndarray, queries: CentredRows, options: SearchOptions
    ) -> tuple[np.ndarray, IndexRecord]:
        """Exact L2 distance of each query to its nearest old latent, over *all* old latents.

        The old latents are streamed through a FAISS ``IndexFlatL2`` one chunk (~16 MiB) at a time,
        keeping a running minimum, so neither a full centred copy nor a full index of the past is built.
        (This backend is only chosen where :func:`~lerobot_anchors.anchors.index.choose_kind` says flat.)
        """
        import faiss

        t0, m0 = time.perf_counter(), gemm_macs()
        n_old, dim = old_raw.shape
        q = queries.data
        old = self.source(old_raw, center)
        rows = max(1, _CHUNK_ELEMENTS // dim)
        best = np.full(q.shape[0], np.inf, dtype=np.float32)
        index = faiss.IndexFlatL2(dim)
        for start in tqdm(
            range(0, n_old, rows), desc="miner step 1: exact nearest", disable=not options.progress
        ):
            index.reset()
            index.add(old.rows(start, start + rows))
            count_macs(index.ntotal * q.shape[0] * dim)
            d2, _ = index.search(q, 1)
            np.minimum(best, d2[:, 0], out=best)
        np.maximum(best, 0.0, out=best)
        rec = IndexRecord(
            stage="step1_nearest", kind="flat", n_index=n_old, n_query=q.shape[0], dim=dim, k=1,
            device=self.search_label, reason=choose_kind(n_old, q.shape[0], dim, options.index)[1],
            seconds=time.perf_counter() - t0, macs=gemm_macs() - m0,
        )  # fmt: skip
        return np.sqrt(best), rec

    def knn_search(
        self,
        targets: np.ndarray,
        k: int,
        kind: str,
        old: CentredRows,
        rec: IndexRecord,
        options: SearchOptions,
    ) -> Callable[[np.ndarray], np.ndarray]:
        """Step 3's search: squared distances of a block of old frames to their ``k`` nearest targets
        (a FAISS flat index over the targets; ``kind`` is always flat here)."""
        import faiss

        index = faiss.IndexFlatL2(targets.shape[1])
        index.add(targets)

        def search(block: np.ndarray) -> np.ndarray:
            count_macs(block.shape[0] * targets.shape[0] * targets.shape[1])
            return index.search(block, k)[0]

        return search

    def knn_rows(self, n_old: int, batch_size: int) -> int:
        return batch_size

    def median_sqrt(self, d2: np.ndarray, k: int) -> np.ndarray:
        """Median of the square roots of each row of squared distances (``np.median``: float32)."""
        np.maximum(d2, 0.0, out=d2)
        return np.median(np.sqrt(d2), axis=1)


class TorchBackend:
    """torch on ``device`` (CUDA when the policy is there): every distance block, quantile and kNN.

    Chosen when a ``device`` is named, and at the scale where the IVF takes over (its lower-tail selection
    is also cheaper than ``np.quantile``'s). Latents reach the device block by block
    (:class:`~lerobot_anchors.anchors.index.Vectors`), so at scale the only full-size arrays are the caller's.
    """

    name = "torch"

    def __init__(self, device: Any) -> None:
        import torch

        self.device = torch.device("cpu" if device is None else device)
        self.label = self.search_label = str(self.device)

    def source(self, data: Any, center: np.ndarray | None) -> Vectors:
        return Vectors(data, center, self.device)

    def queries(self, new_raw: np.ndarray, center: np.ndarray) -> Vectors:
        return Vectors(new_raw, center, self.device)

    def array(self, x: np.ndarray) -> Any:
        import torch

        return torch.from_numpy(x).to(self.device)

    def to_numpy(self, x: Any) -> np.ndarray:
        return x.cpu().numpy()

    def sq_norms(self, x: Any) -> Any:
        return (x * x).sum(1)

    def clamp_sqrt_(self, d: Any) -> Any:
        return d.clamp_(min=0.0).sqrt_()

    def row_quantiles(self, d: Any, quantiles: Sequence[float]) -> np.ndarray:
        """``np.quantile``'s default ("linear") interpolation over only the lower tail the features need.

        ``np.quantile`` partitions whole rows; the features need at most the ``max(quantiles)`` tail, which
        ``torch.topk`` selects at about half the cost. The values agree with the numpy backend's up to
        float32 round-off.
        """
        import torch

        n_ref = d.shape[1]
        pos = np.asarray(quantiles, dtype=np.float64) * (n_ref - 1)
        lo, hi = np.floor(pos).astype(np.int64), np.ceil(pos).astype(np.int64)
        frac = torch.as_tensor(pos - lo, dtype=torch.float32, device=d.device)
        lo_t, hi_t = torch.as_tensor(lo, device=d.device), torch.as_tensor(hi, device=d.device)
        kk = int(hi.max()) + 1
        tail = (
            torch.topk(d, kk, dim=1, largest=False, sorted=False)[0].sort(dim=1)[0]
            if kk < n_ref
            else d.sort(1)[0]
        )
        a, b = tail[:, lo_t], tail[:, hi_t]
        return self.to_numpy(a + (b - a) * frac)

    def nearest(
        self, old_raw: np.ndarray, center: np.ndarray, queries: Vectors, options: SearchOptions
    ) -> tuple[np.ndarray, IndexRecord]:
        """Each query's L2 distance to its nearest old latent, through the index ``options.index`` picks."""
        d2, _, rec = knn_search(
            self.source(old_raw, center), queries, 1, stage="step1_nearest", **options.kwargs()
        )
        return self.to_numpy(d2[:, 0].sqrt()), rec

    def knn_search(
        self, targets: Any, k: int, kind: str, old: Vectors, rec: IndexRecord, options: SearchOptions
    ) -> Callable[[Any], Any]:
        """Step 3's search: exact blocks against the (small) target set, or an IVF over the targets whose
        ``nprobe`` is tuned once on a seeded probe sample of old frames (recorded in ``rec``)."""
        tgt = Vectors(targets, None, targets.device)
        if kind != "ivf":
            return lambda q: exact_knn(tgt, q, k)[0]
        ivf = IVFIndex(
            tgt,
            default_nlist(tgt.n, old.n),
            seed=options.seed,
            progress=options.progress,
            desc="miner step3_knn",
        )
        rng = np.random.default_rng([options.seed, _STEP3_PROBE_RNG])
        probes = old.take(np.sort(rng.choice(old.n, size=min(old.n, options.probe_size), replace=False)))
        nprobe = tune_nprobe(
            ivf,
            probes,
            k,
            options.recall_target,
            rec,
            recall_rtol=options.recall_rtol,
            progress=options.progress,
        )
        return lambda q: ivf.search(q, k, nprobe)[0]

    def knn_rows(self, n_old: int, batch_size: int) -> int:
        return max(1, min(n_old, 1 << 14))

    def median_sqrt(self, d2: Any, k: int) -> np.ndarray:
        """Median of the square roots of each row of ascending squared distances, in float64."""
        lo, hi = (k - 1) // 2, k // 2  # the median of k sorted values: mean of positions lo and hi
        d = d2.sqrt().double()  # ascending per row
        return self.to_numpy(0.5 * (d[:, lo] + d[:, hi]))


Backend = NumpyBackend | TorchBackend


def select_backend(device: Any, index: str, n_old: int, n_new: int, dim: int) -> Backend:
    """torch when ``device`` is named or where the IVF takes over (``index="ivf"``, or ``"auto"`` above
    ``FLAT_MAX_WORK``); numpy below it, so that small runs give exactly the results they always gave."""
    if device is not None or index == "ivf" or (index == "auto" and n_old * n_new * dim > FLAT_MAX_WORK):
        return TorchBackend(device)
    return NumpyBackend()


# --------------------------------------------------------------------------------------------------
# kernels (written once, run on either backend)
# --------------------------------------------------------------------------------------------------


def _block_rows(batch_size: int, n_cols: int) -> int:
    return max(1, min(batch_size, _MAX_BLOCK_ELEMENTS // max(1, n_cols)))


def l2_distances(xp: Backend, q: Any, x: Any, x_sq: Any) -> Any:
    """(len(q), len(x)) L2 distances of two centred float32 blocks: ``sqrt(max(|q|^2 + |x|^2 - 2 q.x, 0))``
    (one GEMM; ``x_sq`` is ``|x|^2``, computed once by the caller)."""
    count_macs(q.shape[0] * x.shape[0] * x.shape[1])
    d = q @ x.T
    d *= -2.0
    d += xp.sq_norms(q)[:, None]
    d += x_sq[None, :]
    return xp.clamp_sqrt_(d)


def quantile_features(
    xp: Backend, new: Any, ref: Any, quantiles: Sequence[float], *, batch_size: int, progress: bool
) -> np.ndarray:
    """(N_new, len(quantiles)) float32: quantiles of each new frame's L2 distances to every reference
    latent, one block of new frames at a time (at most ``_MAX_BLOCK_ELEMENTS`` distances in memory)."""
    out = np.empty((new.n, len(quantiles)), dtype=np.float32)
    ref_sq = xp.sq_norms(ref)
    rows = _block_rows(batch_size, ref.shape[0])
    for start in tqdm(range(0, new.n, rows), desc="miner step 1: distance quantiles", disable=not progress):
        d = l2_distances(xp, new.rows(start, start + rows), ref, ref_sq)
        out[start : start + rows] = xp.row_quantiles(d, quantiles)
        del d
    return out


def median_knn_scores(
    xp: Backend,
    old_raw: np.ndarray,
    center: np.ndarray,
    targets: Any,
    k: int,
    *,
    batch_size: int,
    options: SearchOptions,
) -> tuple[np.ndarray, IndexRecord]:
    """Median of each old latent's ``k`` nearest L2 distances to ``targets`` (float64), and its record.

    The old latents are the queries, streamed in blocks (never a centred copy of the whole past); the
    disagreement set is the index: exact, or an IVF where :func:`choose_kind` picks one.
    """
    n_old, dim = old_raw.shape
    kind, reason = choose_kind(targets.shape[0], n_old, dim, options.index)
    t0, m0 = time.perf_counter(), gemm_macs()
    rec = IndexRecord(
        stage="step3_knn", kind=kind, n_index=int(targets.shape[0]), n_query=n_old, dim=dim, k=k,
        device=xp.search_label, reason=reason,
    )  # fmt: skip
    old = xp.source(old_raw, center)
    search = xp.knn_search(targets, k, kind, old, rec, options)
    rows = xp.knn_rows(n_old, batch_size)
    scores = np.empty(n_old, dtype=np.float64)
    for start in tqdm(
        range(0, n_old, rows), desc="miner step 3: anchor scores", disable=not options.progress
    ):
        scores[start : start + rows] = xp.median_sqrt(search(old.rows(start, start + rows)), k)
    rec.seconds, rec.macs = time.perf_counter() - t0, gemm_macs() - m0
    return scores, rec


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
# the three steps
# --------------------------------------------------------------------------------------------------


class StageClock:
    """Seconds per miner stage (:attr:`MiningResult.timings`); each lap closes the stage run since the
    last one."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._t = time.perf_counter()

    def since_lap(self) -> float:
        return time.perf_counter() - self._t

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self._t
        self._t = now


@dataclass
class Overlap:
    """Step 1's answer: the new frames that overlap the old data, and what decided it."""

    indices: np.ndarray  # (|S_ID|,) int64 positions in the new latents, ascending
    features: np.ndarray  # (N_new, len(quantiles)) float32
    exact: bool  # False when the quantiles came from a reference subsample
    thresholds: dict[str, float]  # the two clusters' mean features
    notes: list[str]
    records: list[dict[str, Any]]  # the step-1 searches (IndexRecord.to_dict)


def observation_overlap(
    xp: Backend,
    old_raw: np.ndarray,
    center: np.ndarray,
    new: Any,
    quantiles: tuple[float, ...],
    *,
    reference_size: int,
    batch_size: int,
    options: SearchOptions,
    clock: StageClock,
) -> Overlap:
    """Step 1 (paper Appendix B.1): describe each new frame by lower-tail statistics of its L2 distances
    to the old latents and 2-means them; the cluster with the smaller mean feature overlaps the old data.

    Above ``reference_size`` old frames the quantiles come from a seeded reference subsample, and the
    nearest distance (quantile 0, the one statistic a subsample gets badly wrong: it can only be larger)
    is searched over every old latent instead.
    """
    n_old, dim = old_raw.shape
    seed = options.seed
    exact = n_old <= reference_size
    if exact:
        ref = _prepare(old_raw, center)  # at most reference_size rows
    else:
        rng = np.random.default_rng([seed, _REFERENCE_RNG])
        ref = _prepare(old_raw[np.sort(rng.choice(n_old, size=int(reference_size), replace=False))], center)
    features = quantile_features(
        xp, new, xp.array(ref), quantiles, batch_size=batch_size, progress=options.progress
    )
    records = [
        IndexRecord(
            stage="step1_quantiles",
            kind="flat",
            n_index=int(ref.shape[0]),
            n_query=new.n,
            dim=dim,
            k=0,
            device=xp.label,
            reason="all old frames" if exact else f"seeded reference subsample of {ref.shape[0]} old frames",
            seconds=clock.since_lap(),
            macs=int(new.n) * int(ref.shape[0]) * int(dim),
        ).to_dict()
    ]
    del ref
    clock.lap("step1_quantiles")
    nearest_cols = [i for i, q in enumerate(quantiles) if q == 0.0]
    if not exact and nearest_cols:
        nn, rec = xp.nearest(old_raw, center, new, options)
        records.append(rec.to_dict())
        for c in nearest_cols:
            features[:, c] = nn
    clock.lap("step1_nearest")
    overlap, thresholds, notes = _two_means_overlap(features, seed)
    clock.lap("step1_kmeans")
    return Overlap(overlap, features, exact, thresholds, notes, records)


def action_disagreement(
    overlap: np.ndarray,
    disagreement: np.ndarray | None,
    heldout: np.ndarray | None,
    *,
    top_share: float,
    skip: bool,
) -> tuple[np.ndarray, str, dict[str, float], str | None]:
    """Step 2: (disagreement set, rule, its thresholds, fallback) from the overlap frames.

    ``heldout``: the overlap frames whose disagreement exceeds ``mu + 2 sigma`` of the held-out old
    frames' (no quota: the set may be empty or everything). Without it, the top ``top_share`` of the
    overlap frames (rounded up; ties to the lower index). ``skip``: the no-disagreement ablation, the set
    *is* the overlap set. An empty set falls back to the overlap set (the fallback names why).
    """
    thresholds: dict[str, float] = {}
    if skip:
        rule, selected = "skip", overlap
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
    fallback: str | None = None
    if len(selected) == 0:
        fallback = EMPTY_DISAGREEMENT_FALLBACK
        logger.warning(
            "Memory Anchor miner: no overlap frame exceeds the disagreement threshold (%s); %s.",
            thresholds.get("threshold"),
            fallback,
        )
        selected = overlap
    return np.asarray(selected, dtype=np.int64), rule, thresholds, fallback


def anchor_retrieval(
    xp: Backend,
    old_raw: np.ndarray,
    center: np.ndarray,
    targets: Any,
    k: int,
    n_keep: int,
    *,
    batch_size: int,
    options: SearchOptions,
) -> tuple[np.ndarray, np.ndarray, IndexRecord]:
    """Step 3: (anchor indices, scores, search record). Each old frame is scored by the median of its
    ``k`` nearest L2 distances to ``targets`` (the centred disagreement set); the anchors are the
    ``n_keep`` lowest scores, equal scores in a seeded random order (:func:`rank_scores`), not by position."""
    scores, rec = median_knn_scores(xp, old_raw, center, targets, k, batch_size=batch_size, options=options)
    return rank_scores(scores, options.seed)[:n_keep], scores, rec


def _n_keep(n_old: int, n_anchors: int | None, anchor_share: float | None) -> int:
    if n_anchors is not None:
        return int(n_anchors)
    if anchor_share is not None:
        return math.ceil(anchor_share * n_old - 1e-9)
    return n_old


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
    top_share: float = DEFAULT_TOP_SHARE,
    skip_disagreement: bool = False,
    k: int = DEFAULT_K,
    quantiles: Sequence[float] = (0.0, 0.01, 0.05, 0.10),
    reference_size: int = DEFAULT_REFERENCE_SIZE,
    batch_size: int = 4096,
    seed: int = 0,
    progress: bool = False,
    index: str = DEFAULT_INDEX,
    recall_target: float = DEFAULT_RECALL_TARGET,
    recall_rtol: float = DEFAULT_RECALL_RTOL,
    probe_size: int = DEFAULT_PROBE_SIZE,
    device: Any = None,
    memory_limit_gb: float | None = None,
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
            random subsample of this size (the nearest distance is searched over all old frames).
        batch_size: frames per distance block / FAISS query batch (memory is bounded per batch).
        seed: seeds the reference subsample, k-means, the IVF training and probe samples, and the order
            of old frames with equal scores in the ranking (:func:`rank_scores`).
        progress: show tqdm bars.
        index: the step-1 nearest-neighbour and step-3 kNN searches: ``"flat"`` (exact), ``"ivf"``, or
            ``"auto"``: exact while a search costs at most ``anchors.index.FLAT_MAX_WORK`` multiply-adds,
            IVF above (see :mod:`lerobot_anchors.anchors.index`). Small problems are exact either way.
        recall_target: an IVF search probes the fewest lists whose recall@k on ``probe_size`` seeded
            queries (checked against an exact search of them) reaches this.
        recall_rtol: for that recall, a neighbour within ``(1 + recall_rtol)`` x the true k-th distance
            counts as found (0: strict recall; both are recorded).
        probe_size: queries of that recall check.
        device: None: numpy / FAISS on the CPU (and torch on the CPU for the IVF searches). A torch
            device (``"cuda"``, ``"cpu"``): every distance block, quantile and kNN in torch on it.
        memory_limit_gb: raise :class:`~lerobot_anchors.anchors.memory.MiningMemoryError` before any
            work when the estimated memory (latents included) exceeds it; None or 0: no check.

    Returns:
        A :class:`MiningResult`. Degenerate inputs are handled, not rejected: fewer than two distinct
        step-1 features make every new frame overlapping (noted in ``notes``); an empty step-2 set falls
        back to the overlap set (``fallback``). ``index`` records every search made; ``timings`` the
        seconds of each stage.
    """
    # The memory check needs only the shapes, so it runs before anything touches the latents.
    shape_old, shape_new = np.shape(old_latents), np.shape(new_latents)
    if len(shape_old) == 2 and len(shape_new) == 2:
        check_memory_limit(
            shape_old[0],
            shape_new[0],
            shape_old[1],
            memory_limit_gb,
            reference_size=reference_size,
            k=k,
            latent_itemsize=max(4, np.asarray(old_latents[:1]).dtype.itemsize),
        )
    old_raw, new_raw, disagreement, heldout = _check_data(
        old_latents, new_latents, new_disagreement, heldout_disagreement, skip_disagreement
    )
    n_old, dim = old_raw.shape
    qs = _check_options(
        n_old,
        n_anchors=n_anchors,
        anchor_share=anchor_share,
        top_share=top_share,
        k=k,
        quantiles=quantiles,
        reference_size=reference_size,
        batch_size=batch_size,
        seed=seed,
        index=index,
        recall_target=recall_target,
        recall_rtol=recall_rtol,
        probe_size=probe_size,
    )
    k, seed, batch_size = int(k), int(seed), int(batch_size)
    options = SearchOptions(index, recall_target, recall_rtol, probe_size, seed, progress)

    clock = StageClock()
    xp = select_backend(device, index, n_old, new_raw.shape[0], dim)
    center = old_raw.mean(axis=0, dtype=np.float64).astype(np.float32)
    new = xp.queries(new_raw, center)
    clock.lap("prepare")

    overlap = observation_overlap(
        xp, old_raw, center, new, qs, reference_size=reference_size, batch_size=batch_size, options=options,
        clock=clock,
    )  # fmt: skip
    selected, rule, step2_thresholds, fallback = action_disagreement(
        overlap.indices, disagreement, heldout, top_share=top_share, skip=skip_disagreement
    )
    clock.lap("step2")
    k_eff = min(k, len(selected))
    anchors, scores, rec = anchor_retrieval(
        xp, old_raw, center, new.take(selected), k_eff, _n_keep(n_old, n_anchors, anchor_share),
        batch_size=batch_size, options=options,
    )  # fmt: skip
    clock.lap("step3")

    result = MiningResult(
        anchor_indices=anchors,
        scores=scores,
        overlap_indices=overlap.indices,
        disagreement_indices=selected,
        thresholds={**overlap.thresholds, **step2_thresholds},
        quantile_features=overlap.features,
        fallback=fallback,
        quantiles=qs,
        disagreement_rule=rule,
        exact_quantiles=overlap.exact,
        k=k_eff,
        seed=seed,
        notes=overlap.notes,
        index=[*overlap.records, rec.to_dict()],
        timings=clock.timings,
    )
    logger.info("Memory Anchor miner: %s", result.summary())
    return result
