"""Mining Memory Anchors inside a run: encode frames with pi^{n-1}, probe action disagreement, mine, report.

A mixin of :class:`lerobot_anchors.train.loop.ContinualRun`. The miner itself
(:func:`lerobot_anchors.anchors.mine_anchors`) knows nothing of training; this is the glue that feeds it the
run's latents (sharded over ranks, gathered) and writes the per-task mining report and latent PCA plot.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from lerobot_anchors.utils import atomic_write_json, task_seed

logger = logging.getLogger(__name__)


class AnchorMining:
    """Mixin: Memory Anchors of a task boundary, with the policy as it stands before the task."""

    def encode(self, indices: np.ndarray, *, level: float | None, seed: int) -> dict[str, np.ndarray]:
        """Latents (and disagreement) for ``indices``, sharded over ranks and gathered (same everywhere).

        Each frame's denoise noise is seeded by (seed, frame index), so the result does not depend on
        the batch size or the number of processes.
        """
        from accelerate.utils import gather_object

        from lerobot_anchors.adapters import make_adapter
        from lerobot_anchors.adapters.encode import encode_frames

        world, rank = self.accelerator.num_processes, self.accelerator.process_index
        local = encode_frames(
            make_adapter(self.unwrapped),
            self.data,
            np.asarray(indices, dtype=np.int64),
            preprocessor=self.preprocessor,
            batch_size=self.cfg.continual.miner.batch_size,
            level=level,
            generator_seed=seed,
            shard=(rank, world),
            progress=self.show_progress,
        )
        parts = gather_object([local]) if world > 1 else [local]
        out: dict[str, np.ndarray] = {}
        for key in ("latents", "disagreement") if level is not None else ("latents",):
            rows = [p for p in parts if len(p["positions"])]
            full = np.empty((len(indices), *rows[0][key].shape[1:]), dtype=rows[0][key].dtype)
            for p in rows:
                full[p["positions"]] = p[key]
            out[key] = full
        return out

    def mine(self, n: int, past):
        from lerobot.utils.random_utils import seeded_context

        from lerobot_anchors.anchors import mine_anchors

        cc = self.cfg.continual
        mc = cc.miner
        skip = cc.sampler == "anchor_no_disagreement"
        t0 = time.perf_counter()
        new = self.frames[self.order[n]].train
        if mc.max_frames and len(new) > mc.max_frames:
            rng = np.random.default_rng([self.seed, n, 11])
            new = np.sort(rng.choice(new, mc.max_frames, replace=False))
        with seeded_context(task_seed(self.seed, n, 5)):
            old_enc = self.encode(past.indices, level=None, seed=self.seed)
            new_enc = self.encode(new, level=None if skip else mc.denoise_level, seed=self.seed + 1)
            heldout = None
            if not skip and mc.disagreement_threshold == "heldout":
                ho = np.concatenate([self.frames[self.order[j]].heldout for j in range(n)])
                heldout = self.encode(ho, level=mc.denoise_level, seed=self.seed + 2)["disagreement"]
        result = mine_anchors(
            old_enc["latents"],
            new_enc["latents"],
            None if skip else new_enc["disagreement"],
            heldout_disagreement=heldout,
            top_share=mc.disagreement_top_share,
            skip_disagreement=skip,
            k=mc.k,
            reference_size=mc.reference_size,
            seed=task_seed(self.seed, n, 3),
            progress=self.show_progress,
        )
        if self.is_main:
            self._write_mining_report(n, past, new, old_enc, new_enc, result, time.perf_counter() - t0)
        return result

    def _write_mining_report(self, n, past, new, old_enc, new_enc, result, seconds) -> None:
        from lerobot_anchors.eval.plots import plot_latent_pca

        tdir = self.task_dir(n)
        top = result.anchor_indices[:50]
        report = {
            "task_index": n,
            "task": self.order[n],
            "sampler": self.cfg.continual.sampler,
            "seconds": seconds,
            "n_old": len(past.indices),
            "n_new": len(new),
            "summary": result.summary(),
            "thresholds": result.thresholds,
            "fallback": result.fallback,
            "overlap_new_indices": np.asarray(new)[result.overlap_indices],
            "disagreement_new_indices": np.asarray(new)[result.disagreement_indices],
            "new_disagreement": new_enc.get("disagreement"),
            "top_anchors": [
                {
                    "index": int(past.indices[i]),
                    "episode": int(past.episode_ids[i]),
                    "task": self.order[int(past.task_ids[i])],
                    "score": float(result.scores[i]),
                    "frame_index": int(self.data_frame_index(int(past.indices[i]))),
                }
                for i in top
            ],
        }
        atomic_write_json(tdir / "mining_report.json", report)
        try:
            plot_latent_pca(
                old_enc["latents"],
                new_enc["latents"],
                tdir / "latent_pca.png",
                overlap_idx=result.overlap_indices,
                disagreement_idx=result.disagreement_indices,
                anchor_idx=result.anchor_indices[: max(1, len(result.anchor_indices) // 10)],
                old_task_ids=past.task_ids,
                seed=self.seed,
            )
        except Exception:  # noqa: BLE001 - a plot must never kill a training run
            logger.exception("latent PCA plot failed for task %d", n)

    def data_frame_index(self, global_index: int) -> int:
        for s in reversed(self.sources):
            if global_index >= s.frame_offset:
                meta = s.meta
                local = global_index - s.frame_offset
                ep_from = np.asarray(meta.episodes["dataset_from_index"])
                e = int(np.searchsorted(ep_from, local, side="right") - 1)
                return local - int(ep_from[e])
        return -1
