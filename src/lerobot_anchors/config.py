"""The ``continual`` config group, as draccus dataclasses.

Every field is reachable from the command line as ``--continual.<field>=...`` (nested groups as
``--continual.buffer.budget=...``), both through ``lerobot-train`` (when a ``--continual`` flag is
present) and through our own ``lerobot-continual-train``.

Validation is split in two, both run before any frame is loaded:

* :meth:`ContinualConfig.validate` checks values alone (choices, ranges, signs).
* :func:`validate_tasks_against_dataset` checks the task list against a dataset's metadata
  (``meta/tasks.parquet``), which is cheap and does not touch any frame.

Every error is a :class:`ContinualConfigError` whose message names the flag and what is allowed,
because the user's fix is always "change this flag".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import ClassVar

# The miner's and the kNN search's defaults live with them (the miner knows nothing of this config); the
# flags take them.
from lerobot_anchors.anchors.index import (
    DEFAULT_INDEX,
    DEFAULT_PROBE_SIZE,
    DEFAULT_RECALL_RTOL,
    DEFAULT_RECALL_TARGET,
    INDEX_CHOICES,
)
from lerobot_anchors.anchors.miner import DEFAULT_K, DEFAULT_REFERENCE_SIZE, DEFAULT_TOP_SHARE
from lerobot_anchors.checks import check_choice, check_int, check_share
from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.samplers.budget import BUDGET_UNITS, Budget

VIDEO_CACHES = ("memory", "memmap")  # --continual.video_cache

DISAGREEMENT_THRESHOLDS: tuple[str, ...] = ("heldout", "top_share")
TASK_CONDITIONINGS: tuple[str, ...] = ("onehot", "language")

__all__ = [
    "BUDGET_UNITS",
    "DISAGREEMENT_THRESHOLDS",
    "BufferConfig",
    "ContinualConfig",
    "ContinualConfigError",
    "ContinualEvalConfig",
    "MinerConfig",
    "validate_tasks_against_dataset",
]


@dataclass
class BufferConfig:
    """How big the replay buffer is and where it comes from."""

    # Size of the buffer at each task boundary, in ``unit``s. ``fraction`` is a share of all past
    # (training) frames, so the buffer grows with the number of past tasks (the paper's "1 percent of past
    # data"); ``frames`` / ``episodes`` are a fixed total (the paper's "1000 memories").
    budget: float = 0.05
    unit: str = "fraction"
    # Load the replay set from an exported anchor buffer (a local LeRobotDataset root or a hub repo
    # id) instead of building it; see ``lerobot_anchors.data.export``.
    source: str | None = None
    # How --continual.buffer.source is replayed (docs/buffers.md, "Replaying a buffer without its source
    # data"). ``frames``: the export's own frames (it holds every selected frame and its window context,
    # videos decoded to images), opened as an extra data source after this run's datasets, so the source
    # dataset is not needed; they are knowledge from elsewhere and replayed at every task, task 0 included.
    # ``provenance``: map them back to this run's source datasets (which must be the ones the buffer was
    # exported from) and replay them once they are past frames. ``auto``: provenance when every source
    # dataset the export names is one of this run's, with the same content hash and frame count, else frames.
    source_mode: str = "auto"
    # Push each task's buffer to the hub as it is built (``<push_repo_prefix>_task<N>``).
    push_to_hub: bool = False
    push_repo_prefix: str | None = None

    SOURCE_MODES: ClassVar[tuple[str, ...]] = ("auto", "frames", "provenance")

    def validate(self) -> None:
        check_choice("continual.buffer.unit", self.unit, BUDGET_UNITS)
        check_choice("continual.buffer.source_mode", self.source_mode, self.SOURCE_MODES)
        if self.source_mode != "auto" and not self.source:
            raise ContinualConfigError(
                f"--continual.buffer.source_mode={self.source_mode} has no effect without "
                "--continual.buffer.source=<export root or repo id>; pass one, or drop the flag."
            )
        if isinstance(self.budget, bool) or not isinstance(self.budget, int | float) or not math.isfinite(self.budget):
            raise ContinualConfigError(
                f"--continual.buffer.budget={self.budget!r} is not a number; pass a size >= 0 "
                f"(in --continual.buffer.unit={self.unit})."
            )
        try:  # the one definition of a valid budget is Budget's own
            Budget(self.budget, self.unit)
        except ValueError as e:
            raise ContinualConfigError(f"--continual.buffer.budget={self.budget!r}: {e}") from None
        if self.push_to_hub and not self.push_repo_prefix:
            raise ContinualConfigError(
                "--continual.buffer.push_to_hub=true needs --continual.buffer.push_repo_prefix=<user>/<name>."
            )


@dataclass
class MinerConfig:
    """Memory Anchor miner settings (paper §4, Appendix B.1)."""

    # Noise level of the noise -> denoise probe, as a fraction of the noise schedule (paper: step 20 of
    # a 100-step schedule = 0.2). Flow-matching policies read it as the flow time t0.
    denoise_level: float = 0.2
    # Step 2's rule. ``heldout``: mu + 2 sigma of the disagreement on held-out old-task frames (the
    # paper's default); ``top_share``: the top ``disagreement_top_share`` of overlap frames (the paper's
    # VLA setting). Unset: the policy's default (heldout for diffusion, top_share for pi0/pi05/smolvla).
    disagreement_threshold: str | None = None
    disagreement_top_share: float = DEFAULT_TOP_SHARE
    # Step 2 compares the denoised and the label action chunk over this many steps from the current
    # frame's action (0 = the whole chunk, the paper's ||a_hat - a||). Why: when episodes are short compared
    # with the chunk (fetch_goals' ~22 frames vs horizon 16), every frame's full chunk reaches into the
    # goal-dependent part and step 2 passes the whole overlap set; a short window (e.g. 4 of 16 steps)
    # localises the disagreement values in time (docs/results/step2_fetch_goals_carry.md: there it changed
    # the top_share selection, not the mu + 2 sigma one). Held-out and new frames use the same window.
    disagreement_steps: int = 0
    # k of the median-kNN score of step 3.
    k: int = DEFAULT_K
    # Old latents used for step-1 quantiles; above this, a seeded reference subsample is used.
    reference_size: int = DEFAULT_REFERENCE_SIZE
    # Cap on the new-task frames probed for action disagreement (the costly part); 0 = all frames.
    max_frames: int = 0
    # Batch size for latent encoding and the denoise probe.
    batch_size: int = 256
    # Also mine with samplers that do not need it (random, fixed, ...), to report the anchor
    # concentration of their buffers (Appendix B.5) in each task's buffer_stats.json and metrics.json.
    measure_concentration: bool = False
    # Mine every boundary a second time with other seeds (new-frame subsample, probe noise, bootstrap of the
    # held-out frames, reference subsample, k-means) and report each buffer's anchor concentration against it
    # (anchor_concentration_independent in buffer_stats.json / metrics.json), so it is not true by construction.
    independent_concentration: bool = False
    # Step-1 nearest-neighbour / step-3 kNN search: auto (exact below a work threshold, IVF above), flat
    # (always exact) or ivf. The choice, nprobe and the measured recall are in each mining report.
    index: str = DEFAULT_INDEX
    # IVF: the smallest power-of-two nprobe whose recall@k on a probe sample reaches this.
    recall_target: float = DEFAULT_RECALL_TARGET
    # IVF recall counts a neighbour within (1 + recall_rtol) x the true k-th distance; 0 = strict.
    recall_rtol: float = DEFAULT_RECALL_RTOL
    # Queries of the IVF recall check.
    probe_size: int = DEFAULT_PROBE_SIZE
    # Memory the miner may use, latents included, in GB; mining refuses to start above it (with the
    # estimate and the fix). 0 = no check.
    memory_limit_gb: float = 0.0
    # Cache old-frame latents per (checkpoint, frame) under <output_dir>/latent_cache, so a resumed run
    # does not re-encode them.
    latent_cache: bool = True

    def validate(self) -> None:
        check_share("continual.miner.denoise_level", self.denoise_level)
        check_share("continual.miner.disagreement_top_share", self.disagreement_top_share)
        if self.disagreement_threshold is not None:
            check_choice(
                "continual.miner.disagreement_threshold", self.disagreement_threshold, DISAGREEMENT_THRESHOLDS
            )
        for name in ("k", "reference_size", "batch_size"):
            if getattr(self, name) < 1:
                raise ContinualConfigError(f"--continual.miner.{name}={getattr(self, name)!r} must be >= 1.")
        if self.max_frames < 0:
            raise ContinualConfigError(
                f"--continual.miner.max_frames={self.max_frames!r} must be >= 0 (0 = no cap)."
            )
        steps = self.disagreement_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ContinualConfigError(
                f"--continual.miner.disagreement_steps={steps!r} must be a whole number >= 0: the chunk steps "
                "step 2 compares from the current frame's action (0 = the whole chunk)."
            )
        check_choice("continual.miner.index", self.index, INDEX_CHOICES)
        check_share("continual.miner.recall_target", self.recall_target)
        check_int("continual.miner.probe_size", self.probe_size)
        for name in ("recall_rtol", "memory_limit_gb"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ContinualConfigError(f"--continual.miner.{name}={value!r} must be a number >= 0.")


@dataclass
class ContinualEvalConfig:
    """Evaluation of every seen task after each task, in the LeRobot env given by ``--env.type``."""

    enable: bool = True
    n_episodes: int = 10
    batch_size: int = 10
    # Episode i of an evaluation uses seed ``seed + i``: the same resets after every task.
    seed: int = 100_000
    # Also evaluate tasks not yet trained (zero-shot entries of the success matrix).
    all_tasks: bool = False
    # Held-out behaviour-cloning loss matrix (cheap proxy of the success matrix).
    heldout_loss: bool = True

    def validate(self) -> None:
        for name in ("n_episodes", "batch_size"):
            if getattr(self, name) < 1:
                raise ContinualConfigError(f"--continual.eval.{name}={getattr(self, name)!r} must be >= 1.")


@dataclass
class ContinualBaseConfig:
    """Everything that makes a LeRobot training run continual (the strategies' option groups are added
    to it by :func:`_build_continual_config`)."""

    # Replay strategy (registered in lerobot_anchors.samplers.registry): none (no replay), fixed
    # (FixedER), random (RandER), anchor (AnchorER), random_minus_anchors (removal study),
    # anchor_no_disagreement (ablation), mir (MIR), gss (GSS-Greedy), joint (every task at once: the
    # upper-bound reference and multi-dataset training), or one added by a plugin package.
    # Its own options are --continual.<sampler>.*.
    sampler: str = "none"
    # Task strings of ``--dataset.repo_id`` (as in its ``meta/tasks.parquet``), trained in this order.
    tasks: list[str] = field(default_factory=list)
    # Alternatively several local datasets with identical features, one per task: entries are
    # ``repo_id`` or ``repo_id@root``. Each dataset's episodes form one task (named by its task string).
    datasets: list[str] = field(default_factory=list)
    # A named order: when set, a permutation of ``tasks`` drawn with this seed (the paper's
    # three-order protocol uses order_seed=0,1,2).
    order_seed: int | None = None
    buffer: BufferConfig = field(default_factory=BufferConfig)
    # Share of each batch drawn from the replay buffer (the rest from the current task).
    replay_share: float = 0.5
    # Training length per task: steps, or (when set) epochs over the current task's frames.
    steps_per_task: int = 1000
    epochs_per_task: float | None = None
    # Warm-up share of the per-task cosine schedule (Appendix B.2: 5 percent).
    warmup_share: float = 0.05
    # Episodes per task held out from training: the old-task validation set of the miner's mu + 2 sigma
    # threshold and the held-out loss matrix.
    heldout_episodes: int = 1
    miner: MinerConfig = field(default_factory=MinerConfig)
    eval: ContinualEvalConfig = field(default_factory=ContinualEvalConfig)
    # Serve delta-timestamp windows from in-memory tensors (same frames and padding as LeRobot's
    # loader) instead of LeRobotDataset.__getitem__; only for datasets that fit in memory.
    in_memory: bool = True
    # Memory budget in GB of the in-memory frames (--continual.in_memory=true), camera frames counted as
    # decoded uint8 (video decoded once into a cache): checked before anything is decoded. 0 (default):
    # 80 percent of the memory the OS reports available when the run starts.
    in_memory_limit_gb: float = 0.0
    # Where the decoded video frames of the in-memory path live: memory, or memmap (one .npy file per
    # dataset and camera under <output_dir>/continual/video_cache, paged in by the OS and not counted
    # in --continual.in_memory_limit_gb).
    video_cache: str = "memory"
    # Checkpoint every N steps inside a task (0: only at task ends), for mid-task resume.
    save_freq: int = 0

    def validate(self) -> None:
        from lerobot_anchors.samplers.registry import strategies

        table = strategies()
        check_choice("continual.sampler", self.sampler, table)
        for name, cls in table.items():
            opts = getattr(self, name, None)
            if name != self.sampler and opts is not None and opts != cls.Options():
                changed = [
                    f"--continual.{name}.{f}" for f in cls.option_fields() if getattr(opts, f) != getattr(cls.Options(), f)
                ]
                raise ContinualConfigError(
                    f"{', '.join(changed)} set, but --continual.sampler={self.sampler}; options of a strategy only "
                    f"apply to it: remove them or pass --continual.sampler={name}."
                )
        self.strategy().validate()
        if not self.tasks and not self.datasets:
            raise ContinualConfigError(
                "--continual.tasks is empty; pass the task strings to train in order, e.g. "
                "'--continual.tasks=[push left,push right]', or several datasets with --continual.datasets."
            )
        if len(set(self.tasks)) != len(self.tasks):
            dup = sorted({t for t in self.tasks if self.tasks.count(t) > 1})
            raise ContinualConfigError(
                f"--continual.tasks lists {dup} more than once; each task appears once."
            )
        check_share("continual.replay_share", self.replay_share)
        check_share("continual.warmup_share", self.warmup_share, allow_zero=True)
        if self.steps_per_task < 1:
            raise ContinualConfigError(f"--continual.steps_per_task={self.steps_per_task!r} must be >= 1.")
        if self.epochs_per_task is not None and not self.epochs_per_task > 0:
            raise ContinualConfigError(
                f"--continual.epochs_per_task={self.epochs_per_task!r} must be > 0 (or unset to use steps)."
            )
        if self.heldout_episodes < 0:
            raise ContinualConfigError(
                f"--continual.heldout_episodes={self.heldout_episodes!r} must be >= 0."
            )
        if not (math.isfinite(self.in_memory_limit_gb) and self.in_memory_limit_gb >= 0):
            raise ContinualConfigError(
                f"--continual.in_memory_limit_gb={self.in_memory_limit_gb!r} must be >= 0 (0: 80 % of the "
                "available memory)."
            )
        check_choice("continual.video_cache", self.video_cache, VIDEO_CACHES)
        if self.save_freq < 0:
            raise ContinualConfigError(f"--continual.save_freq={self.save_freq!r} must be >= 0.")
        self.buffer.validate()
        self.miner.validate()
        self.eval.validate()
        if self.needs_miner and not self.strategy().mining_skips_disagreement and (
            self.miner.disagreement_threshold == "heldout"
        ):
            if self.heldout_episodes < 1:
                raise ContinualConfigError(
                    f"--continual.sampler={self.sampler} with --continual.miner.disagreement_threshold=heldout "
                    "needs --continual.heldout_episodes>=1 (the old-task validation set), or use "
                    "--continual.miner.disagreement_threshold=top_share."
                )

    def strategy(self):
        """The configured :class:`~lerobot_anchors.samplers.strategies.base.ReplayStrategy`, with its options."""
        from lerobot_anchors.samplers.registry import make_strategy

        return make_strategy(self.sampler, getattr(self, self.sampler, None))

    @property
    def uses_replay(self) -> bool:
        return self.strategy().replays

    @property
    def needs_miner(self) -> bool:
        return self.strategy().needs_mining


def _build_continual_config() -> type:
    """``ContinualConfig``: the base fields plus ``<name>: <Options>`` for every registered strategy.

    Built at import so that a strategy from another package (entry point) gets its
    ``--continual.<name>.*`` flags exactly like a built-in one.
    """
    from lerobot_anchors.samplers.registry import strategies
    from lerobot_anchors.samplers.strategies.base import NoOptions

    extra = []
    for name, cls in strategies().items():
        if cls.Options is NoOptions or name in {f.name for f in dataclasses.fields(ContinualBaseConfig)}:
            continue
        extra.append((name, cls.Options, field(default_factory=cls.Options)))
    made = dataclasses.make_dataclass("ContinualConfig", extra, bases=(ContinualBaseConfig,))
    made.__module__ = __name__
    made.__doc__ = ContinualBaseConfig.__doc__
    return made


ContinualConfig = _build_continual_config()


def validate_tasks_against_dataset(tasks: list[str], available: Iterable[str], dataset: str) -> None:
    """Fail early when a requested task is not in the dataset, listing what the dataset has."""
    available = list(available)
    missing = [t for t in tasks if t not in available]
    if missing:
        raise ContinualConfigError(
            f"--continual.tasks names {missing}, which dataset '{dataset}' does not contain; "
            f"its tasks are: {available}."
        )
