"""``lerobot-anchors-forecast``: which old task will training a new task make the policy forget? No training.

::

    lerobot-anchors-forecast \\
        --policy.path=outputs/run/checkpoints/task_01_push_right/pretrained_model \\
        --dataset.repo_id=local/fetch_goals --dataset.root=data/fetch_goals \\
        '--continual.tasks=[push the block to the left,push the block to the right]' \\
        '--new_task=push the block away from the robot'

It mines the boundary exactly as the continual trainer does before training ``--new_task`` (the
checkpoint is pi^{n-1}; the old tasks' training frames and held-out episodes are split as in the run, with
the same seeds), then prints the forgetting forecast of
:func:`lerobot_anchors.anchors.forecast.forecast_forgetting` (docs/forecast.md): the old tasks ranked by
how much of the new task's excess action disagreement lands on their frames. ``--json=true`` prints the
JSON record instead of the table, ``--output=<file>`` also writes it.

Every flag is checked before the policy or any frame is loaded. Exit codes (:mod:`lerobot_anchors.exits`):
0 done, 2 bad flags or input (nothing done; the message names the flag), 1 the mining failed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_anchors.cli.errors import cli_main, configure_logging, dump, parse_config
from lerobot_anchors.config import MinerConfig
from lerobot_anchors.errors import UsageError

logger = logging.getLogger("lerobot_anchors.cli.forecast")

PROG = "lerobot-anchors-forecast"


@dataclass
class ForecastPolicyArgs:
    """The checkpoint to forecast with (``--policy.*``)."""

    # A LeRobot pretrained_model folder (config.json + model.safetensors), e.g. a continual run's
    # checkpoints/task_NN_<task>/pretrained_model: the policy as it stands before the new task.
    path: str | None = None
    # Torch device for encoding and the denoise probe (default: cuda when available, else cpu).
    device: str | None = None


@dataclass
class ForecastDatasetArgs:
    """The dataset holding the old and the new task (``--dataset.*``)."""

    # Repo id of the dataset, e.g. local/fetch_goals.
    repo_id: str | None = None
    # Local folder of the dataset (holds meta/info.json); default: LeRobot's cache for repo_id.
    root: str | None = None
    # Hub revision (default: LeRobot's codebase version tag).
    revision: str | None = None


@dataclass
class ForecastContinualArgs:
    """The old tasks and the run settings the mining uses (``--continual.*``, as in the trainer)."""

    # The old tasks, in the order they were trained (task strings of --dataset.repo_id).
    tasks: list[str] = field(default_factory=list)
    # Episodes per task held out from training in the run (the step-2 mu + 2 sigma validation set).
    heldout_episodes: int = 1
    # Miner settings (the run's --continual.miner.*).
    miner: MinerConfig = field(default_factory=MinerConfig)


@dataclass
class ForecastCLIConfig:
    """Flags of ``lerobot-anchors-forecast``."""

    policy: ForecastPolicyArgs = field(default_factory=ForecastPolicyArgs)
    dataset: ForecastDatasetArgs = field(default_factory=ForecastDatasetArgs)
    continual: ForecastContinualArgs = field(default_factory=ForecastContinualArgs)
    # The task about to be trained (a task string of --dataset.repo_id, not one of --continual.tasks).
    new_task: str | None = None
    # The run's --seed (the miner's seeds derive from it as in the trainer).
    seed: int = 0
    # Print the JSON record (docs/forecast.md) instead of the table.
    json: bool = False
    # Also write the JSON record to this file.
    output: str | None = None


def validate(cfg: ForecastCLIConfig) -> None:
    """Flag checks that need no policy and no frames (exit 2 naming the flag)."""
    if not cfg.policy.path:
        raise UsageError("--policy.path is required: the pretrained_model folder of the checkpoint to forecast with.")
    p = Path(cfg.policy.path)
    if not (p / "config.json").is_file() or not (p / "model.safetensors").is_file():
        raise UsageError(
            f"--policy.path={cfg.policy.path} is not a LeRobot pretrained_model folder (needs config.json and "
            "model.safetensors); pass e.g. <run>/checkpoints/task_00_<task>/pretrained_model."
        )
    if not cfg.dataset.repo_id:
        raise UsageError("--dataset.repo_id is required: the dataset holding the old and the new task.")
    if cfg.dataset.root and not (Path(cfg.dataset.root) / "meta" / "info.json").is_file():
        raise UsageError(f"--dataset.root={cfg.dataset.root} holds no LeRobot dataset (no meta/info.json).")
    if not cfg.continual.tasks:
        raise UsageError("--continual.tasks is empty; pass the old tasks in training order, e.g. '--continual.tasks=[a,b]'.")
    if len(set(cfg.continual.tasks)) != len(cfg.continual.tasks):
        raise UsageError(f"--continual.tasks lists a task twice: {cfg.continual.tasks}.")
    if not cfg.new_task:
        raise UsageError("--new_task is required: the task about to be trained.")
    if cfg.new_task in cfg.continual.tasks:
        raise UsageError(f"--new_task={cfg.new_task!r} is one of --continual.tasks; the new task must be a task not yet trained.")
    if cfg.continual.heldout_episodes < 0:
        raise UsageError(f"--continual.heldout_episodes={cfg.continual.heldout_episodes} must be >= 0.")
    if cfg.seed < 0:
        raise UsageError(f"--seed={cfg.seed} must be >= 0.")
    cfg.continual.miner.validate()


def run_forecast(cfg: ForecastCLIConfig) -> dict[str, Any]:
    """Mine the boundary before ``--new_task`` with the checkpoint and return the forecast record."""
    import numpy as np
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import seeded_context

    from lerobot_anchors.adapters import ADAPTERS, DEFAULT_DISAGREEMENT_THRESHOLD, make_adapter
    from lerobot_anchors.adapters.encode import encode_frames
    from lerobot_anchors.anchors import mine_anchors
    from lerobot_anchors.anchors.forecast import forecast_forgetting
    from lerobot_anchors.config import validate_tasks_against_dataset
    from lerobot_anchors.data.windows import ConcatWindowDataset
    from lerobot_anchors.train.mining import step2_stats
    from lerobot_anchors.train.sources import Source, build_task_frames
    from lerobot_anchors.utils import RngPurpose, task_rng, task_seed

    root = Path(cfg.dataset.root) if cfg.dataset.root else None
    try:
        meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=root, revision=cfg.dataset.revision)
    except Exception as e:  # noqa: BLE001 - re-raised naming the flag
        raise UsageError(f"--dataset.repo_id={cfg.dataset.repo_id} (root={root}): could not read it: {e}") from e
    available = list(meta.tasks.index)
    validate_tasks_against_dataset(list(cfg.continual.tasks), available, cfg.dataset.repo_id)
    if cfg.new_task not in available:
        raise UsageError(f"--new_task={cfg.new_task!r} is not a task of {cfg.dataset.repo_id}; its tasks are {available}.")
    policy_cfg = PreTrainedConfig.from_pretrained(cfg.policy.path)
    if policy_cfg.type not in ADAPTERS:
        raise UsageError(
            f"--policy.path: policy type {policy_cfg.type!r} has no adapter for mining; supported: {sorted(ADAPTERS)}."
        )
    mc = cfg.continual.miner
    rule = mc.disagreement_threshold or DEFAULT_DISAGREEMENT_THRESHOLD.get(policy_cfg.type, "heldout")
    if rule == "heldout" and cfg.continual.heldout_episodes < 1:
        raise UsageError(
            "--continual.miner.disagreement_threshold=heldout needs --continual.heldout_episodes>=1 (the run's "
            "held-out episodes), or pass --continual.miner.disagreement_threshold=top_share."
        )
    policy_cfg.pretrained_path = Path(cfg.policy.path)
    policy_cfg.device = cfg.policy.device or ("cuda" if torch.cuda.is_available() else "cpu")

    order = [*cfg.continual.tasks, cfg.new_task]
    n = len(cfg.continual.tasks)
    source = Source(cfg.dataset.repo_id, root, cfg.dataset.revision, meta, 0, 0)
    drop_last = getattr(policy_cfg, "drop_n_last_frames", 0) or 0
    frames = build_task_frames(order, {t: 0 for t in order}, [source], cfg.continual.heldout_episodes, drop_last)

    policy = make_policy(cfg=policy_cfg, ds_meta=meta)
    policy.eval()
    preprocessor, _ = make_pre_post_processors(
        policy_cfg=policy_cfg,
        pretrained_path=str(cfg.policy.path),
        preprocessor_overrides={"device_processor": {"device": str(policy_cfg.device)}},
    )
    ds = LeRobotDataset(
        cfg.dataset.repo_id,
        root=root,
        revision=cfg.dataset.revision,
        delta_timestamps=resolve_delta_timestamps(policy_cfg, meta),
        video_backend="pyav",
    )
    data = ConcatWindowDataset([ds], progress=False)
    adapter = make_adapter(policy)

    old_idx = np.concatenate([frames[t].train for t in cfg.continual.tasks])
    old_tasks = np.concatenate([np.full(len(frames[t].train), j) for j, t in enumerate(cfg.continual.tasks)])
    new = frames[cfg.new_task].train
    if mc.max_frames and len(new) > mc.max_frames:
        new = np.sort(task_rng(cfg.seed, n, RngPurpose.MINER_NEW_SUBSAMPLE).choice(new, mc.max_frames, replace=False))

    def enc(indices, level, seed):
        return encode_frames(
            adapter, data, indices, preprocessor=preprocessor, batch_size=mc.batch_size, level=level,
            generator_seed=seed, progress=False, disagreement_steps=mc.disagreement_steps or None,
        )  # fmt: skip

    with seeded_context(task_seed(cfg.seed, n, RngPurpose.ENCODE_CONTEXT)), torch.no_grad():
        old_lat = enc(old_idx, None, cfg.seed)["latents"]
        new_enc = enc(new, mc.denoise_level, cfg.seed + 1)
        heldout = None
        if rule == "heldout":
            ho = np.concatenate([frames[t].heldout for t in cfg.continual.tasks])
            if not len(ho):
                raise UsageError("--continual.heldout_episodes: the old tasks have no held-out frames; use top_share.")
            heldout = enc(ho, mc.denoise_level, cfg.seed + 2)["disagreement"]
    result = mine_anchors(
        old_lat,
        new_enc["latents"],
        new_enc["disagreement"],
        heldout_disagreement=heldout,
        top_share=mc.disagreement_top_share,
        k=mc.k,
        reference_size=mc.reference_size,
        seed=task_seed(cfg.seed, n, RngPurpose.MINER),
        index=mc.index,
        recall_target=mc.recall_target,
        recall_rtol=mc.recall_rtol,
        probe_size=mc.probe_size,
    )
    forecast = forecast_forgetting(
        old_lat,
        old_tasks,
        new_enc["latents"],
        result.disagreement_indices,
        new_enc["disagreement"],
        baseline=result.thresholds.get("mu"),
        k=mc.k,
        task_names=list(cfg.continual.tasks),
    )
    return {
        "checkpoint": str(cfg.policy.path),
        "dataset": cfg.dataset.repo_id,
        "old_tasks": list(cfg.continual.tasks),
        "new_task": cfg.new_task,
        "boundary": n,
        "step2": step2_stats(result, heldout, new_enc["disagreement"], steps=mc.disagreement_steps),
        "forecast": forecast,
    }


def format_table(record: dict[str, Any]) -> str:
    """The ranking as a plain-text table (most forgetting forecast first)."""
    fc = record["forecast"]
    by_name = {r["task"]: r for r in fc["per_task"]}
    s2 = record["step2"]
    rate = "n/a" if s2.get("pass_rate") is None else f"{s2['pass_rate']:.0%}"
    lines = [
        f"Forgetting forecast for training {record['new_task']!r} after {len(record['old_tasks'])} task(s) "
        f"({fc['method']}):",
        f"{'rank':>4}  {'forecast':>9}  {'anchor share':>12}  task",
    ]
    for rank, name in enumerate(fc["ranking"], 1):
        r = by_name[name]
        lines.append(f"{rank:>4}  {r['forecast']:>9.4f}  {r['anchor_share']:>12.2f}  {name}")
    lines.append(
        f"step 2 ({s2['rule']}): {s2['n_disagreement']} of {s2['n_overlap']} overlap frames disagree (pass rate "
        f"{rate}){'; ' + s2['fallback'] if s2.get('fallback') else ''}; total forecast {fc['total']:.4f}"
    )
    return "\n".join(lines)


@cli_main(PROG)
def main(argv: list[str]) -> int:
    """Parse, validate (exit 2 on a bad flag), mine and print the ranking (exit 1 when mining fails)."""
    configure_logging()
    cfg = parse_config(ForecastCLIConfig, argv, prog=PROG)
    validate(cfg)
    if cfg.output and Path(cfg.output).is_dir():
        raise UsageError(f"--output={cfg.output} is a folder; pass a file path for the JSON record.")
    record = run_forecast(cfg)
    if cfg.output:
        from lerobot_anchors.utils import atomic_write_json

        atomic_write_json(cfg.output, record)
    print(dump(record) if cfg.json else format_table(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["ForecastCLIConfig", "format_table", "main", "run_forecast", "validate"]
