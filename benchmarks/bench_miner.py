"""The Memory Anchor miner at scale, against a naive exact miner run in the same process (issue 13).

Subcommands, one process each:

* ``a``: 135 000 old x 15 000 new x 512-d (LIBERO-Goal-sized, ResNet-18 latents). ``mine_anchors`` against
  the naive exact miner: speed-up and top-10 % anchor overlap.
* ``b``: 1 000 000 old x 100 000 new x 512-d: wall time, peak RSS against the latent bytes; then the anchor
  overlap with the naive exact miner on a 10x smaller copy of the same distribution.
* ``c``: the share of a continual run's wall time spent encoding + mining, from the ``seconds`` of the
  ``mining_report.json`` files of a run directory (``--run-dir``) against the run's wall time.

Each of ``a`` / ``b`` first measures this machine's single-process GEMM rate (torch ``matmul``, float32) and
gives every miner's *GEMM-bound time* (its counted distance multiply-adds at that rate) and the kernel's
share of its wall time.

The naive exact miner is Algorithm 1 written directly, but blocked so that it fits in memory: full
distance rows from each new frame to every old frame (GEMM), exact quantiles of each full row
(``np.quantile``: one partition for all four statistics, faster than one ``kthvalue`` per quantile), the
same 2-means, the mu + 2 sigma threshold, and exact median-kNN of every old frame to the disagreement set.

Synthetic latents (:func:`make_latents`) imitate a policy encoder on a homogeneous suite: each task's frames
lie on a smooth low-dimensional trajectory manifold (phase along the episode x per-episode variation)
embedded in 512-d, plus isotropic noise; all tasks share a scene offset. The new task retraces part of old
task 1 (a shared sub-trajectory: low disagreement), part of old task 0 at other phases (the conflict: high
disagreement), and a region of its own.

Usage (one thread: the machine is shared)::

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_miner.py a
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_miner.py b
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_miner.py c --run-dir outputs/demo
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

PAGE = os.sysconf("SC_PAGE_SIZE")


# --------------------------------------------------------------------------------------------------
# measurement
# --------------------------------------------------------------------------------------------------


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def peak_rss_bytes() -> int:
    """VmHWM: the process's peak resident set size since start."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def measure(fn: Callable[[], Any]) -> dict[str, Any]:
    """Result, wall / CPU seconds, and the peak RSS (sampled every 5 ms) above the level before the call."""
    gc.collect()
    base = rss_bytes()
    peak = [base]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_bytes())
            time.sleep(0.005)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stop.set()
    t.join()
    return {
        "out": out,
        "wall": wall,
        "cpu": cpu,
        "peak_extra_mib": (max(peak[0], rss_bytes()) - base) / 2**20,
    }


def gemm_rate() -> tuple[float, float]:
    """Multiply-adds per CPU second and per wall second of a float32 (4096 x 512) @ (512 x 4096) matmul.

    Best of 5. The CPU-second rate is what one core delivers while it runs this process; on a shared
    machine the wall-second rate also counts waiting for a core.
    """
    import torch

    a, b = torch.rand(4096, 512), torch.rand(512, 4096)
    a @ b
    best_cpu = best_wall = math.inf
    for _ in range(5):
        t0, c0 = time.perf_counter(), time.process_time()
        a @ b
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    macs = 4096 * 4096 * 512
    return macs / best_cpu, macs / best_wall


# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------


