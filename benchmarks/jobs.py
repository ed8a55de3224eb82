"""Run many continual jobs (conditions x task orders x seeds) resumably, and summarise them.

Used by the demo (``examples/demo.py``) and the studies (``benchmarks/study.py``). Each job is one
``lerobot-continual-train`` process with one torch thread: on this 2-core machine two jobs run side by
side. A job whose ``continual/metrics.json`` says ``complete`` is never rerun; a job that was
interrupted is resumed (``--resume=true``) from its last checkpoint. Results are collected from the
jobs' own files, so a study can be spread over several sessions.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

def tracking_off() -> list[str]:
    """The flag that turns the installed LeRobot's experiment tracker off for local batch jobs: ``wandb`` is
    off by default on 0.6.1, ``trackio`` is on by default on 0.7 (it would log every job to a local DB)."""
    from lerobot_anchors.compat import tracking_flag_prefix

    return ["--trackio.enable=false"] if tracking_flag_prefix() == "trackio" else []


# A small diffusion policy that trains on one CPU thread in ~0.1 s per step at batch 64 (low-dim).
CPU_POLICY: list[str] = [
    "--policy.type=diffusion",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.n_obs_steps=2",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.drop_n_last_frames=7",
    "--policy.down_dims=[64,128,256]",
    "--policy.diffusion_step_embed_dim=64",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_inference_steps=10",
]
# The same, at GPU scale (the paper's U-Net width); pass --scale=gpu to the studies.
GPU_POLICY: list[str] = [
    "--policy.type=diffusion",
    "--policy.device=cuda",
    "--policy.push_to_hub=false",
    "--policy.n_obs_steps=2",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.drop_n_last_frames=7",
    "--policy.down_dims=[256,512,1024]",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_inference_steps=10",
]


@dataclass
class Job:
    """One continual run."""

    name: str
    out_dir: Path
    args: list[str]
    env: dict[str, str] = field(default_factory=dict)

    @property
    def metrics_path(self) -> Path:
        return self.out_dir / "continual" / "metrics.json"

    def is_complete(self) -> bool:
        try:
            return bool(json.loads(self.metrics_path.read_text()).get("complete"))
        except (OSError, ValueError):
            return False

    def command(self) -> list[str]:
        exe = Path(sys.executable).parent / "lerobot-continual-train"
        cmd = [str(exe), *self.args, f"--output_dir={self.out_dir}"]
        if self.out_dir.exists():
            cmd.append("--resume=true")
        return cmd


def _running_elsewhere(job: Job) -> bool:
    """A process (e.g. from an interrupted study invocation) is already training this job's run."""
    out = subprocess.run(
        ["pgrep", "-f", "--", f"--output_dir={job.out_dir}( |$)"], capture_output=True, text=True
    )
    return out.returncode == 0 and bool(out.stdout.strip())


def run_jobs(jobs: Sequence[Job], *, parallel: int = 2, log_dir: Path | None = None) -> dict[str, int]:
    """Run the incomplete jobs, ``parallel`` at a time; returns each job's exit code (0 = done before)."""
    pending = [j for j in jobs if not j.is_complete()]
    codes = {j.name: 0 for j in jobs if j.is_complete()}
    if not pending:
        return codes
    running: list[tuple[Job, subprocess.Popen, float]] = []
    env_base = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "TQDM_DISABLE": "1",
    }
    env_base.setdefault("MUJOCO_GL", "egl")
    while pending or running:
        while pending and len(running) < parallel:
            free = [j for j in pending if not _running_elsewhere(j)]
            if not free:
                break
            job = free[0]
            pending.remove(job)
            if job.is_complete():
                codes[job.name] = 0
                continue
            log_path = (log_dir or job.out_dir.parent) / f"{job.name}.log"
            log_path.parent.mkdir(parents=True, exist_ok=True)
            log = open(log_path, "a")  # noqa: SIM115 - closed when the process ends
            cmd = job.command()
            log.write(f"\n$ {' '.join(cmd)}\n")
            log.flush()
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**env_base, **job.env})
            proc._log = log  # type: ignore[attr-defined]
            running.append((job, proc, time.time()))
            print(f"[study] started {job.name} (log: {log_path})", flush=True)
        time.sleep(2)
        for item in list(running):
            job, proc, t0 = item
            if proc.poll() is not None:
                proc._log.close()  # type: ignore[attr-defined]
                running.remove(item)
                codes[job.name] = proc.returncode
                state = "done" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
                print(f"[study] {job.name} {state} in {time.time() - t0:.0f} s", flush=True)
    return codes


def load_run(out_dir: Path) -> dict | None:
    """A finished run's success matrix, task order and metrics (None when not finished)."""
    cdir = Path(out_dir) / "continual"
    try:
        metrics = json.loads((cdir / "metrics.json").read_text())
        sm = json.loads((cdir / "success_matrix.json").read_text())
    except (OSError, ValueError):
        return None
    if not metrics.get("complete"):
        return None
    c = np.array([[np.nan if v is None else v for v in row] for row in sm["matrix"]], dtype=float)
    return {"tasks": sm["tasks"], "c": c, "metrics": metrics}


def format_matrix(c: np.ndarray, tasks: Sequence[str], width: int = 18) -> str:
    head = " " * width + "".join(f"{'after ' + str(j):>10}" for j in range(len(tasks)))
    lines = [head]
    for i, t in enumerate(tasks):
        cells = "".join(f"{'-' if np.isnan(v) else f'{v:.2f}':>10}" for v in c[i])
        lines.append(f"{t[: width - 1]:<{width}}{cells}")
    return "\n".join(lines)
