"""Scripted-expert demonstrations of a suite, written as ONE multi-task LeRobot v3 dataset.

Every episode is seeded (:func:`episode_seed`), so a dataset is reproducible from ``(suite options,
tasks, seed)``; only successful demos are kept, and the attempts per task are reported. The dataset's
``task`` string is the suite's ``task_description`` (what ``env.call("task_description")`` returns at
evaluation), so ``--continual.tasks`` names the same strings the evaluator reads.

Frames kept per episode: by default up to the first success plus ``hold_steps`` (10) frames of holding
still, so the policy sees how to stop without half the data being idle frames; ``hold_steps=None`` keeps
the whole ``episode_length``. An episode counts as a success only if the block is still at the goal on
the last kept frame (a demo that knocks the block off again is dropped).

A JSON report (attempts, successes, seeds, steps to success, timing, suite options) is written to
``<root>/meta/generation_report.json``; LeRobot ignores extra files in ``meta/``.

Atomic: the dataset is written to ``<parent>/.<name>.partial-<pid>`` and renamed to ``root`` at the end
(:func:`lerobot_anchors.data.export.atomic.atomic_output_dir`), so ``root`` exists only when complete. An
error, Ctrl-C or SIGTERM removes the partial folder; after a SIGKILL the next run removes it. Since every
episode is seeded, a rerun after a kill writes the same dataset as an uninterrupted run.

This module depends on the suite protocol (``envs/base.py``) only, never on a suite's measurement
scripts, so nothing under ``envs/`` or ``benchmarks/`` has to be imported to generate.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_anchors.data.export.atomic import atomic_output_dir
from lerobot_anchors.envs.base import ScriptedSuite
from lerobot_anchors.errors import UsageError
from lerobot_anchors.utils import atomic_write_json

logger = logging.getLogger(__name__)

REPORT_NAME = "generation_report.json"
SUCCESS_KEY = "next.success"
# env observation key -> dataset feature key
_OBS_TO_FEATURE = {
    "agent_pos": "observation.state",
    "environment_state": "observation.environment_state",
    "pixels": "observation.image",
}


class GenerationError(UsageError):
    """Bad generation arguments; the message names the argument."""


@dataclass
class TaskReport:
    task: str
    description: str
    attempts: int = 0
    successes: int = 0
    frames: int = 0
    seeds: list[int] = field(default_factory=list)  # seeds of the kept episodes, in dataset order
    failed_seeds: list[int] = field(default_factory=list)
    steps_to_success: list[int] = field(default_factory=list)  # per kept episode (1-based step count)

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")


@dataclass
class GenerationReport:
    suite: str
    repo_id: str
    root: str
    seed: int
    episodes_per_task: int
    hold_steps: int | None
    episode_length: int
    fps: int
    vocabulary: list[str]
    suite_options: dict[str, Any]
    tasks: list[TaskReport]
    wall_s: float = 0.0
    complete: bool = True
    video: bool = False  # cameras stored as MP4 video (else parquet images)

    @property
    def total_episodes(self) -> int:
        return sum(t.successes for t in self.tasks)

    @property
    def total_frames(self) -> int:
        return sum(t.frames for t in self.tasks)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for td, t in zip(d["tasks"], self.tasks):
            td["success_rate"] = t.success_rate
            td["mean_steps_to_success"] = float(np.mean(t.steps_to_success)) if t.steps_to_success else None
        d["total_episodes"] = self.total_episodes
        d["total_frames"] = self.total_frames
        # The report travels with the dataset (LeRobot's push_to_hub uploads meta/): no local path in it.
        d["root"] = Path(self.root).name
        return d

    def save(self, path: Path) -> None:
        atomic_write_json(path, self.to_dict())  # NaN success rates as null: strict JSON

    def summary(self) -> str:
        lines = [
            f"{self.suite} -> {self.repo_id} at {self.root}: {self.total_episodes} episodes, "
            f"{self.total_frames} frames in {self.wall_s:.1f} s" + ("" if self.complete else "  [INCOMPLETE]")
        ]
        for t in self.tasks:
            mean = f"{np.mean(t.steps_to_success):.1f}" if t.steps_to_success else "-"
            lines.append(
                f"  {t.task:<22} {t.successes:>4}/{t.attempts:<4} attempts ({100 * t.success_rate:5.1f} %), "
                f"{t.frames:>6} frames, steps to success {mean}  '{t.description}'"
            )
        return "\n".join(lines)


def episode_seed(seed: int, task: str, attempt: int) -> int:
    """The reset seed of ``attempt`` for ``task``: a hash of (seed, task name, attempt), so a task's demos
    do not depend on which other tasks are generated with it."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(task.encode()), int(attempt)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def _suite_options(suite: ScriptedSuite) -> dict[str, Any]:
    if dataclasses.is_dataclass(suite):
        return {f.name: getattr(suite, f.name) for f in dataclasses.fields(suite)}
    return {k: v for k, v in vars(suite).items() if not k.startswith("_") and _is_json_serializable(v)}