def make_latents(
    n_old: int, n_new: int, dim: int, seed: int, *, n_tasks: int = 8, ep_len: int = 120
) -> dict[str, np.ndarray]:
    """Clustered latents with partial overlap (see the module docstring), float32, built in chunks.

    Peak memory is the output arrays plus one chunk, so the 1 M x 512 case needs ~2.3 GB, not several.
    """
    rng = np.random.default_rng(seed)
    m = 16  # manifold features: 6 phase harmonics (sin, cos) + 4 per-episode factors
    scene = rng.standard_normal(dim).astype(np.float32) * 2.0
    task_vec = rng.standard_normal((n_tasks + 1, dim)).astype(np.float32) * 0.9  # last: the new task
    embed = rng.standard_normal((n_tasks + 1, m, dim)).astype(np.float32) / math.sqrt(m) * 1.6
    noise = 0.35

    def fill(out: np.ndarray, task: np.ndarray, phase: np.ndarray, ep_factor: np.ndarray) -> None:
        h = np.arange(1, 7, dtype=np.float32)
        f = np.concatenate(
            [np.sin(np.pi * phase[:, None] * h), np.cos(np.pi * phase[:, None] * h), ep_factor], axis=1
        ).astype(np.float32)
        out[:] = rng.standard_normal(out.shape, dtype=np.float32)
        out *= noise
        out += scene
        for t in np.unique(task):
            sel = task == t
            out[sel] += task_vec[t] + f[sel] @ embed[t]

    old = np.empty((n_old, dim), dtype=np.float32)
    n_ep = math.ceil(n_old / ep_len)
    ep_task = rng.integers(0, n_tasks, n_ep)
    ep_fac = rng.standard_normal((n_ep, 4)).astype(np.float32) * 0.5
    chunk = 1 << 15
    for s in range(0, n_old, chunk):
        i = np.arange(s, min(n_old, s + chunk))
        ep = i // ep_len
        fill(old[s : s + len(i)], ep_task[ep], (i % ep_len) / (ep_len - 1), ep_fac[ep])
    old_task = ep_task[np.arange(n_old) // ep_len]

    # New task: per frame, phase p in [0, 1]. p < 0.35: retraces old task 1 at phases [0, 0.5] (shared);
    # 0.35 <= p < 0.55: old task 0 at phases [0.6, 0.9] (conflict); p >= 0.55: its own manifold.
    new = np.empty((n_new, dim), dtype=np.float32)
    n_ep_new = math.ceil(n_new / ep_len)
    fac_new = rng.standard_normal((n_ep_new, 4)).astype(np.float32) * 0.5
    region = np.empty(n_new, dtype=np.int64)
    for s in range(0, n_new, chunk):
        i = np.arange(s, min(n_new, s + chunk))
        p = (i % ep_len) / (ep_len - 1)
        reg = np.where(p < 0.35, 0, np.where(p < 0.55, 1, 2))
        task = np.array([1, 0, n_tasks])[reg]
        phase = np.where(reg == 0, p / 0.35 * 0.5, np.where(reg == 1, 0.6 + (p - 0.35) / 0.2 * 0.3, p))
        fill(new[s : s + len(i)], task, phase.astype(np.float32), fac_new[i // ep_len])
        region[s : s + len(i)] = reg
    dis = np.abs(np.where(region == 0, rng.normal(0.1, 0.03, n_new), rng.normal(1.0, 0.1, n_new)))
    heldout = np.abs(rng.normal(0.1, 0.05, 2000))
    return {"old": old, "new": new, "dis": dis, "heldout": heldout, "region": region, "old_task": old_task}


# --------------------------------------------------------------------------------------------------
# the naive exact miner
# --------------------------------------------------------------------------------------------------


def naive_mine(
    old: np.ndarray, new: np.ndarray, dis: np.ndarray, heldout: np.ndarray, *, k: int, seed: int
) -> dict[str, np.ndarray]:
    """Algorithm 1, exact: full distance rows, exact quantiles, 2-means, threshold, exact median-kNN."""
    import torch
    from sklearn.cluster import KMeans

    from lerobot_anchors.anchors.index import count_macs

    old_t = torch.from_numpy(old)
    old_sq = (old_t * old_t).sum(1)
    rows = max(1, (1 << 25) // old.shape[0])  # 128 MiB distance rows per block
    feats = np.empty((new.shape[0], 4), dtype=np.float64)
    for s in range(0, new.shape[0], rows):
        q = torch.from_numpy(new[s : s + rows])
        count_macs(q.shape[0] * old.shape[0] * old.shape[1])
        d = torch.addmm(old_sq[None, :], q, old_t.T, alpha=-2.0).add_((q * q).sum(1)[:, None])
        d = d.clamp_(min=0).sqrt_().numpy()
        feats[s : s + rows] = np.quantile(d, [0.0, 0.01, 0.05, 0.10], axis=1).T
        del d
    labels = KMeans(n_clusters=2, n_init=8, random_state=seed).fit_predict(feats)
    means = [feats[labels == c].mean() for c in (0, 1)]
    overlap = np.flatnonzero(labels == int(np.argmin(means)))
    od = overlap[dis[overlap] > heldout.mean() + 2 * heldout.std()]
    if len(od) == 0:
        od = overlap
    tgt = torch.from_numpy(np.ascontiguousarray(new[od]))
    tgt_sq = (tgt * tgt).sum(1)
    kk = min(k, len(od))
    scores = np.empty(old.shape[0])
    rows = max(1, (1 << 24) // len(od))
    for s in range(0, old.shape[0], rows):
        q = old_t[s : s + rows]
        count_macs(q.shape[0] * len(od) * old.shape[1])
        d = torch.addmm(tgt_sq[None, :], q, tgt.T, alpha=-2.0).add_((q * q).sum(1)[:, None])
        scores[s : s + rows] = np.median(d.clamp_(min=0).sqrt_().topk(kk, 1, largest=False)[0].numpy(), 1)
    return {"features": feats, "overlap": overlap, "od": od, "ranking": np.argsort(scores, kind="stable")}


def naive_step1_rows(old: np.ndarray, new: np.ndarray, *, kthvalue: bool) -> float:
    """CPU seconds of the naive step 1 on ``new`` rows: np.quantile, or one torch.kthvalue per quantile.

    ``kthvalue=True`` is the issue's literal baseline ("full distance rows + kthvalue quantiles", nearest
    rank); the default naive miner uses one np.quantile partition per row, which is faster.
    """
    import torch

    old_t = torch.from_numpy(old)
    old_sq = (old_t * old_t).sum(1)
    rows = max(1, (1 << 25) // old.shape[0])
    ranks = [max(1, math.ceil(q * old.shape[0])) for q in (0.01, 0.05, 0.10)]
    c0 = time.process_time()
    for s in range(0, new.shape[0], rows):
        q = torch.from_numpy(new[s : s + rows])
        d = torch.addmm(old_sq[None, :], q, old_t.T, alpha=-2.0).add_((q * q).sum(1)[:, None])
        d = d.clamp_(min=0).sqrt_()
        if kthvalue:
            _ = [d.min(1).values] + [torch.kthvalue(d, r, dim=1).values for r in ranks]
        else:
            np.quantile(d.numpy(), [0.0, 0.01, 0.05, 0.10], axis=1)
    return time.process_time() - c0


def top_overlap(ours: np.ndarray, exact: np.ndarray, share: float = 0.10) -> float:
    m = math.ceil(share * len(exact))
    return float(np.isin(ours[:m], exact[:m]).mean())


def report_run(name: str, r: dict[str, Any], rate: float, macs: int) -> None:
    bound = macs / rate
    print(
        f"  {name:<34} wall {r['wall']:8.2f} s  cpu {r['cpu']:8.2f} s  peak +{r['peak_extra_mib']:7.0f} MiB | "
        f"distance GEMMs {macs / 1e9:8.1f} G multiply-adds = {bound:7.2f} s at the GEMM rate "
        f"= {bound / r['cpu']:.0%} of its CPU time"
    )


def run_miner(data: dict[str, np.ndarray], **kw: Any) -> tuple[dict[str, Any], int]:
    from lerobot_anchors.anchors import mine_anchors
    from lerobot_anchors.anchors.index import gemm_macs

    m0 = gemm_macs()
    r = measure(
        lambda: mine_anchors(
            data["old"], data["new"], data["dis"], heldout_disagreement=data["heldout"], seed=0, **kw
        )
    )
    return r, gemm_macs() - m0


def run_naive(data: dict[str, np.ndarray], k: int = 10) -> tuple[dict[str, Any], int]:
    from lerobot_anchors.anchors.index import gemm_macs

    m0 = gemm_macs()
    r = measure(lambda: naive_mine(data["old"], data["new"], data["dis"], data["heldout"], k=k, seed=0))
    return r, gemm_macs() - m0


def describe(res: Any) -> str:
    parts = []
    for rec in res.index:
        extra = ""
        if rec["kind"] == "ivf":
            extra = (
                f" nlist={rec['nlist']} nprobe={rec['nprobe']} recall={rec['measured_recall']:.3f}"
                f"/{rec['recall_target']} (probe {rec['probe_size']})"
            )
        parts.append(f"{rec['stage']}: {rec['kind']}{extra} {rec['seconds']:.1f}s")
    return "; ".join(parts)


def compare(name: str, res: Any, naive: dict[str, np.ndarray]) -> None:
    print(
        f"  {name}: |S_ID| {len(res.overlap_indices)} vs {len(naive['overlap'])} (same set: "
        f"{np.array_equal(res.overlap_indices, naive['overlap'])}), |S_OD| {len(res.disagreement_indices)} vs "
        f"{len(naive['od'])}, top-10 % anchor overlap with exact: "
        f"{top_overlap(res.anchor_indices, naive['ranking']):.4f}, top-1 %: "
        f"{top_overlap(res.anchor_indices, naive['ranking'], 0.01):.4f}"
    )
    print(f"    index: {describe(res)}")


def warm_up() -> None:
    """Import torch / FAISS / scikit-learn and touch every code path outside the measurements."""
    from lerobot_anchors.anchors import mine_anchors

    d = make_latents(6000, 600, 32, 1)
    for index in ("flat", "ivf"):
        mine_anchors(d["old"], d["new"], d["dis"], heldout_disagreement=d["heldout"], index=index, seed=0)
    naive_mine(d["old"], d["new"], d["dis"], d["heldout"], k=10, seed=0)


def header(args: argparse.Namespace) -> float:
    import torch

    rate, rate_wall = gemm_rate()
    print(
        f"threads: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')} torch={torch.get_num_threads()} | "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores | GEMM rate (float32 torch matmul, "
        f"one thread) {rate / 1e9:.1f} G multiply-adds per CPU second ({2 * rate / 1e9:.1f} GFLOP/s), "
        f"{rate_wall / 1e9:.1f} G per wall second"
    )
    return rate


# --------------------------------------------------------------------------------------------------
# subcommands
# --------------------------------------------------------------------------------------------------


def cmd_a(args: argparse.Namespace) -> None:
    warm_up()
    rate = header(args)
    data = make_latents(args.old, args.new, args.dim, args.seed)
    print(f"(a) {args.old:,} old x {args.new:,} new x {args.dim}-d, k=10")
    runs = {}
    for ref in args.reference_sizes:
        r, macs = run_miner(data, n_anchors=args.old, reference_size=ref)
        runs[ref] = r
        report_run(f"mine_anchors reference_size={ref}", r, rate, macs)
    nv, macs = run_naive(data)
    report_run("naive exact", nv, rate, macs)
    for ref, r in runs.items():
        compare(f"reference_size={ref}", r["out"], nv["out"])
        print(f"    speed-up vs naive: cpu x{nv['cpu'] / r['cpu']:.1f}, wall x{nv['wall'] / r['wall']:.1f}")
    if args.kthvalue_rows:
        rows = data["new"][: args.kthvalue_rows]
        t_q = naive_step1_rows(data["old"], rows, kthvalue=False)
        t_k = naive_step1_rows(data["old"], rows, kthvalue=True)
        est = nv["cpu"] + (t_k - t_q) * args.new / len(rows)
        print(
            f"  literal kthvalue naive (issue text), step 1 timed on {len(rows)} new rows: kthvalue {t_k:.2f} s vs "
            f"np.quantile {t_q:.2f} s CPU -> whole kthvalue naive ~ {est:.0f} s CPU (estimate); speed-up of "
            + ", ".join(f"reference_size={ref}: x{est / r['cpu']:.1f}" for ref, r in runs.items())
        )


def cmd_b(args: argparse.Namespace) -> None:
    warm_up()
    rate = header(args)
    data = make_latents(args.old, args.new, args.dim, args.seed)
    latent_bytes = data["old"].nbytes + data["new"].nbytes
    base_rss = rss_bytes()
    print(
        f"(b) {args.old:,} old x {args.new:,} new x {args.dim}-d: latents {latent_bytes / 1e9:.2f} GB, "
        f"process RSS before mining {base_rss / 1e9:.2f} GB (of which imports "
        f"{(base_rss - latent_bytes) / 1e9:.2f} GB), peak RSS so far {peak_rss_bytes() / 1e9:.2f} GB"
    )
    ref = args.reference_sizes[0]
    r, macs = run_miner(data, n_anchors=math.ceil(0.1 * args.old), reference_size=ref)
    report_run(f"mine_anchors reference_size={ref}", r, rate, macs)
    print(f"    index: {describe(r['out'])}")
    print(f"    timings: {r['out'].timings}")
    hwm = peak_rss_bytes()
    print(
        f"  peak RSS of the process {hwm / 1e9:.2f} GB = {hwm / latent_bytes:.2f}x the latent bytes "
        f"(target <= 1.5x); the miner's own peak above the latents: +{r['peak_extra_mib']:.0f} MiB = "
        f"{r['peak_extra_mib'] * 2**20 / latent_bytes:.2f}x"
    )
    del data, r
    gc.collect()
    small = make_latents(args.old // 10, args.new // 10, args.dim, args.seed)
    print(f"  10x smaller copy: {args.old // 10:,} old x {args.new // 10:,} new")
    rs, macs = run_miner(small, n_anchors=args.old // 10, reference_size=ref)
    report_run(f"mine_anchors reference_size={ref}", rs, rate, macs)
    nv, macs = run_naive(small)
    report_run("naive exact", nv, rate, macs)
    compare("10x smaller copy", rs["out"], nv["out"])
    print(f"    speed-up vs naive: cpu x{nv['cpu'] / rs['cpu']:.1f}, wall x{nv['wall'] / rs['wall']:.1f}")


def cmd_c(args: argparse.Namespace) -> None:
    """Share of a run's wall time in encoding + mining, from its mining reports and timing files."""
    run = Path(args.run_dir)
    reports = sorted(run.rglob("mining_report.json"))
    if not reports:
        raise SystemExit(
            f"no mining_report.json under {run}; run a continual run with an anchor sampler first"
        )
    mining = [json.loads(p.read_text()).get("seconds", 0.0) for p in reports]
    wall = args.wall_s
    if wall is None:
        stamps = [p.stat().st_mtime for p in run.rglob("*") if p.is_file()]
        wall = max(stamps) - min(stamps)
        print("  run wall time from the first / last file written under the run dir (approximate)")
    print(
        f"(c) {run}: {len(reports)} task boundaries mined, encode + mine {sum(mining):.1f} s "
        f"(per boundary: {', '.join(f'{s:.1f}' for s in mining)}) of {wall:.1f} s wall = "
        f"{sum(mining) / wall:.1%} (target <= 5 %)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, old, new in (("a", 135_000, 15_000), ("b", 1_000_000, 100_000)):
        p = sub.add_parser(name)
        p.add_argument("--old", type=int, default=old)
        p.add_argument("--new", type=int, default=new)
        p.add_argument("--dim", type=int, default=512)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument(
            "--reference-sizes", type=int, nargs="+", default=[4096, 20_000] if name == "a" else [4096],
            help="step-1 reference subsample sizes to run mine_anchors with",
        )  # fmt: skip
        p.add_argument(
            "--kthvalue-rows", type=int, default=0,
            help="also time the issue's literal kthvalue naive step 1 on this many new rows and extrapolate",
        )  # fmt: skip
    p = sub.add_parser("c")
    p.add_argument("--run-dir", required=True)
    p.add_argument(
        "--wall-s", type=float, default=None, help="the run's wall time (default: from file times)"
    )
    args = ap.parse_args()
    {"a": cmd_a, "b": cmd_b, "c": cmd_c}[args.cmd](args)


if __name__ == "__main__":
    main()
