"""Fault-injection harness shared by tests/test_reliability.py, tests/test_video.py and
benchmarks/fault_matrix.py.

A ``lerobot-continual-train`` run, with huggingface_hub routed to the loopback hub of tests/hub_support.py,
killed at named points through the hooks of ``lerobot_anchors.train.state`` (``LEROBOT_ANCHORS_CRASH_AT`` /
``LEROBOT_ANCHORS_SIGNAL_AT``), and the outcome that must not depend on the faults: success and loss
matrices, every boundary's manifest, the weights of every checkpoint.

Two ways to run it: :func:`run_train_forked` (a forked child of the test process: a real process that
``os._exit``s and takes real signals, without an interpreter start; the integration tier) and
:func:`run_train` (a new interpreter, for the e2e tier and the benchmark).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
from hub_support import HUB_TOKEN, FakeHub, hub_env
from support import CliResult

from lerobot_anchors.train.state import CRASH_ENV, SIGNAL_ENV

__all__ = [
    "CRASH_RC",
    "HUB_TOKEN",
    "SIGTERM_RC",
    "TRAIN_CLI",
    "Fault",
    "fault_env",
    "fault_schedule",
    "has_traceback",
    "outcome",
    "run_train",
    "run_train_forked",
]

CRASH_RC = 17  # maybe_crash's os._exit code: nothing of the run's own cleanup ran
SIGTERM_RC = 143  # a run stopped at a safe point by SIGTERM
TRAIN_CLI = "lerobot-continual-train"


def _timeout(timeout: float | None) -> float:
    """``timeout``, else ``$RELIABILITY_TIMEOUT_S``, else 900 s (a tiny run takes ~1 min on an idle core; a
    shared machine under heavy load needs more)."""
    return float(os.environ.get("RELIABILITY_TIMEOUT_S", "900")) if timeout is None else timeout


def fault_env(tmp: Path, hub: FakeHub | None = None, **points: str) -> dict[str, str]:
    """The run's environment (``hub_support.hub_env``: one thread, offline unless ``hub``, loopback only)
    with the fault point(s) ``crash=`` / ``signal=`` (``step:<global step>``, ``mining:<n>``, ...)."""
    env = hub_env(tmp, hub, **{CRASH_ENV: None, SIGNAL_ENV: None})
    if "crash" in points:
        env[CRASH_ENV] = points["crash"]
    if "signal" in points:
        env[SIGNAL_ENV] = points["signal"]
    return env


def run_train(
    tmp: Path, args: list[str], env: dict[str, str], timeout: float | None = None, prefix=()
) -> CliResult:
    """One ``lerobot-continual-train`` process (``prefix``: e.g. ``["nice", "-n", "5"]``), its driver in
    ``tmp``, huggingface_hub pointed at ``$FAKE_HUB_PORT`` of ``env``. e2e tier / benchmarks only."""
    import subprocess

    from hub_support import write_driver

    cmd = [*prefix, sys.executable, str(write_driver(tmp, TRAIN_CLI)), *map(str, args)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=_timeout(timeout))
    return CliResult(res.returncode, res.stdout, res.stderr, cmd)


def run_train_forked(args: list[str], env: dict[str, str], timeout: float | None = None) -> CliResult:
    """``lerobot-continual-train``'s ``main()`` in a forked child with ``env`` (``support.run_forked``),
    huggingface_hub pointed at ``$FAKE_HUB_PORT`` of ``env``: the fault hooks ``os._exit`` it or send it a
    real SIGTERM; the return code is what a process would return."""
    from hub_support import route_to_hub
    from support import run_forked

    return run_forked(TRAIN_CLI, *args, env=env, timeout=_timeout(timeout), before=route_to_hub)


# torchcodec without FFmpeg (LeRobot 0.6.1 logs it at import): a library's warning, not a traceback of ours.
_TORCHCODEC_NOISE = re.compile(
    r"\[start of libtorchcodec loading traceback\].*?\[end of libtorchcodec loading traceback\]", re.DOTALL
)


def has_traceback(text: str) -> bool:
    """Whether ``text`` (a run's stderr) holds a Python traceback, ignoring torchcodec's load warning."""
    return "Traceback" in _TORCHCODEC_NOISE.sub("", text)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def outcome(out: Path) -> dict:
    """What must not depend on faults: success and loss matrices, every boundary's manifest, the final
    weights and those of every numbered checkpoint (``checkpoints`` maps its name to the weights' sha256)."""
    from lerobot_anchors.samplers import BufferManifest

    cdir = out / "continual"
    tasks = sorted((cdir / "tasks").iterdir())
    ckpts = out / "checkpoints"
    return {
        "success": json.loads((cdir / "success_matrix.json").read_text())["matrix"],
        "loss": np.array(json.loads((cdir / "loss_matrix.json").read_text())["matrix"], dtype=float),
        "manifests": [BufferManifest.load(d / "buffer_manifest.json") for d in tasks],
        "weights": _sha256(ckpts / "last" / "pretrained_model" / "model.safetensors"),
        "checkpoints": {
            p.name: _sha256(p / "pretrained_model" / "model.safetensors")
            for p in sorted(ckpts.iterdir())
            if p.name.isdigit() and (p / "pretrained_model" / "model.safetensors").is_file()
        },
        "metrics_complete": json.loads((cdir / "metrics.json").read_text())["complete"],
    }


@dataclasses.dataclass(frozen=True)
class Fault:
    """One command of a faulted run: its fault point, the hub's state, and the exit code it must end with."""

    name: str
    rc: int
    crash: str | None = None
    signal: str | None = None
    hub_fails: bool = False  # the hub answers every commit with HTTP 500

    def points(self) -> dict[str, str]:
        return {k: v for k, v in (("crash", self.crash), ("signal", self.signal)) if v}


def fault_schedule(steps_per_task: int, save_freq: int) -> list[Fault]:
    """The kill points of a 2-task run, in order; each command resumes the previous one. The step points
    lie before the first ``save_freq`` checkpoint, one past it mid-task 0, and mid-task 1."""
    assert 1 < save_freq < steps_per_task, "save_freq must fall inside a task"
    before_first = max(1, save_freq // 2)
    past_first = save_freq + max(1, (steps_per_task - save_freq) // 4)
    in_task1 = steps_per_task + max(1, min(save_freq, steps_per_task) // 2)
    return [
        Fault("before the first checkpoint", CRASH_RC, crash=f"step:{before_first}"),
        Fault("mid-task past a save_freq checkpoint", CRASH_RC, crash=f"step:{past_first}"),
        Fault("during mining (boundary 1 mined, manifest unwritten)", CRASH_RC, crash="mining:1"),
        Fault("during buffer push (exported, not uploaded)", CRASH_RC, crash="push:1"),
        Fault("hub down: push retried and fails cleanly", 1, hub_fails=True),
        Fault("SIGTERM mid-task 1 (push retried first)", SIGTERM_RC, signal=f"step:{in_task1}"),
        Fault("during evaluation 1 (rollouts done, unwritten)", CRASH_RC, crash="eval:1"),
        Fault("resumed to the end", 0),
    ]
