"""Nearest-neighbour search for the miner at scale: exact blocks below a work threshold, IVF above.

The miner asks two kNN questions (paper Algorithm 1): step 1 wants each new frame's nearest *old* latent,
step 3 wants each old frame's ``k`` nearest latents of the disagreement set. Exact answers cost
``n_index * n_query * dim`` multiply-adds; at LIBERO scale (135 000 x 15 000 x 512) that is 10^12, far
above everything else the miner does. Above :data:`FLAT_MAX_WORK` the search goes through an inverted-file
index (IVF) instead:

* the coarse quantizer is a FAISS k-means (``faiss.Kmeans``) trained on a *seeded* sample of the indexed
  rows, so the index and therefore the anchors are reproducible;
* the inverted lists hold only row ids into the caller's array: the indexed vectors are never copied
  whole (FAISS's ``IndexIVFFlat`` would copy the 2 GiB of a million 512-d latents, and its per-query list
  scan runs ~40x below the single-thread GEMM rate of the same hardware, measured by
  ``benchmarks/bench_miner.py``);
* each list is searched for all the queries that probe it with one GEMM (``torch``, so the same code runs
  on CUDA when the policy does);
* ``nprobe`` is the smallest power of two whose recall on a seeded probe sample of the queries, checked
  against an exact search of those probes, reaches ``recall_target``. Every choice, with the recall it
  measured, is returned as an :class:`IndexRecord` that the miner stores in its result.

HNSW is not offered: building it over a million 512-d latents on one core costs minutes and a full copy of
the vectors, which the memory bound of the miner rules out.

Distances are squared L2 in float32, computed as ``|q|^2 + |x|^2 - 2 q.x`` on vectors the caller has
centred (see ``miner._prepare``), clamped at zero.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

logger = logging.getLogger(__name__)

# ``--continual.miner.index`` and the IVF recall defaults: defined here, with the search, and taken by
# ``MinerConfig`` (the miner must not import the training config).
INDEX_CHOICES = ("auto", "flat", "ivf")
DEFAULT_INDEX = "auto"
# Exact search below this many multiply-adds (n_index * n_query * dim): 2^34 = 1.7e10, about a second of one
# CPU core's float32 GEMM (the rate ``benchmarks/bench_miner.py`` measures). An exact search that cheap
# costs no more than building an IVF (k-means, the recall probe), so the IVF stops paying for itself there.
FLAT_MAX_WORK = 1 << 34
# An IVF over fewer rows than this is never worth it (lists would hold a handful of vectors).
MIN_IVF_ROWS = 1024
DEFAULT_RECALL_TARGET = 0.95
# A found neighbour within 1 % of the true k-th distance counts as recalled (see ``knn_recall``).
DEFAULT_RECALL_RTOL = 0.01
DEFAULT_PROBE_SIZE = 128
# Training rows per IVF list. FAISS advises >= 39; 16 halves the k-means cost, and an IVF only needs
# lists roughly balanced (the recall check, not the training, decides nprobe).
TRAIN_ROWS_PER_LIST = 16
KMEANS_NITER = 10
# Float32 entries of one distance block (64 MiB): bounds the memory of every GEMM below.
BLOCK_ELEMENTS = 1 << 24
# Query rows searched (and centred) at a time by :func:`search`.
QUERY_CHUNK = 1 << 15
# Purpose constants of the seeded generators (``np.random.default_rng([seed, purpose])``).
_TRAIN_RNG = 0xB1
_PROBE_RNG = 0xB2
# Multiply-adds of every distance GEMM made through this module (and reported to it), so that benchmarks
# can set the miner's wall time against the GEMM rate of the hardware they run on. A plain counter: not
# thread-safe.
_GEMM_MACS = [0]


def count_macs(n: float) -> None:
    """Add ``n`` multiply-adds to the GEMM counter (for kernels that run outside this module)."""
    _GEMM_MACS[0] += int(n)


def gemm_macs() -> int:
    """Multiply-adds counted so far (see :func:`count_macs`)."""
    return _GEMM_MACS[0]


@dataclass
class IndexRecord:
    """One search the miner made, and why it was made that way (lands in the mining report)."""

    stage: str  # "step1_nearest" or "step3_knn"
    kind: str  # "flat" (exact) or "ivf"
    n_index: int
    n_query: int
    dim: int
    k: int
    device: str
    reason: str
    nlist: int | None = None
    nprobe: int | None = None
    train_size: int | None = None
    recall_target: float | None = None
    measured_recall: float | None = None  # recall@k on the probe sample at the chosen nprobe (rtol'd)
    recall_rtol: float | None = None  # neighbours within (1 + rtol) x the true k-th distance count
    strict_recall: float | None = None  # the same recall with rtol = 0
    probe_size: int | None = None
    seconds: float = 0.0
    macs: int = 0  # multiply-adds of the distance GEMMs of this search (build, recall probe, search)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IndexRecord:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


# --------------------------------------------------------------------------------------------------
# vectors
# --------------------------------------------------------------------------------------------------


class Vectors:
    """Rows of an (N, D) array served as centred float32 torch blocks on ``device``, never copied whole.

    ``data`` is the caller's array (numpy, any real dtype, possibly a memmap) or a torch tensor already
    centred; ``center`` (numpy float32, or None for "already centred") is subtracted block by block.
    """

    def __init__(self, data: Any, center: np.ndarray | None, device: Any) -> None:
        import torch

        self.data = data
        self.center = None if center is None else torch.as_tensor(np.asarray(center, dtype=np.float32))
        self.device = torch.device(device)
        if self.center is not None:
            self.center = self.center.to(self.device)
        self.n, self.dim = int(data.shape[0]), int(data.shape[1])

    def _finish(self, block: Any, owned: bool) -> Any:
        """float32 on the device, centred; in place when ``block`` is already a private copy."""
        import torch

        if isinstance(block, np.ndarray):
            fresh = block.dtype != np.float32 or not block.flags.c_contiguous
            block = torch.from_numpy(np.ascontiguousarray(block, dtype=np.float32))
            owned = owned or fresh
        moved = block.to(self.device, dtype=torch.float32)
        owned = owned or moved.data_ptr() != block.data_ptr()
        if self.center is not None:
            moved = moved.sub_(self.center) if owned else moved - self.center
        return moved

    def rows(self, start: int, stop: int) -> Any:
        return self._finish(self.data[start:stop], owned=False)

    def take(self, ids: np.ndarray) -> Any:
        import torch

        if isinstance(self.data, np.ndarray):
            return self._finish(self.data[ids], owned=True)  # fancy indexing copies
        return self._finish(self.data.index_select(0, torch.as_tensor(ids, device=self.data.device)), True)


def sq_dists(q: Any, x: Any, q_sq: Any | None = None, x_sq: Any | None = None) -> Any:
    """(len(q), len(x)) squared L2 distances, float32, clamped at zero."""
    if q_sq is None:
        q_sq = (q * q).sum(1)
    if x_sq is None:
        x_sq = (x * x).sum(1)
    count_macs(q.shape[0] * x.shape[0] * q.shape[1])
    d = q @ x.T
    d.mul_(-2.0).add_(q_sq[:, None]).add_(x_sq[None, :])
    return d.clamp_(min=0.0)


def partial_dists(q: Any, x: Any, x_sq: Any) -> Any:
    """``|x|^2 - 2 q.x``: the squared distances less each row's constant ``|q|^2``, in one fused GEMM.

    Rankings along a row do not depend on ``|q|^2``, so searches select on this and add it back to the
    ``k`` values kept only, saving two passes over every distance block.
    """
    import torch

    count_macs(q.shape[0] * x.shape[0] * q.shape[1])
    return torch.addmm(x_sq[None, :], q, x.T, beta=1.0, alpha=-2.0)


def _smallest(d: Any, k: int) -> tuple[Any, Any]:
    """The ``k`` smallest entries of each row of ``d``, ascending (ties: lower column first)."""
    import torch

    k = min(k, d.shape[1])
    if k == 1:
        v, i = d.min(1, keepdim=True)
        return v, i
    v, i = torch.topk(d, k, dim=1, largest=False, sorted=True)
    return v, i


def _merge(best_d: Any, best_i: Any, d: Any, i: Any, k: int) -> tuple[Any, Any]:
    import torch

    cat_d, cat_i = torch.cat([best_d, d], 1), torch.cat([best_i, i], 1)
    v, j = _smallest(cat_d, k)
    return v, torch.gather(cat_i, 1, j)


def exact_knn(
    source: Vectors, queries: Any, k: int, *, progress: bool = False, desc: str = "exact kNN"
) -> tuple[Any, Any]:
    """Exact (squared distances, ids) of the ``k`` nearest ``source`` rows of each query, in blocks.

    Memory: one (query chunk x source block) distance block of at most :data:`BLOCK_ELEMENTS` floats, plus
    the (n_query, k) running result. Source rows are streamed, so only a block of them is ever centred.
    """
    import torch

    nq, n = queries.shape[0], source.n
    k = min(k, n)
    dev = queries.device
    best_d = torch.full((nq, k), math.inf, device=dev)
    best_i = torch.full((nq, k), -1, dtype=torch.int64, device=dev)
    q_sq = (queries * queries).sum(1)
    # Source blocks of at most BLOCK_ELEMENTS floats (their centred copy) and distance blocks as well.
    rows = max(1, min(n, BLOCK_ELEMENTS // max(source.dim, min(nq, 4096))))
    qrows = max(1, BLOCK_ELEMENTS // rows)
    for start in tqdm(range(0, n, rows), desc=desc, disable=not progress, leave=False):
        x = source.rows(start, start + rows)
        x_sq = (x * x).sum(1)
        for qs in range(0, nq, qrows):
            v, j = _smallest(partial_dists(queries[qs : qs + qrows], x, x_sq), k)
            v = (v + q_sq[qs : qs + qrows, None]).clamp_(min=0.0)
            best_d[qs : qs + qrows], best_i[qs : qs + qrows] = _merge(
                best_d[qs : qs + qrows], best_i[qs : qs + qrows], v, j + start, k
            )
    return best_d, best_i


# --------------------------------------------------------------------------------------------------
# IVF
# --------------------------------------------------------------------------------------------------


def default_nlist(n_index: int, n_query: int, nprobe_guess: int = 4) -> int:
    """A power of two near the list count that balances the search's two costs.

    Assigning the indexed rows and the queries to lists costs ``(n_index + n_query) * nlist``; scanning the
    probed lists costs ``n_query * nprobe * n_index / nlist``; their sum is smallest at
    ``nlist = sqrt(n_query * nprobe * n_index / (n_index + n_query))``. Lists keep >= 32 rows on average.
    """
    best = math.sqrt(n_query * nprobe_guess * n_index / (n_index + n_query))
    nlist = 2 ** round(math.log2(max(best, 1.0)))
    return int(max(8, min(nlist, 8192, 2 ** int(math.log2(max(8, n_index // 32))))))


class IVFIndex:
    """An inverted-file index over ``source`` that stores row ids only (see the module docstring)."""

    def __init__(
        self, source: Vectors, nlist: int, *, seed: int, progress: bool = False, desc: str = "IVF"
    ) -> None:
        import faiss
        import torch

        self.source = source
        n, dim = source.n, source.dim
        self.nlist = int(min(nlist, n))
        rng = np.random.default_rng([seed, _TRAIN_RNG])
        self.train_size = int(min(n, TRAIN_ROWS_PER_LIST * self.nlist))
        sample_ids = np.sort(rng.choice(n, size=self.train_size, replace=False))
        sample = source.take(sample_ids).cpu().numpy()
        km = faiss.Kmeans(
            dim,
            self.nlist,
            niter=KMEANS_NITER,
            seed=int(seed) % (2**31),
            max_points_per_centroid=TRAIN_ROWS_PER_LIST + 1,
            min_points_per_centroid=1,
            verbose=False,
        )
        km.train(np.ascontiguousarray(sample, dtype=np.float32))
        count_macs(KMEANS_NITER * self.train_size * self.nlist * dim)
        self.centroids = torch.from_numpy(np.ascontiguousarray(km.centroids)).to(source.device)
        self.c_sq = (self.centroids * self.centroids).sum(1)
        # Assign every indexed row to its nearest centroid, block by block.
        assign = np.empty(n, dtype=np.int64)
        rows = max(1, BLOCK_ELEMENTS // max(self.nlist, dim))
        for start in tqdm(range(0, n, rows), desc=f"{desc}: assign rows", disable=not progress, leave=False):
            x = source.rows(start, start + rows)
            assign[start : start + rows] = partial_dists(x, self.centroids, self.c_sq).argmin(1).cpu().numpy()
        order = np.argsort(assign, kind="stable")
        counts = np.bincount(assign, minlength=self.nlist)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.list_ids = order  # rows of list l: list_ids[offsets[l]:offsets[l + 1]], ascending
        self.desc = desc

    def search(self, queries: Any, k: int, nprobe: int, *, progress: bool = False) -> tuple[Any, Any]:
        """(squared distances, ids) of the ``k`` nearest indexed rows among the ``nprobe`` nearest lists.

        Queries are processed in chunks; within a chunk, each list is gathered once and searched for all
        the chunk's queries that probe it with one GEMM. Missing neighbours (fewer than ``k`` rows in the
        probed lists) come back as ``inf`` / ``-1``.
        """
        import torch

        nq, dev = queries.shape[0], queries.device
        nprobe = int(min(nprobe, self.nlist))
        out_d = torch.full((nq, k), math.inf, device=dev)
        out_i = torch.full((nq, k), -1, dtype=torch.int64, device=dev)
        chunk = max(1, min(nq, BLOCK_ELEMENTS // (nprobe * k * 2)))
        bar = tqdm(total=nq, desc=f"{self.desc}: search", disable=not progress, leave=False, unit="query")
        for qs in range(0, nq, chunk):
            q = queries[qs : qs + chunk]
            q_sq = (q * q).sum(1)
            nc = q.shape[0]
            probe = torch.empty((nc, nprobe), dtype=torch.int64, device=dev)
            crow = max(1, BLOCK_ELEMENTS // self.nlist)
            for cs in range(0, nc, crow):
                probe[cs : cs + crow] = _smallest(
                    partial_dists(q[cs : cs + crow], self.centroids, self.c_sq), nprobe
                )[1]
            flat = probe.reshape(-1).cpu().numpy()
            pair_order = np.argsort(flat, kind="stable")
            starts = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=self.nlist))])
            buf_d = torch.full((nc * nprobe, k), math.inf, device=dev)
            buf_i = torch.full((nc * nprobe, k), -1, dtype=torch.int64, device=dev)
            for lst in np.flatnonzero(np.diff(starts)):
                ids = self.list_ids[self.offsets[lst] : self.offsets[lst + 1]]
                if len(ids) == 0:
                    continue
                pairs_np = pair_order[starts[lst] : starts[lst + 1]]
                pairs = torch.from_numpy(pairs_np).to(dev)
                qi = torch.div(pairs, nprobe, rounding_mode="floor")
                x = self.source.take(ids)
                v, j = _smallest(partial_dists(q[qi], x, (x * x).sum(1)), k)
                v = (v + q_sq[qi, None]).clamp_(min=0.0)
                kk = v.shape[1]
                buf_d[pairs, :kk] = v
                buf_i[pairs, :kk] = torch.from_numpy(ids).to(dev)[j]
            v, j = _smallest(buf_d.view(nc, nprobe * k), k)
            out_d[qs : qs + nc] = v
            out_i[qs : qs + nc] = torch.gather(buf_i.view(nc, nprobe * k), 1, j)
            bar.update(nc)
        bar.close()
        return out_d, out_i


def knn_recall(found_d: Any, true_d: Any, rtol: float = 0.0) -> float:
    """Recall@k measured by distance: the share of the true k nearest matched by a found distance.

    A found neighbour counts when its distance is at most ``(1 + rtol)`` times the true k-th distance
    (plus float32 slack), so ties and duplicate latents never count as misses. ``rtol = 0`` is the
    usual recall; ``rtol > 0`` is the recall of (1 + rtol)-approximate neighbours, which is what bounds the
    error of a distance statistic (the nearest distance of step 1, the median-kNN score of step 3).
    """
    import torch

    kth = true_d[:, -1:] * (1.0 + rtol) ** 2  # squared distances
    slack = 1e-5 * kth.abs() + 1e-6
    hits = (found_d <= kth + slack).sum(1).clamp(max=true_d.shape[1])
    return float((hits.to(torch.float64) / true_d.shape[1]).mean())


def tune_nprobe(
    ivf: IVFIndex,
    probes: Any,
    k: int,
    recall_target: float,
    rec: IndexRecord,
    *,
    recall_rtol: float = DEFAULT_RECALL_RTOL,
    progress: bool = False,
) -> int:
    """Smallest power-of-two ``nprobe`` (capped at ``nlist``) whose recall@k on ``probes`` reaches the target.

    The probes' true neighbours come from an exact search over every indexed row. The recall that decides
    is that of (1 + ``recall_rtol``)-approximate neighbours (see :func:`knn_recall`): a query far from
    every indexed row has many near-equidistant neighbours, and insisting on the exact ones there would
    multiply ``nprobe`` without moving any distance the miner uses by more than ``recall_rtol``. The choice,
    that recall and the strict (rtol = 0) recall are written into ``rec``.
    """
    true_d, _ = exact_knn(ivf.source, probes, k, progress=progress, desc=f"{ivf.desc}: recall probe")
    nprobe = 1
    while True:
        found_d = ivf.search(probes, k, nprobe)[0]
        recall = knn_recall(found_d, true_d, recall_rtol)
        if recall >= recall_target or nprobe >= ivf.nlist:
            break
        nprobe = min(2 * nprobe, ivf.nlist)
    rec.nlist, rec.nprobe, rec.train_size = ivf.nlist, nprobe, ivf.train_size
    rec.recall_target, rec.measured_recall, rec.probe_size = float(recall_target), recall, int(len(probes))
    rec.recall_rtol, rec.strict_recall = float(recall_rtol), knn_recall(found_d, true_d, 0.0)
    if recall < recall_target:
        logger.warning(
            "%s: recall %.3f < target %.3f at nprobe=nlist=%d", ivf.desc, recall, recall_target, nprobe
        )
    return nprobe


def choose_kind(n_index: int, n_query: int, dim: int, index: str) -> tuple[str, str]:
    """("flat" | "ivf", why) for a search of ``n_query`` queries over ``n_index`` rows."""
    if index not in INDEX_CHOICES:
        raise ValueError(f"index={index!r} must be one of {INDEX_CHOICES}.")
    work = n_index * n_query * dim
    if index == "flat":
        return "flat", "index='flat' requested"
    if n_index < MIN_IVF_ROWS:
        return "flat", f"n_index={n_index} < {MIN_IVF_ROWS}: too small for an IVF"
    if index == "ivf":
        return "ivf", "index='ivf' requested"
    if work <= FLAT_MAX_WORK:
        return "flat", f"work {work:.3g} multiply-adds <= FLAT_MAX_WORK={FLAT_MAX_WORK:.3g}"
    return "ivf", f"work {work:.3g} multiply-adds > FLAT_MAX_WORK={FLAT_MAX_WORK:.3g}"


def _chunked(
    queries: Vectors, fn: Callable[[Any], tuple[Any, Any]], *, progress: bool = False, desc: str = ""
) -> tuple[Any, Any]:
    """``fn`` over blocks of :data:`QUERY_CHUNK` query rows (each centred on the fly), concatenated."""
    import torch

    parts = [
        fn(queries.rows(s, s + QUERY_CHUNK))
        for s in tqdm(range(0, queries.n, QUERY_CHUNK), desc=f"{desc}: search", disable=not progress)
    ]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def search(
    source: Vectors,
    queries: Any,
    k: int,
    *,
    stage: str,
    index: str = DEFAULT_INDEX,
    recall_target: float = DEFAULT_RECALL_TARGET,
    recall_rtol: float = DEFAULT_RECALL_RTOL,
    probe_size: int = DEFAULT_PROBE_SIZE,
    nlist: int | None = None,
    seed: int = 0,
    progress: bool = False,
    flat_fn: Callable[[], tuple[Any, Any]] | None = None,
) -> tuple[Any, Any, IndexRecord]:
    """k nearest ``source`` rows of every query through the index :func:`choose_kind` picks, recorded.

    ``flat_fn``, when given, is the caller's own exact search (the miner's FAISS path, kept so that its
    results stay bit-identical); otherwise :func:`exact_knn` is used.
    """

    t0, m0 = time.perf_counter(), gemm_macs()
    if not isinstance(queries, Vectors):
        queries = Vectors(queries, None, queries.device)
    nq, dim = queries.n, source.dim
    kind, reason = choose_kind(source.n, nq, dim, index)
    rec = IndexRecord(
        stage=stage, kind=kind, n_index=source.n, n_query=nq, dim=dim, k=k, device=str(queries.device),
        reason=reason,
    )  # fmt: skip
    if kind == "flat":
        d, i = flat_fn() if flat_fn is not None else _chunked(queries, lambda q: exact_knn(source, q, k))
        rec.seconds, rec.macs = time.perf_counter() - t0, gemm_macs() - m0
        return d, i, rec
    if not 0 < recall_target <= 1:
        raise ValueError(f"recall_target={recall_target!r} must be in (0, 1].")
    ivf = IVFIndex(
        source, nlist or default_nlist(source.n, nq), seed=seed, progress=progress, desc=f"miner {stage}"
    )
    rng = np.random.default_rng([seed, _PROBE_RNG])
    probe_ids = np.sort(rng.choice(nq, size=min(nq, int(probe_size)), replace=False))
    probes = queries.take(probe_ids)
    nprobe = tune_nprobe(ivf, probes, k, recall_target, rec, recall_rtol=recall_rtol, progress=progress)
    d, i = _chunked(queries, lambda q: ivf.search(q, k, nprobe), progress=progress, desc=f"miner {stage}")
    rec.seconds, rec.macs = time.perf_counter() - t0, gemm_macs() - m0
    logger.info("miner %s: %s", stage, rec.to_dict())
    return d, i, rec