def _is_json_serializable(v: Any) -> bool:
    """Whether ``json.dumps`` accepts ``v`` as it is (suite attributes that are not go unrecorded)."""
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def _hf_progress_bars(enable: bool) -> bool:
    """Switch HF ``datasets`` progress bars on/off; returns the previous state."""
    from datasets.utils import logging as hf_logging

    was = hf_logging.is_progress_bar_enabled()
    (hf_logging.enable_progress_bar if enable else hf_logging.disable_progress_bar)()
    return was


def rollout_expert(
    suite: ScriptedSuite, env: Any, seed: int, hold_steps: int | None
) -> tuple[list[dict[str, np.ndarray]], bool, int | None]:
    """One seeded expert episode: (frames, success, steps to first success).

    Frames hold the observation *before* each action, the action and ``next.success``. The rollout stops
    ``hold_steps`` frames after the first success (or at ``episode_length``).
    """
    obs, _ = env.reset(seed=seed)
    expert = suite.make_expert(env)
    frames: list[dict[str, np.ndarray]] = []
    first: int | None = None
    success = False
    for t in range(suite.episode_length):
        action = np.asarray(expert(env, obs), dtype=np.float32)
        frame = {_OBS_TO_FEATURE[k]: np.asarray(v) for k, v in obs.items() if k in _OBS_TO_FEATURE}
        obs, _, terminated, truncated, info = env.step(action)
        success = bool(info.get("is_success", False))
        frame["action"] = action
        frame[SUCCESS_KEY] = np.array([success], dtype=bool)
        frames.append(frame)
        if success and first is None:
            first = t + 1
        if hold_steps is not None and first is not None and t + 1 >= first + hold_steps:
            break
        if terminated or truncated:
            break
    return frames, first is not None and success, first


