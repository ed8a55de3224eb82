"""``lerobot-anchors-generate``: scripted-expert demos of a suite as one multi-task LeRobot dataset.

::

    lerobot-anchors-generate --suite=fetch_goals --tasks='[push_left,push_right]' \\
        --episodes_per_task=50 --repo_id=local/fetch_goals --root=data/fetch_goals --seed=0 \\
        [--conditioning=onehot] [--vocabulary='[...]'] [--hold_steps=10] \\
        [--suite_options='{"obs_type": "pixels_agent_pos", "image_size": 64}' [--video=true]]

``--vocabulary`` is the conditioning vocabulary (one-hot positions), default = ``--tasks``. Evaluate with
``--env.task`` set to the same list (comma-separated) so the conditioning vectors agree. Every flag is
checked before any simulator or dataset work (unknown suites/tasks are listed, the output folder must be
new and writable). Exit codes (:mod:`lerobot_anchors.exits`): 0 done; 2 bad flags (nothing written);
1 generation failed, or some task got fewer successful demos than asked (that dataset is still written,
and its report says so). The dataset folder appears only when complete (written to a hidden
``.<name>.partial-<pid>`` sibling, renamed at the end); ``--debug`` shows the traceback of an error.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_anchors.cli.errors import check_output_dir, cli_main, configure_logging, parse_config
from lerobot_anchors.errors import RunError, UsageError

logger = logging.getLogger("lerobot_anchors.cli.generate")

PROG = "lerobot-anchors-generate"


@dataclass
class GenerateConfig:
    """Flags of ``lerobot-anchors-generate``."""

    # Registered suite name (``envs/common.py: SUITES``): fetch_goals, metaworld_pairs.
    suite: str = "fetch_goals"
    # Short task names to generate, in dataset order; empty = every task of the suite.
    tasks: list[str] = field(default_factory=list)
    # Conditioning vocabulary (one-hot positions); empty = ``tasks``. Must contain every generated task.
    vocabulary: list[str] = field(default_factory=list)
    # How the task is given to the policy: onehot | language.
    conditioning: str = "onehot"
    # Successful expert demos to keep per task (>= 1).
    episodes_per_task: int = 50
    # Repo id of the new dataset, '<user>/<name>' (also its default folder under $HF_LEROBOT_HOME).
    repo_id: str = "local/fetch_goals"
    # Dataset folder (must not exist); default $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None
    # Base seed of the episode seeds (same seed, tasks and options: the same dataset).
    seed: int = 0
    # Frames kept after the first success (None/-1: the whole episode).
    hold_steps: int | None = 10
    # Attempts per task are at most ceil(max_attempts_factor * episodes_per_task) (>= 1).
    max_attempts_factor: float = 3.0
    # Steps per episode; None = the suite's default.
    episode_length: int | None = None
    # Extra suite keyword arguments as a JSON/YAML object, e.g. '{"block_range": 0.03}'.
    suite_options: dict[str, Any] = field(default_factory=dict)
    # Store the camera (e.g. --suite_options='{"obs_type": "pixels_agent_pos"}') as MP4 video through
    # LeRobot's writer, like lerobot-record, instead of parquet images.
    video: bool = False
    # Show a progress bar over the generated episodes.
    progress: bool = True
    # Show the Python traceback of an error (also: LEROBOT_ANCHORS_DEBUG=1).
    debug: bool = False

    def output_root(self) -> Path:
        """``--root``, or LeRobot's default ``$HF_LEROBOT_HOME/<repo_id>``."""
        if self.root is not None:
            return Path(self.root)
        from lerobot.utils.constants import HF_LEROBOT_HOME

        return Path(HF_LEROBOT_HOME) / self.repo_id

    def validate(self) -> dict[str, Any]:
        """Check every flag and return the suite's keyword arguments (no simulator is started)."""
        from lerobot_anchors.envs.common import SuiteConfigError, available_suites, make_suite
        from lerobot_anchors.envs.conditioning import CONDITIONINGS

        suites = available_suites()
        if self.suite not in suites:
            raise UsageError(
                f"--suite={self.suite!r} is not a known suite; allowed: {', '.join(suites)}."
            )
        if self.conditioning not in CONDITIONINGS:
            raise UsageError(
                f"--conditioning={self.conditioning!r} is not known; allowed: {', '.join(CONDITIONINGS)}."
            )
        if self.episodes_per_task < 1:
            raise UsageError(f"--episodes_per_task={self.episodes_per_task} must be >= 1.")
        if not (math.isfinite(self.max_attempts_factor) and self.max_attempts_factor >= 1):
            raise UsageError(
                f"--max_attempts_factor={self.max_attempts_factor} must be a finite number >= 1 (attempts per demo)."
            )
        if self.hold_steps is not None and self.hold_steps < -1:
            raise UsageError(f"--hold_steps={self.hold_steps} must be >= 0 (or -1 for whole episodes).")
        if self.episode_length is not None and self.episode_length < 1:
            raise UsageError(f"--episode_length={self.episode_length} must be >= 1.")
        if not self.repo_id or self.repo_id.count("/") != 1 or not all(self.repo_id.split("/")):
            raise UsageError(
                f"--repo_id={self.repo_id!r} must look like '<user>/<name>', e.g. local/fetch_goals."
            )
        options = self.suite_options
        if isinstance(options, str):  # programmatic callers may pass the JSON text
            try:
                options = json.loads(options)
            except json.JSONDecodeError as e:
                raise UsageError(f"--suite_options={options!r} is not JSON: {e}.") from e
        if not isinstance(options, dict):
            raise UsageError(
                f"--suite_options={options!r} must be an object, e.g. '{{\"block_range\": 0.03}}'."
            )
        reserved = sorted({"tasks", "conditioning", "episode_length"} & set(options))
        if reserved:
            raise UsageError(f"--suite_options sets {reserved}: use the --{reserved[0]} flag instead.")

        # The full task list of the suite, for the error messages.
        probe = make_suite(self.suite)
        all_tasks = getattr(probe, "allowed_task_names", probe.task_names)()
        tasks = list(self.tasks) or probe.task_names()
        vocab = list(self.vocabulary) or tasks
        for flag, names in (("--tasks", tasks), ("--vocabulary", vocab)):
            unknown = [t for t in names if t not in all_tasks]
            if unknown:
                raise UsageError(
                    f"{flag} names unknown {self.suite} task(s) {unknown}; allowed: {','.join(all_tasks)}."
                )
            if len(set(names)) != len(names):
                raise UsageError(f"{flag} lists a task more than once: {names}.")
        missing = [t for t in tasks if t not in vocab]
        if missing:
            raise UsageError(f"--tasks {missing} are not in --vocabulary {vocab}; add them.")
        if self.root is not None and Path(self.root).exists():
            raise UsageError(
                f"--root={self.root!r} already exists; LeRobot creates it: pick a new folder."
            )
        check_output_dir("--root", self.output_root())

        kwargs: dict[str, Any] = {**options, "tasks": vocab, "conditioning": self.conditioning}
        if self.episode_length is not None:
            kwargs["episode_length"] = self.episode_length
        try:
            built = make_suite(self.suite, **kwargs)  # validates the suite options too
        except (SuiteConfigError, TypeError) as e:
            raise UsageError(f"--suite_options / --suite={self.suite}: {e}") from e
        except Exception as e:  # e.g. the language model is not installed
            raise UsageError(str(e)) from e
        if self.video and not any(ft.get("dtype") == "image" for ft in built.features().values()):
            raise UsageError(
                f"--video=true but --suite={self.suite} has no camera with these options; add "
                "--suite_options='{\"obs_type\": \"pixels_agent_pos\"}' (or drop --video)."
            )
        self.tasks = tasks
        return kwargs


