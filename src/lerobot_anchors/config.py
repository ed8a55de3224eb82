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

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

# Replay strategies. Kept as plain strings (not a ChoiceRegistry) because the product contract is the
# flag form ``--continual.sampler=anchor``; sampler-specific knobs live in ``buffer`` and ``miner``.
SAMPLERS: tuple[str, ...] = (
    "none",
    "fixed",
    "random",
    "anchor",
    "random_minus_anchors",
    "anchor_no_disagreement",
    "mir",
    "gss",
)
# Samplers that need the Memory Anchor miner (latents + action disagreement) at each task boundary.
MINING_SAMPLERS: frozenset[str] = frozenset({"anchor", "random_minus_anchors", "anchor_no_disagreement"})
BUDGET_UNITS: tuple[str, ...] = ("frames", "episodes", "fraction")
DISAGREEMENT_THRESHOLDS: tuple[str, ...] = ("heldout", "top_share")
TASK_CONDITIONINGS: tuple[str, ...] = ("onehot", "language")


class ContinualConfigError(ValueError):
    """A ``--continual.*`` value is invalid. The message names the flag and the allowed values."""


def _check_share(flag: str, value: float, *, allow_zero: bool = False) -> None:
    lo_ok = value >= 0 if allow_zero else value > 0
    if not (isinstance(value, int | float) and math.isfinite(value) and lo_ok and value <= 1):
        interval = "[0, 1]" if allow_zero else "(0, 1]"
        raise ContinualConfigError(f"--{flag}={value!r} is outside {interval}; pass a share such as 0.1.")


def _check_choice(flag: str, value: str, allowed: Iterable[str]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ContinualConfigError(f"--{flag}={value!r} is not a known value; allowed: {', '.join(allowed)}.")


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
    # Push each task's buffer to the hub as it is built (``<push_repo_prefix>_task<N>``).
    push_to_hub: bool = False
    push_repo_prefix: str | None = None

    def validate(self) -> None:
        _check_choice("continual.buffer.unit", self.unit, BUDGET_UNITS)
        if not math.isfinite(self.budget) or self.budget < 0:
            raise ContinualConfigError(
                f"--continual.buffer.budget={self.budget!r} is negative; pass a size >= 0 "
                f"(in --continual.buffer.unit={self.unit})."
            )
        if self.unit == "fraction" and self.budget > 1:
            raise ContinualConfigError(
                f"--continual.buffer.budget={self.budget!r} is a fraction of past data and must be in [0, 1]; "
                "use --continual.buffer.unit=frames for an absolute size."
            )
        if self.unit in ("frames", "episodes") and self.budget != int(self.budget):
            raise ContinualConfigError(
                f"--continual.buffer.budget={self.budget!r} must be a whole number of {self.unit}."
            )
        if self.push_to_hub and not self.push_repo_prefix:
            raise ContinualConfigError(
                "--continual.buffer.push_to_hub=true needs --continual.buffer.push_repo_prefix=<user>/<name>."
            )


@dataclass
class MinerConfig:
    """Memory Anchor miner settings (paper §4, Appendix B.1)."""

    # Share of the buffer filled with mined anchors (``anchor``); the rest is RandER.
    anchor_share: float = 0.2
    # Share of past frames (the top anchors) excluded before drawing RandER (``random_minus_anchors``).
    removal_share: float = 0.1
    # Noise level of the noise -> denoise probe, as a fraction of the noise schedule (paper: step 20 of
    # a 100-step schedule = 0.2). Flow-matching policies read it as the flow time t0.
    denoise_level: float = 0.2
    # ``heldout``: mu + 2 sigma of the disagreement on held-out old-task frames (paper default);
    # ``top_share``: the top ``disagreement_top_share`` of overlap frames (paper's VLA variant).
    disagreement_threshold: str = "heldout"
    disagreement_top_share: float = 0.1
    # k of the median-kNN score of step 3.
    k: int = 10
    # Old latents used for step-1 quantiles; above this, a seeded reference subsample is used.
    reference_size: int = 20_000
    # Cap on the new-task frames probed for action disagreement (the costly part); 0 = all frames.
    max_frames: int = 0
    # Batch size for latent encoding and the denoise probe.
    batch_size: int = 256
    # Also mine with samplers that do not need it (random, fixed, ...), to report the anchor
    # concentration of their buffers (Appendix B.5) in each task's buffer_stats.json and metrics.json.
    measure_concentration: bool = False

    def validate(self) -> None:
        _check_share("continual.miner.anchor_share", self.anchor_share)
        _check_share("continual.miner.removal_share", self.removal_share)
        _check_share("continual.miner.denoise_level", self.denoise_level)
        _check_share("continual.miner.disagreement_top_share", self.disagreement_top_share)
        _check_choice(
            "continual.miner.disagreement_threshold", self.disagreement_threshold, DISAGREEMENT_THRESHOLDS
        )
        for name in ("k", "reference_size", "batch_size"):
            if getattr(self, name) < 1:
                raise ContinualConfigError(f"--continual.miner.{name}={getattr(self, name)!r} must be >= 1.")
        if self.max_frames < 0:
            raise ContinualConfigError(
                f"--continual.miner.max_frames={self.max_frames!r} must be >= 0 (0 = no cap)."
            )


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
class ContinualConfig:
    """Everything that makes a LeRobot training run continual."""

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
    # Checkpoint every N steps inside a task (0: only at task ends), for mid-task resume.
    save_freq: int = 0
    # MIR: candidates drawn from the buffer per replay slot; GSS: candidate pool size.
    mir_candidates: int = 4
    gss_pool: int = 2000

    def validate(self) -> None:
        _check_choice("continual.sampler", self.sampler, SAMPLERS)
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
        _check_share("continual.replay_share", self.replay_share)
        _check_share("continual.warmup_share", self.warmup_share, allow_zero=True)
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
        if self.save_freq < 0:
            raise ContinualConfigError(f"--continual.save_freq={self.save_freq!r} must be >= 0.")
        if self.mir_candidates < 1 or self.gss_pool < 1:
            raise ContinualConfigError("--continual.mir_candidates and --continual.gss_pool must be >= 1.")
        self.buffer.validate()
        self.miner.validate()
        self.eval.validate()
        if self.sampler in MINING_SAMPLERS and self.miner.disagreement_threshold == "heldout":
            if self.heldout_episodes < 1:
                raise ContinualConfigError(
                    f"--continual.sampler={self.sampler} with --continual.miner.disagreement_threshold=heldout "
                    "needs --continual.heldout_episodes>=1 (the old-task validation set), or use "
                    "--continual.miner.disagreement_threshold=top_share."
                )

    @property
    def uses_replay(self) -> bool:
        return self.sampler != "none"

    @property
    def needs_miner(self) -> bool:
        return self.sampler in MINING_SAMPLERS


def validate_tasks_against_dataset(tasks: list[str], available: Iterable[str], dataset: str) -> None:
    """Fail early when a requested task is not in the dataset, listing what the dataset has."""
    available = list(available)
    missing = [t for t in tasks if t not in available]
    if missing:
        raise ContinualConfigError(
            f"--continual.tasks names {missing}, which dataset '{dataset}' does not contain; "
            f"its tasks are: {available}."
        )
