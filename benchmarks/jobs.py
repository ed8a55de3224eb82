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
from collections.abc import Callable, Sequence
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
# The studies' CPU policy: the competent configuration (docs/results/competence_fetch_goals.md): the same
# U-Net at a third of the width (~1.2 M parameters); with enough steps per task it reaches the experts'
# success where the wider one trained 600 steps reached 0.25-0.55.
STUDY_CPU_POLICY: list[str] = [
    *(f for f in CPU_POLICY if not f.startswith("--policy.down_dims=")),
    "--policy.down_dims=[32,64,128]",
]
# GPU scale, camera observations: the paper's diffusion policy (ResNet-18 vision backbone, trained from
# scratch because there is no hub here, group norm as LeRobot requires for from-scratch backbones, the
# paper's [256,512,1024] U-Net, ~77 M parameters) on 84 px camera frames cropped to 76 px (random crop in
# training, centre crop in eval, as LeRobot's PushT recipe crops 96 -> 84). Pass --scale=gpu to the studies;
# benchmarks/gpu_study.py runs a 3-task study with it in under 10 minutes (docs/gpu.md). NOT RUN ON A GPU YET.
GPU_IMAGE_SIZE = 84
GPU_CROP = 76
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
    "--policy.vision_backbone=resnet18",
    "--policy.pretrained_backbone_weights=null",
    "--policy.use_group_norm=true",
    f"--policy.crop_shape=[{GPU_CROP},{GPU_CROP}]",
]
# Dataset flags every camera run needs: the continual trainer normalises cameras with the dataset's own
# statistics (ImageNet statistics are for pretrained backbones).
GPU_DATA_FLAGS: list[str] = ["--dataset.use_imagenet_stats=false"]
# Per suite: the generator's camera options (lerobot-anchors-generate --suite_options=... --video=true)
# and the matching env flags (the env must render the same frames the dataset holds).
GPU_CAMERA_SUITE_OPTIONS: dict[str, dict] = {
    "fetch_goals": {"obs_type": "pixels_agent_pos", "image_size": GPU_IMAGE_SIZE},
    "metaworld_pairs": {"obs_type": "pixels_agent_pos", "render_size": GPU_IMAGE_SIZE},
}
GPU_CAMERA_ENV_FLAGS: dict[str, list[str]] = {
    "fetch_goals": ["--env.obs_type=pixels_agent_pos", f"--env.image_size={GPU_IMAGE_SIZE}"],
    "metaworld_pairs": ["--env.obs_type=pixels_agent_pos", f"--env.render_size={GPU_IMAGE_SIZE}"],
}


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

    @property
    def lock_path(self) -> Path:
        return self.out_dir.with_name(f".{self.out_dir.name}.lock")

    def try_lock(self) -> bool:
        """Claim this job for this process (atomic create of a lock file holding our pid).

        Two study invocations side by side never train the same run: the second sees the lock. A lock
        whose pid is no longer alive (an interrupted invocation) is stale and is taken over.
        """
        self.lock_path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.lock_path.read_text().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid == os.getpid():
                    return True
                if pid and _pid_alive(pid):
                    return False
                self.lock_path.unlink(missing_ok=True)  # stale: its owner is gone
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return True
        return False

    def unlock(self) -> None:
        try:
            if int(self.lock_path.read_text().strip() or 0) == os.getpid():
                self.lock_path.unlink()
        except (OSError, ValueError):
            pass

    def command(self) -> list[str]:
        exe = Path(sys.executable).parent / "lerobot-continual-train"
        cmd = [str(exe), *self.args, f"--output_dir={self.out_dir}"]
        if self.out_dir.exists():
            cmd.append("--resume=true")
        return cmd


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _running_elsewhere(job: Job) -> bool:
    """A process (e.g. from an interrupted study invocation) is already training this job's run."""
    out = subprocess.run(
        ["pgrep", "-f", "--", f"--output_dir={job.out_dir}( |$)"], capture_output=True, text=True
    )
    return out.returncode == 0 and bool(out.stdout.strip())


def run_jobs(
    jobs: Sequence[Job],
    *,
    parallel: int = 2,
    log_dir: Path | None = None,
    prepare: Callable[[Job], bool] | None = None,
    on_finish: Callable[[Job, int], None] | None = None,
) -> dict[str, int]:
    """Run the incomplete jobs, ``parallel`` at a time, in the given order; each job's exit code (0 = done).

    ``prepare(job)`` is called just before a job starts and returns False while the job is not ready
    (e.g. it waits for the run it starts from); such a job is retried later and the next ready one
    starts instead. ``on_finish(job, code)`` is called as each job ends (the studies re-summarise there,
    so results are on disk after every run). A job another process is training (its lock is held, or
    its output folder is in a running command line) is waited for, not started twice. Jobs that can never
    become ready (nothing runs here or elsewhere, and ``prepare`` still says no) get code -2.
    """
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
        waiting_elsewhere = False
        for job in list(pending):
            if len(running) >= parallel:
                break
            if job.is_complete():
                pending.remove(job)
                codes[job.name] = 0
                continue
            if not job.try_lock():
                waiting_elsewhere = True
                continue
            if job.is_complete():  # finished by another process between the checks
                job.unlock()
                pending.remove(job)
                codes[job.name] = 0
                continue
            if prepare is not None and not prepare(job):
                job.unlock()
                continue
            if _running_elsewhere(job):  # e.g. started by hand, or by a runner without locks
                job.unlock()
                waiting_elsewhere = True
                continue
            pending.remove(job)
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
        if not running and pending and not waiting_elsewhere:
            for job in pending:
                codes[job.name] = -2
                print(f"[study] {job.name}: never became ready (the run it starts from failed?)", flush=True)
            break
        time.sleep(2)
        for item in list(running):
            job, proc, t0 = item
            if proc.poll() is not None:
                proc._log.close()  # type: ignore[attr-defined]
                running.remove(item)
                job.unlock()
                codes[job.name] = proc.returncode
                state = "done" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
                print(f"[study] {job.name} {state} in {time.time() - t0:.0f} s", flush=True)
                if on_finish is not None:
                    try:
                        on_finish(job, proc.returncode)
                    except Exception:  # noqa: BLE001 - a summary must never stop the queue
                        logger.exception("on_finish failed after %s", job.name)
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
    if sm.get("joint_reference") or metrics.get("joint_reference"):
        # the joint reference has one row: the final policy on every task (no sequence, no NBT/FWT)
        row = np.array([np.nan if v is None else v for v in sm["matrix"][0]], dtype=float)
        return {"tasks": sm["tasks"], "c": None, "final": row, "joint": True, "metrics": metrics}
    c = np.array([[np.nan if v is None else v for v in row] for row in sm["matrix"]], dtype=float)
    return {"tasks": sm["tasks"], "c": c, "final": c[:, -1], "joint": False, "metrics": metrics}


def format_matrix(c: np.ndarray, tasks: Sequence[str], width: int = 18) -> str:
    head = " " * width + "".join(f"{'after ' + str(j):>10}" for j in range(len(tasks)))
    lines = [head]
    for i, t in enumerate(tasks):
        cells = "".join(f"{'-' if np.isnan(v) else f'{v:.2f}':>10}" for v in c[i])
        lines.append(f"{t[: width - 1]:<{width}}{cells}")
    return "\n".join(lines)