def generate_dataset(
    suite: ScriptedSuite,
    tasks: Sequence[str],
    *,
    episodes_per_task: int,
    repo_id: str,
    root: Path | str,
    seed: int = 0,
    max_attempts_factor: float = 3.0,
    hold_steps: int | None = 10,
    progress: bool = True,
    video: bool = False,
) -> GenerationReport:
    """Write ``episodes_per_task`` successful expert demos of each task into one new dataset at ``root``.

    A task that has not reached ``episodes_per_task`` successes after
    ``ceil(max_attempts_factor * episodes_per_task)`` attempts keeps what it has; the report is then
    marked ``complete=False`` (and a warning is logged). ``root`` must not exist yet; it appears only
    once the dataset and its report are complete (see the module docstring).

    ``video=True`` stores the camera features (``dtype: image`` in the suite's features, e.g. fetch_goals
    with ``obs_type="pixels_agent_pos"``) as MP4 video through LeRobot's own writer and encoder, as
    ``lerobot-record`` does; without a camera feature it is refused (nothing to encode).
    """
    from lerobot.datasets import LeRobotDataset

    tasks = list(tasks)
    vocab = suite.task_names()
    if not tasks:
        raise GenerationError(f"tasks is empty; pass some of the suite's tasks: {', '.join(vocab)}.")
    unknown = [t for t in tasks if t not in vocab]
    if unknown:
        raise GenerationError(
            f"tasks {unknown} are not in suite '{suite.name}''s task list; allowed: {', '.join(vocab)}."
        )
    if len(set(tasks)) != len(tasks):
        raise GenerationError(f"tasks lists a task more than once: {tasks}.")
    if episodes_per_task < 1:
        raise GenerationError(f"episodes_per_task={episodes_per_task} must be >= 1.")
    if not max_attempts_factor >= 1:
        raise GenerationError(f"max_attempts_factor={max_attempts_factor} must be >= 1 (attempts per demo).")
    if hold_steps is not None and hold_steps < 0:
        raise GenerationError(f"hold_steps={hold_steps} must be >= 0, or None for whole episodes.")
    root = Path(root)
    if root.exists():
        raise GenerationError(
            f"root={str(root)!r} already exists; LeRobot creates the dataset folder: pick a new one."
        )

    features = dict(suite.features())
    if video:
        cams = [k for k, ft in features.items() if ft.get("dtype") == "image"]
        if not cams:
            raise GenerationError(
                f"video=True but suite '{suite.name}' has no camera feature with these options; give it one "
                "(e.g. suite option obs_type='pixels_agent_pos') or drop video."
            )
        features = {k: ({**ft, "dtype": "video"} if k in cams else ft) for k, ft in features.items()}
    features[SUCCESS_KEY] = {"dtype": "bool", "shape": (1,), "names": None}
    max_attempts = int(np.ceil(max_attempts_factor * episodes_per_task))
    t0 = time.perf_counter()
    report = GenerationReport(
        suite=suite.name,
        repo_id=repo_id,
        root=str(root),
        seed=seed,
        episodes_per_task=episodes_per_task,
        hold_steps=hold_steps,
        episode_length=suite.episode_length,
        fps=suite.fps,
        vocabulary=list(vocab),
        suite_options=_suite_options(suite),
        tasks=[TaskReport(t, suite.task_description(t)) for t in tasks],
        video=video,
    )
    with atomic_output_dir(root) as partial:
        ds = LeRobotDataset.create(
            repo_id,
            fps=suite.fps,
            features=features,
            root=partial,
            robot_type=getattr(suite, "robot_type", suite.name),
            use_videos=video,
        )
        _write_episodes(suite, ds, report, episodes_per_task, max_attempts, hold_steps, progress)
        report.wall_s = time.perf_counter() - t0
        report.save(partial / "meta" / REPORT_NAME)
    logger.info(
        "Generated %d episodes (%d frames) in %.1f s at %s.",
        report.total_episodes,
        report.total_frames,
        report.wall_s,
        root,
    )
    return report


def _write_episodes(
    suite: ScriptedSuite,
    ds: Any,
    report: GenerationReport,
    episodes_per_task: int,
    max_attempts: int,
    hold_steps: int | None,
    progress: bool,
) -> None:
    """Roll out and save the successful demos of every task of ``report`` into ``ds`` (then finalize)."""
    from tqdm import tqdm

    bar = tqdm(
        total=episodes_per_task * len(report.tasks), desc=f"generate {suite.name}", disable=not progress
    )
    # LeRobot's save_episode runs a HF ``datasets.map`` per episode, each with its own progress bar:
    # silence those (restored below) so ours stays readable.
    hf_bars_were_on = _hf_progress_bars(False)
    try:
        for tr in report.tasks:
            env = suite.make_env(tr.task)
            try:
                while tr.successes < episodes_per_task and tr.attempts < max_attempts:
                    ep_seed = episode_seed(report.seed, tr.task, tr.attempts)
                    tr.attempts += 1
                    frames, ok, first = rollout_expert(suite, env, ep_seed, hold_steps)
                    if not ok:
                        tr.failed_seeds.append(ep_seed)
                        continue
                    for frame in frames:
                        ds.add_frame({**frame, "task": tr.description})
                    ds.save_episode()
                    tr.successes += 1
                    tr.frames += len(frames)
                    tr.seeds.append(ep_seed)
                    tr.steps_to_success.append(int(first))
                    bar.set_postfix(task=tr.task, success=f"{tr.successes}/{tr.attempts}", refresh=False)
                    bar.update()
            finally:
                env.close()
            if tr.successes < episodes_per_task:
                report.complete = False
                logger.warning(
                    "Task %s: only %d/%d successful demos in %d attempts (raise max_attempts_factor).",
                    tr.task, tr.successes, episodes_per_task, tr.attempts,
                )  # fmt: skip
    finally:
        bar.close()
        ds.finalize()  # closes the parquet writers, also when interrupted (the folder is then dropped)
        _hf_progress_bars(hf_bars_were_on)


def load_report(root: Path | str) -> dict[str, Any]:
    """The generation report of a dataset written by :func:`generate_dataset`."""
    return json.loads((Path(root) / "meta" / REPORT_NAME).read_text())