def run(cfg: GenerateConfig) -> int:
    """Validate (raises :class:`UsageError`), generate, print the summary; the process exit code."""
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    kwargs = cfg.validate()
    root = cfg.output_root()
    if cfg.root is None and root.exists():
        raise UsageError(
            f"{root} (the default for --repo_id={cfg.repo_id}) already exists; pass --root."
        )
    suite = make_suite(cfg.suite, **kwargs)
    hold = None if cfg.hold_steps is None or cfg.hold_steps < 0 else cfg.hold_steps
    report = generate_dataset(
        suite,
        cfg.tasks,
        episodes_per_task=cfg.episodes_per_task,
        repo_id=cfg.repo_id,
        root=root,
        seed=cfg.seed,
        max_attempts_factor=cfg.max_attempts_factor,
        hold_steps=hold,
        progress=cfg.progress,
        video=cfg.video,
    )
    print(report.summary())
    print(f"report: {root / 'meta' / 'generation_report.json'}")
    extra = "".join(f" --env.{k}={v}" for k, v in kwargs.items() if k not in ("tasks", "conditioning"))
    print(
        f"evaluate with: --env.type={cfg.suite} --env.task={','.join(suite.task_names())} "
        f"--env.conditioning={cfg.conditioning}{extra}"
    )
    if not report.complete:
        short = [
            f"{t.task} {t.successes}/{cfg.episodes_per_task}"
            for t in report.tasks
            if t.successes < cfg.episodes_per_task
        ]
        raise RunError(
            f"only {', '.join(short)} successful demos within --max_attempts_factor={cfg.max_attempts_factor}; "
            f"the dataset at {root} has what was generated. Raise --max_attempts_factor (or lower "
            "--episodes_per_task) and generate into a new --root."
        )
    return 0


@cli_main(PROG)
def main(argv: list[str]) -> int:
    """``lerobot-anchors-generate``: parse, validate (exit 2), generate (exit 1 when it fails)."""
    configure_logging()
    return run(parse_config(GenerateConfig, argv, prog=PROG))


if __name__ == "__main__":
    raise SystemExit(main())
