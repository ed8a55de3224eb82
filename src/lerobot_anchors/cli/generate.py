"""``lerobot-anchors-generate``: scripted-expert demos of a suite as one multi-task LeRobot dataset.

::

    lerobot-anchors-generate --suite=fetch_goals --tasks='[push_left,push_right]' \\
        --episodes_per_task=50 --repo_id=local/fetch_goals --root=data/fetch_goals --seed=0 \\
        [--conditioning=onehot] [--vocabulary='[...]'] [--hold_steps=10] [--suite_options='{"obs_type": "pixels_agent_pos"}']

``--vocabulary`` is the conditioning vocabulary (one-hot positions), default = ``--tasks``. Evaluate with
``--env.task`` set to the same list (comma-separated) so the conditioning vectors agree. Every flag is
checked before any simulator or dataset work; unknown suites/tasks are listed. Exit code 2: bad flags;
1: some task got fewer successful demos than asked (the dataset is still written).
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger("lerobot_anchors.cli.generate")


class GenerateCLIError(ValueError):
    """A flag is wrong; the message names it and the allowed values."""


@dataclass
class GenerateConfig:
    # Registered suite name (``envs/common.py: SUITES``): fetch_goals, metaworld_pairs.
    suite: str = "fetch_goals"
    # Short task names to generate, in dataset order; empty = every task of the suite.
    tasks: list[str] = field(default_factory=list)
    # Conditioning vocabulary (one-hot positions); empty = ``tasks``. Must contain every generated task.
    vocabulary: list[str] = field(default_factory=list)
    # onehot | language
    conditioning: str = "onehot"
    episodes_per_task: int = 50
    repo_id: str = "local/fetch_goals"
    # Dataset folder (must not exist); default $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None
    seed: int = 0
    # Frames kept after the first success (None/-1: the whole episode).
    hold_steps: int | None = 10
    max_attempts_factor: float = 3.0
    # Steps per episode; None = the suite's default.
    episode_length: int | None = None
    # Extra suite keyword arguments as a JSON/YAML object, e.g. '{"block_range": 0.03}'.
    suite_options: dict[str, Any] = field(default_factory=dict)
    progress: bool = True

    def validate(self) -> dict[str, Any]:
        """Check every flag and return the suite's keyword arguments (no simulator is started)."""
        from lerobot_anchors.envs.common import SuiteConfigError, available_suites, make_suite
        from lerobot_anchors.envs.conditioning import CONDITIONINGS

        suites = available_suites()
        if self.suite not in suites:
            raise GenerateCLIError(
                f"--suite={self.suite!r} is not a known suite; allowed: {', '.join(suites)}."
            )
        if self.conditioning not in CONDITIONINGS:
            raise GenerateCLIError(
                f"--conditioning={self.conditioning!r} is not known; allowed: {', '.join(CONDITIONINGS)}."
            )
        if self.episodes_per_task < 1:
            raise GenerateCLIError(f"--episodes_per_task={self.episodes_per_task} must be >= 1.")
        if not self.max_attempts_factor >= 1:
            raise GenerateCLIError(f"--max_attempts_factor={self.max_attempts_factor} must be >= 1.")
        if self.hold_steps is not None and self.hold_steps < -1:
            raise GenerateCLIError(f"--hold_steps={self.hold_steps} must be >= 0 (or -1 for whole episodes).")
        if self.episode_length is not None and self.episode_length < 1:
            raise GenerateCLIError(f"--episode_length={self.episode_length} must be >= 1.")
        if not self.repo_id or "/" not in self.repo_id:
            raise GenerateCLIError(
                f"--repo_id={self.repo_id!r} must look like '<user>/<name>', e.g. local/fetch_goals."
            )
        options = self.suite_options
        if isinstance(options, str):  # programmatic callers may pass the JSON text
            try:
                options = json.loads(options)
            except json.JSONDecodeError as e:
                raise GenerateCLIError(f"--suite_options={options!r} is not JSON: {e}.") from e
        if not isinstance(options, dict):
            raise GenerateCLIError(
                f"--suite_options={options!r} must be an object, e.g. '{{\"block_range\": 0.03}}'."
            )
        reserved = sorted({"tasks", "conditioning", "episode_length"} & set(options))
        if reserved:
            raise GenerateCLIError(f"--suite_options sets {reserved}: use the --{reserved[0]} flag instead.")

        # The full task list of the suite, for the error messages.
        probe = make_suite(self.suite)
        all_tasks = getattr(probe, "allowed_task_names", probe.task_names)()
        tasks = list(self.tasks) or probe.task_names()
        vocab = list(self.vocabulary) or tasks
        for flag, names in (("--tasks", tasks), ("--vocabulary", vocab)):
            unknown = [t for t in names if t not in all_tasks]
            if unknown:
                raise GenerateCLIError(
                    f"{flag} names unknown {self.suite} task(s) {unknown}; allowed: {','.join(all_tasks)}."
                )
            if len(set(names)) != len(names):
                raise GenerateCLIError(f"{flag} lists a task more than once: {names}.")
        missing = [t for t in tasks if t not in vocab]
        if missing:
            raise GenerateCLIError(f"--tasks {missing} are not in --vocabulary {vocab}; add them.")
        if self.root is not None and Path(self.root).exists():
            raise GenerateCLIError(
                f"--root={self.root!r} already exists; LeRobot creates it: pick a new folder."
            )

        kwargs: dict[str, Any] = {**options, "tasks": vocab, "conditioning": self.conditioning}
        if self.episode_length is not None:
            kwargs["episode_length"] = self.episode_length
        try:
            make_suite(self.suite, **kwargs)  # validates the suite options too
        except (SuiteConfigError, TypeError) as e:
            raise GenerateCLIError(f"--suite_options / --suite={self.suite}: {e}") from e
        except Exception as e:  # e.g. the language model is not installed
            raise GenerateCLIError(str(e)) from e
        self.tasks = tasks
        return kwargs


def run(cfg: GenerateConfig) -> int:
    """Validate, generate, print the summary; the process exit code."""
    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs.common import make_suite

    try:
        kwargs = cfg.validate()
    except GenerateCLIError as e:
        print(f"lerobot-anchors-generate: error: {e}", file=sys.stderr)
        return 2
    if cfg.root is None:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        root = Path(HF_LEROBOT_HOME) / cfg.repo_id
        if root.exists():
            print(f"lerobot-anchors-generate: error: {root} already exists; pass --root.", file=sys.stderr)
            return 2
    else:
        root = Path(cfg.root)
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
    )
    print(report.summary())
    print(f"report: {root / 'meta' / 'generation_report.json'}")
    extra = "".join(f" --env.{k}={v}" for k, v in kwargs.items() if k not in ("tasks", "conditioning"))
    print(
        f"evaluate with: --env.type={cfg.suite} --env.task={','.join(suite.task_names())} "
        f"--env.conditioning={cfg.conditioning}{extra}"
    )
    return 0 if report.complete else 1


def main(argv: Sequence[str] | None = None) -> int:
    import draccus

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = draccus.parse(GenerateConfig, args=list(sys.argv[1:] if argv is None else argv))
    code = run(cfg)
    if argv is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
