"""Time and peak memory of ``mine_anchors`` on large synthetic pasts, against two baselines.

* ``miner``: ``mine_anchors`` as the trainer calls it (reference-subsampled step-1 quantiles, exact FAISS
  nearest distance, batched FAISS step 3).
* ``exact``: the same code with ``reference_size >= N_old`` (exact quantiles over all old latents,
  still batched).
* ``naive``: a direct transcription of Algorithm 1 with ``scipy.spatial.distance.cdist`` that
  materialises the full (N_new x N_old) and (N_old x |S_OD|) float64 distance matrices. It is skipped
  when its estimated memory exceeds ``--naive-max-gb`` (the machine is shared).

Peak memory is the peak resident set size above the level before each call, sampled every 2 ms by a
background thread (it sees FAISS's C++ allocations, which ``tracemalloc`` would not).

Usage::

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_miner.py --old 200000
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_miner.py --old 1000000
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from lerobot_anchors.anchors import mine_anchors

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def measure(fn: Callable[[], Any]) -> tuple[Any, float, float, float]:
    """(result, wall seconds, process CPU seconds, peak RSS above the starting level in MiB).

    CPU seconds are reported next to wall time because the benchmark machine is shared: wall time
    includes waiting for a core, CPU time does not (all runs use one thread).
    """
    gc.collect()
    base = rss_bytes()
    peak = [base]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_bytes())
            time.sleep(0.002)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    stop.set()
    t.join()
    peak[0] = max(peak[0], rss_bytes())
    return out, dt, cpu, (peak[0] - base) / 2**20


def make_data(n_old: int, n_new: int, dim: int, seed: int) -> dict[str, np.ndarray]:
    """Old tasks as 8 Gaussian clusters; the new task overlaps two of them (one agreeing, one not)."""
    rng = np.random.default_rng(seed)
    centers = rng.standard_normal((10, dim), dtype=np.float32) * 6.0
    old = rng.standard_normal((n_old, dim), dtype=np.float32)
    old += centers[rng.integers(0, 8, n_old)]
    region = rng.integers(0, 3, n_new)  # 0: conflict with cluster 0, 1: shared with cluster 1, 2: new-only
    new = rng.standard_normal((n_new, dim), dtype=np.float32)
    new += centers[np.array([0, 1, 8])[region]]
    dis = np.where(region == 1, 0.1, 1.0) + 0.05 * rng.standard_normal(n_new)
    return {
        "old": old,
        "new": new,
        "dis": np.abs(dis),
        "heldout": np.abs(0.1 + 0.05 * rng.standard_normal(500)),
    }


def naive_mine(old: np.ndarray, new: np.ndarray, dis: np.ndarray, heldout: np.ndarray, k: int, seed: int):
    """Algorithm 1 written the obvious way: full distance matrices, no batching, no FAISS."""
    from scipy.spatial.distance import cdist
    from sklearn.cluster import KMeans

    d = cdist(new, old)
    feats = np.quantile(d, [0.0, 0.01, 0.05, 0.10], axis=1).T
    del d
    labels = KMeans(n_clusters=2, n_init=8, random_state=seed).fit_predict(feats)
    means = [feats[labels == c].mean() for c in (0, 1)]
    overlap = np.flatnonzero(labels == int(np.argmin(means)))
    thr = heldout.mean() + 2 * heldout.std()
    od = overlap[dis[overlap] > thr]
    if len(od) == 0:
        od = overlap
    d3 = cdist(old, new[od])
    scores = np.median(np.sort(d3, axis=1)[:, : min(k, len(od))], axis=1)
    return feats, overlap, od, np.argsort(scores, kind="stable")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", type=int, nargs="+", default=[200_000], help="old-frame counts to benchmark")
    ap.add_argument("--new", type=int, default=500, help="new-frame count")
    ap.add_argument("--dim", type=int, default=32)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--reference-size", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--naive-max-gb", type=float, default=2.0, help="skip the naive baseline above this")
    ap.add_argument("--skip-exact", action="store_true", help="skip the exact-quantile baseline")
    args = ap.parse_args()

    # Warm-up: import FAISS / scikit-learn and touch their code paths outside the measurements.
    warm = make_data(2000, 50, args.dim, args.seed)
    mine_anchors(warm["old"], warm["new"], warm["dis"], heldout_disagreement=warm["heldout"], n_anchors=5)
    naive_mine(warm["old"], warm["new"], warm["dis"], warm["heldout"], args.k, args.seed)
    print(f"threads: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')} | new={args.new} dim={args.dim}")
    for n_old in args.old:
        data = make_data(n_old, args.new, args.dim, args.seed)
        m = math.ceil(0.01 * n_old)
        kw = {"heldout_disagreement": data["heldout"], "n_anchors": m, "k": args.k, "seed": args.seed}
        old, new, dis = data["old"], data["new"], data["dis"]
        res, t_ours, c_ours, mem_ours = measure(
            partial(mine_anchors, old, new, dis, reference_size=args.reference_size, **kw)
        )
        print(
            f"\nN_old={n_old:,}: miner  {t_ours:7.2f} s (cpu {c_ours:6.2f} s)  peak +{mem_ours:8.1f} MiB  "
            f"(input old latents {data['old'].nbytes / 2**20:.0f} MiB) summary={res.summary()}"
        )
        rows = {"miner": (t_ours, c_ours, mem_ours)}
        if not args.skip_exact:
            ex, t_ex, c_ex, mem_ex = measure(partial(mine_anchors, old, new, dis, reference_size=n_old, **kw))
            rel = (
                np.abs(res.quantile_features[:, 1:] - ex.quantile_features[:, 1:])
                / ex.quantile_features[:, 1:]
            )
            agree = np.isin(res.anchor_indices, ex.anchor_indices).mean()
            print(
                f"  exact  {t_ex:7.2f} s (cpu {c_ex:6.2f} s)  peak +{mem_ex:8.1f} MiB | quantile mean rel. err of miner vs exact "
                f"{rel.mean():.3%}, same overlap set: {np.array_equal(res.overlap_indices, ex.overlap_indices)}, "
                f"top-{m} anchors shared: {agree:.1%}"
            )
            rows["exact"] = (t_ex, c_ex, mem_ex)
        est_gb = 2 * 8 * args.new * n_old / 1e9  # cdist float64 + np.quantile's partitioned copy
        if est_gb > args.naive_max_gb:
            print(f"  naive  skipped: needs ~{est_gb:.1f} GB (> --naive-max-gb={args.naive_max_gb})")
        else:
            (feats, overlap, od, ranking), t_nv, c_nv, mem_nv = measure(
                partial(naive_mine, old, new, dis, data["heldout"], args.k, args.seed)
            )
            agree = np.isin(res.anchor_indices, ranking[:m]).mean()
            print(
                f"  naive  {t_nv:7.2f} s (cpu {c_nv:6.2f} s)  peak +{mem_nv:8.1f} MiB | same overlap set: "
                f"{np.array_equal(res.overlap_indices, overlap)}, top-{m} anchors shared: {agree:.1%}"
            )
            rows["naive"] = (t_nv, c_nv, mem_nv)
        for name, (t, cpu, mem) in rows.items():
            if name != "miner":
                print(
                    f"  ratio {name}/miner: wall x{t / t_ours:.2f}, cpu x{cpu / c_ours:.2f}, peak memory x{mem / max(mem_ours, 1e-9):.2f}"
                )
        del data, res, old, new, dis
        gc.collect()


if __name__ == "__main__":
    main()
