"""Building a task boundary's replay buffer: samplers, GSS, exported sources, hub pushes, buffer stats.

A mixin of :class:`lerobot_anchors.train.loop.ContinualRun`: these methods use the run's sources, task
frames, policy and config, but are kept apart from the training loop because they are one concept (what
to replay), and the loop another (how to train on it).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from lerobot_anchors.config import ContinualConfigError
from lerobot_anchors.utils import atomic_write_json, task_seed

logger = logging.getLogger(__name__)


def _empty_past():
    from lerobot_anchors.samplers import PastData

    z = np.zeros(0, dtype=np.int64)
    return PastData(z, z, z)


class BufferBuilding:
    """Mixin: the replay manifest of each task, identical on every rank."""

    def build_buffer(self, n: int, previous):
        """The replay manifest for task n (identical on every rank)."""
        from lerobot_anchors.samplers import Budget, BufferManifest, build_manifest

        cc = self.cfg.continual
        path = self.task_dir(n) / "buffer_manifest.json"
        if path.exists():
            return BufferManifest.load(path)  # resume: the buffer pi^{n-1} built, not a new one
        if n == 0 or not cc.uses_replay:
            manifest = build_manifest(
                "none",
                self.past_data(max(n, 1)) if n else _empty_past(),
                Budget(0, "frames"),
                seed=self.seed,
                task_index=n,
            )
        elif cc.buffer.source:
            manifest = self._manifest_from_source(n)
        else:
            past = self.past_data(n)
            mining = None
            if cc.needs_miner or cc.miner.measure_concentration:
                mining = self.mine(n, past)
            if cc.sampler == "gss":
                manifest = self._build_gss(n, previous)
            else:
                manifest = build_manifest(
                    cc.sampler,
                    past,
                    Budget(cc.buffer.budget, cc.buffer.unit),
                    seed=self.seed,
                    task_index=n,
                    # Task 0's buffer is always empty ("none"); FixedER extends only its own manifests.
                    previous=previous if previous is not None and previous.sampler == cc.sampler else None,
                    mining=mining if cc.needs_miner else None,
                    anchor_share=cc.miner.anchor_share,
                    removal_share=cc.miner.removal_share,
                    total_tasks=self.n_tasks,
                )
            if mining is not None:
                self._mining = {n: mining}
                if self.is_main:
                    self._write_buffer_stats(n, manifest, past, mining)
        if self.is_main:
            manifest.save(path)
            if cc.buffer.push_to_hub and len(manifest) > 0:
                self._push_buffer(n, manifest)
        self._record_rank_digest(n, manifest)
        return manifest

    def _build_gss(self, n: int, previous):
        """GSS-Greedy: the frames of task n-1 stream past the previous GSS buffer (see train.baselines)."""
        from lerobot_anchors.adapters import make_adapter
        from lerobot_anchors.samplers import Budget, BufferManifest
        from lerobot_anchors.train.baselines import frame_gradients, gss_greedy

        cc = self.cfg.continual
        past = self.past_data(n)
        budget = Budget(cc.buffer.budget, cc.buffer.unit)
        size = budget.resolve_frames(len(past), past.n_episodes)
        prev = previous if previous is not None and previous.sampler == "gss" else None
        kept = np.asarray(prev.indices, dtype=np.int64) if prev is not None else np.zeros(0, np.int64)
        kept_scores = np.asarray(prev.scores, dtype=float) if prev is not None else np.zeros(0)
        rng = np.random.default_rng([self.seed, n, 13])
        stream = rng.permutation(self.frames[self.order[n - 1]].train)[: cc.gss_pool]
        candidates = np.concatenate([kept, stream])
        t0 = time.perf_counter()
        grads = frame_gradients(
            make_adapter(self.unwrapped),
            self.unwrapped,
            self.batch_from_indices,
            candidates,
            seed=task_seed(self.seed, n, 14),
        )
        ids, scores = gss_greedy(
            grads[: len(kept)], kept_scores, grads[len(kept) :], size, seed=task_seed(self.seed, n, 15)
        )
        indices = candidates[ids]
        pos = {int(g): i for i, g in enumerate(past.indices)}
        sel = np.array([pos[int(g)] for g in indices], dtype=np.int64)
        logger.info(
            "GSS buffer at boundary %d: %d frames from %d candidates in %.1f s",
            n,
            len(indices),
            len(candidates),
            time.perf_counter() - t0,
        )
        return BufferManifest(
            indices=indices,
            reasons=np.array(["gss"] * len(indices)),
            scores=scores,
            episode_ids=past.episode_ids[sel],
            task_ids=past.task_ids[sel],
            sampler="gss",
            seed=self.seed,
            task_index=n,
            budget=budget,
            meta={"n_candidates": len(candidates), "n_frames_budget": size},
        )

    def _write_buffer_stats(self, n: int, manifest, past, mining, sample_counts=None) -> None:
        """Anchor concentration of the buffer (Appendix B.5) against pi^{n-1}'s own anchors.

        With ``sample_counts`` (MIR), over the 40 percent of the buffer sampled most during training.
        """
        from lerobot_anchors.eval.metrics import anchor_concentration

        conc = (
            anchor_concentration(manifest.indices, past.indices, mining.scores, sample_counts=sample_counts)
            if len(manifest)
            else float("nan")
        )
        atomic_write_json(
            self.task_dir(n) / "buffer_stats.json",
            {
                "task_index": n,
                "size": len(manifest),
                "counts": manifest.counts(),
                "anchor_concentration": conc,
            },
        )

    def _record_rank_digest(self, n: int, manifest) -> None:
        import hashlib

        digest = hashlib.sha256(np.asarray(manifest.indices, dtype=np.int64).tobytes()).hexdigest()
        atomic_write_json(
            self.task_dir(n) / "ranks" / f"rank{self.accelerator.process_index}.json",
            {"rank": self.accelerator.process_index, "n": len(manifest), "sha256": digest},
        )

    def _source_offsets(self, loaded) -> list[int]:
        """Where each of the buffer's source datasets starts in this run's global index space."""
        by_repo = {s.repo_id: s.frame_offset for s in self.sources}
        offsets = []
        for src in loaded.provenance.get("sources", []):
            if src.get("repo_id") not in by_repo:
                raise ContinualConfigError(
                    f"--continual.buffer.source={self.cfg.continual.buffer.source} was exported from dataset "
                    f"'{src.get('repo_id')}', which this run does not train on ({sorted(by_repo)}); pass that "
                    "dataset with --dataset.repo_id or --continual.datasets."
                )
            offsets.append(by_repo[src["repo_id"]])
        return offsets or [0]

    def _manifest_from_source(self, n: int):
        """Replay exactly the frames of an exported buffer (those of them that are past at task n)."""
        from lerobot_anchors.data.export import load_buffer
        from lerobot_anchors.samplers import Budget, BufferManifest

        source = self.cfg.continual.buffer.source
        if not hasattr(self, "_loaded_buffer"):
            self._loaded_buffer = load_buffer(source)
        loaded = self._loaded_buffer
        indices = np.asarray(loaded.global_indices(self._source_offsets(loaded)), dtype=np.int64)
        every_train = np.concatenate([self.frames[t].train for t in self.order])
        unknown = indices[~np.isin(indices, every_train)]
        if len(unknown):
            raise ContinualConfigError(
                f"--continual.buffer.source={source}: {len(unknown)} of its frames are not training frames of "
                f"this run (e.g. {unknown[:5].tolist()}); use a buffer exported from a run on the same dataset "
                "with the same --continual.heldout_episodes and policy windows."
            )
        past = self.past_data(n)
        pos = {int(g): i for i, g in enumerate(past.indices)}
        keep = np.array([int(g) in pos for g in indices], dtype=bool)
        if not keep.all():
            logger.info(
                "task %d: %d of the source buffer's %d frames are not past frames yet; replaying the rest",
                n,
                int((~keep).sum()),
                len(indices),
            )
        sel = np.array([pos[int(g)] for g in indices[keep]], dtype=np.int64)
        return BufferManifest(
            indices=indices[keep],
            reasons=np.asarray(loaded.reasons)[keep],
            scores=np.asarray(loaded.scores, dtype=float)[keep],
            episode_ids=past.episode_ids[sel],
            task_ids=past.task_ids[sel],
            sampler=f"source:{source}",
            seed=self.seed,
            task_index=n,
            budget=Budget(int(keep.sum()), "frames"),
        )

    def _push_buffer(self, n: int, manifest) -> None:
        from lerobot.datasets.factory import resolve_delta_timestamps

        from lerobot_anchors.data.export import export_buffer, push_buffer

        cc = self.cfg.continual
        repo_id = f"{cc.buffer.push_repo_prefix}_task{n:02d}"
        root = self.task_dir(n) / "buffer_dataset"
        if not (root / "meta" / "info.json").exists():
            export_buffer(
                self.lerobot_datasets,
                manifest=manifest,
                delta_timestamps=resolve_delta_timestamps(self.cfg.policy, self.sources[0].meta),
                offsets=[s.frame_offset for s in self.sources],
                repo_id=repo_id,
                root=root,
                provenance=self._provenance(n),
            )
        push_buffer(root, repo_id)

    def _provenance(self, n: int) -> dict:
        import lerobot_anchors

        return {
            "sources": [
                {"repo_id": s.repo_id, "root": str(s.root) if s.root else None} for s in self.sources
            ],
            "task_index": n,
            "task": self.order[n],
            "sampler": self.cfg.continual.sampler,
            "seed": self.seed,
            "budget": dataclasses.asdict(self.cfg.continual.buffer),
            "miner": dataclasses.asdict(self.cfg.continual.miner),
            "policy_checkpoint": str(self.out / "checkpoints" / "last"),
            "plugin_version": lerobot_anchors.__version__,
        }
