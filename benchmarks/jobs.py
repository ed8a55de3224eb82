"""Run many continual jobs (conditions x task orders x seeds) resumably, and summarise them.

Used by the demo (``examples/demo.py``) and the studies (``benchmarks/study.py``). Each job is one
``lerobot-continual-train`` process with one torch thread: on this 2-core machine two jobs run side by
side. A job whose ``continual/metrics.json`` says ``complete`` is never rerun; a job that was
interrupted is resumed (``--resume=true``) from its last checkpoint. Results are collected from the
jobs' own files, so a study can be spread over several sessions.

A finished run's small files (matrices, metrics, state, mining summaries, buffer stats and manifests,
the exact command, versions and wall time; well under 1 MB) are copied by :func:`export_run` into a
folder that is committed to the repository (``docs/results/runs/...``), every machine path in them
rewritten to a placeholder (``<runs>``, ``<root>``, ``<venv>``, ``<home>``, else ``<local path>``). A committed
run is done on every machine: the studies never retrain it and summarise from the committed copies only,
so a queue outlives the machine that ran part of it.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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


# --------------------------------------------------------------------------------------------------------
# committed runs: the small files of a finished run, without machine paths
# --------------------------------------------------------------------------------------------------------
RUN_RECORD = "run.json"  # the committed copy's own record: command, versions, wall time, files
# continual/ files copied as they are (paths rewritten); continual/tasks/<NN>_<slug>/ files below.
EXPORT_TOP_FILES = ("success_matrix.json", "loss_matrix.json", "metrics.json", "state.json", "config.json")
EXPORT_TASK_FILES = (
    "eval.json",
    "buffer_stats.json",
    "buffer_manifest.json",
    "replay_counts.json",
    "mining_report.json",
    "independent_mining.json",
)
# Per-frame arrays that make a mining file large (hundreds of KB at the studies' sizes) and are not
# needed to read a result: the overlap / disagreement sets of the new task and the independent pass's
# score of every past frame. Their sizes stay in the report's summary; the top anchors stay.
EXPORT_DROP_KEYS = {
    "mining_report.json": ("overlap_new_indices", "disagreement_new_indices", "new_disagreement"),
    "independent_mining.json": ("indices", "scores"),
}
MAX_RUN_BYTES = 1_000_000  # warn above: a committed run is meant to stay well under 1 MB
LOCAL_PATH = "<local path>"
# An absolute POSIX path inside a string ("--dataset.root=/x/y", "saved to /x/z", "~/data"): a "/" or
# "~/" not preceded by a word char, ".", "-", "~", "/" or a placeholder's ">", and not followed by "/" (so
# "a/b" task names, repo ids, "https://host/x" URLs and "<runs>/x" are left alone).
_ABS_PATH = re.compile(r"(?<![\w.~/<>-])(?:~/|/(?!/))[^\s\"'`,;()\[\]{}<>|=]*")


def path_placeholders(runs: Path | None = None, root: Path | None = None) -> list[tuple[str, str]]:
    """(machine path, placeholder) pairs, longest first: ``--runs`` -> ``<runs>``, the repository ->
    ``<root>``, this Python's environment -> ``<venv>``, the home folder -> ``<home>``. Each path is listed as
    given and resolved (a symlinked temp dir has two spellings)."""
    pairs: list[tuple[str, str]] = []
    for path, ph in (
        (runs, "<runs>"),
        (root or Path(__file__).resolve().parents[1], "<root>"),
        (Path(sys.prefix), "<venv>"),
        (Path.home(), "<home>"),
    ):
        if path is None:
            continue
        for spelling in {str(Path(path)), str(Path(path).resolve())}:
            if len(spelling) > 1 and Path(spelling).is_absolute():
                pairs.append((spelling.rstrip("/"), ph))
    return sorted(set(pairs), key=lambda kv: -len(kv[0]))


def scrub_paths(obj: Any, placeholders: Sequence[tuple[str, str]]) -> Any:
    """``obj`` (JSON-like) with every machine path in its strings (keys too) rewritten: a known prefix to
    its placeholder (``/x/runs/fetch_goals/...`` -> ``<runs>/fetch_goals/...``), any other absolute path to
    ``<local path>``. Committed results name files relative to a placeholder, never this machine."""
    if isinstance(obj, dict):
        return {scrub_paths(k, placeholders): scrub_paths(v, placeholders) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [scrub_paths(v, placeholders) for v in obj]
    if not isinstance(obj, str) or "/" not in obj:
        return obj
    text = obj
    for path, ph in placeholders:
        text = re.sub(re.escape(path) + r"(?=$|[/\s\"'`,;:)\]}=])", lambda _m, ph=ph: ph, text)
    return _ABS_PATH.sub(lambda m: m.group(0) if len(m.group(0)) <= 1 else LOCAL_PATH, text)


def absolute_paths(obj: Any) -> list[str]:
    """Every absolute path left in the strings of ``obj`` (what :func:`scrub_paths` must leave none of)."""
    found: list[str] = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            found += absolute_paths(k) + absolute_paths(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            found += absolute_paths(v)
    elif isinstance(obj, str):
        found += [m.group(0) for m in _ABS_PATH.finditer(obj) if len(m.group(0)) > 1]
    return found


def is_committed(dest: Path) -> bool:
    """A committed copy of a finished run: its record and a complete ``continual/metrics.json``."""
    return (Path(dest) / RUN_RECORD).is_file() and load_run(dest) is not None


def _versions() -> dict[str, str | None]:
    """The runner's package versions (the environment that trained the run when exported as it ends)."""
    import platform
    from importlib import metadata

    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    try:
        import lerobot_anchors

        source = lerobot_anchors.__version__
    except ImportError:
        source = None
    return {
        "lerobot_policy_anchors": version("lerobot_policy_anchors") or source,
        "lerobot": version("lerobot"),
        "torch": version("torch"),
        "python": platform.python_version(),
    }


def _git_commit(root: Path) -> str | None:
    """The repository's checked-out commit, read from ``.git`` (no subprocess); None when not a checkout."""
    git = Path(root) / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head or None
        ref = head[5:]
        if (git / ref).is_file():
            return (git / ref).read_text().strip()
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split(" ", 1)[0]
    except OSError:
        return None
    return None


def run_wall_seconds(log: Path | None) -> float | None:
    """Seconds between the first and last LeRobot log line of a run's (last) invocation in its log."""
    if log is None or not Path(log).exists():
        return None
    text = Path(log).read_text(errors="replace").split("\n$ ")[-1]
    stamps = re.findall(r"^INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d)", text, flags=re.M)
    if len(stamps) < 2:
        return None
    t = [_dt.datetime.strptime(x, "%Y-%m-%d %H:%M:%S") for x in (stamps[0], stamps[-1])]
    return (t[1] - t[0]).total_seconds()


def export_run(
    out_dir: Path,
    dest: Path,
    *,
    command: Sequence[str],
    placeholders: Sequence[tuple[str, str]],
    record: dict[str, Any] | None = None,
    log: Path | None = None,
) -> dict[str, Any]:
    """Copy a finished run's small files to ``dest`` (the committed copy), machine paths rewritten.

    ``dest`` mirrors the run's ``continual/`` layout (so :func:`load_run` reads it like the run itself):
    the matrices, ``metrics.json``, ``state.json`` and ``config.json``, and per task the evaluation,
    buffer statistics, buffer manifest, replay counts and mining reports without their per-frame arrays
    (:data:`EXPORT_DROP_KEYS`); no checkpoint, latent or plot. ``run.json`` holds ``record`` (condition,
    order, seed, ...), the exact command, the package versions, the repository commit, the wall time (from
    ``log``) and every file with its size. Written to a temporary folder and renamed into place, so a
    crash never leaves half a committed run. Refuses a run that is not complete.
    """
    out_dir, dest = Path(out_dir), Path(dest)
    if load_run(out_dir) is None:
        raise ValueError(f"{out_dir} is not a finished run (continual/metrics.json is missing or not complete)")
    cdir = out_dir / "continual"
    tmp = dest.with_name(f".{dest.name}.exporting-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    files: dict[str, int] = {}
    dropped: dict[str, list[str]] = {}

    def copy_json(src: Path, rel: str) -> None:
        try:
            data = json.loads(src.read_text())
        except (OSError, ValueError) as exc:
            logger.warning("export: %s unreadable (%s); not copied", rel, exc)
            return
        drop = [k for k in EXPORT_DROP_KEYS.get(src.name, ()) if isinstance(data, dict) and k in data]
        for k in drop:
            data.pop(k)
        if drop:
            dropped[rel] = drop
        text = json.dumps(scrub_paths(data, placeholders), indent=1)
        target = tmp / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text + "\n")
        files[rel] = len(text) + 1

    for name in EXPORT_TOP_FILES:
        if (cdir / name).is_file():
            copy_json(cdir / name, f"continual/{name}")
    for tdir in sorted((cdir / "tasks").glob("[0-9][0-9]_*")):
        for name in EXPORT_TASK_FILES:
            if (tdir / name).is_file():
                copy_json(tdir / name, f"continual/tasks/{tdir.name}/{name}")
    info = {
        **(record or {}),
        "command": scrub_paths(" ".join(command), placeholders),
        "versions": _versions(),
        "git_commit": _git_commit(Path(__file__).resolve().parents[1]),
        "wall_s": run_wall_seconds(log),
        "exported_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "dropped_keys": dropped,
        "files": files,
        "total_bytes": sum(files.values()),
    }
    info = scrub_paths(info, placeholders)
    (tmp / RUN_RECORD).write_text(json.dumps(info, indent=1) + "\n")
    if info["total_bytes"] > MAX_RUN_BYTES:
        logger.warning("export: %s is %d bytes (> %d): check what grew", dest.name, info["total_bytes"], MAX_RUN_BYTES)
    dest.parent.mkdir(parents=True, exist_ok=True)
    old = dest.with_name(f".{dest.name}.replaced-{os.getpid()}")
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    return info


def format_matrix(c: np.ndarray, tasks: Sequence[str], width: int = 18) -> str:
    head = " " * width + "".join(f"{'after ' + str(j):>10}" for j in range(len(tasks)))
    lines = [head]
    for i, t in enumerate(tasks):
        cells = "".join(f"{'-' if np.isnan(v) else f'{v:.2f}':>10}" for v in c[i])
        lines.append(f"{t[: width - 1]:<{width}}{cells}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------
# sharing a first task between runs
# --------------------------------------------------------------------------------------------------------
def clone_first_task(base: Path, out: Path, steps: int, tasks: list[str] | None = None) -> bool:
    """Start ``out`` from ``base``'s finished first task, as a crashed-and-resumed run would.

    Exact, not an approximation: task 0 never replays (its buffer is empty whatever the sampler), every
    task starts from an RNG reseeded with (seed, task), and the trainer's resume is tested to reproduce
    an uninterrupted run. It saves a third of the training of every condition after the first (the
    studies, ``benchmarks/study.py``) and half of the demo's (``examples/demo.py``). ``out`` gets task 0's
    checkpoint (with its ``last`` and ``task_00_<task>`` links), task 0's folder and ``continual/state.json``
    trimmed to task 0; run the trainer on ``out`` with ``--resume=true`` and its own flags. Returns False
    (and copies nothing) when ``out`` exists or ``base`` has no finished and evaluated task 0.

    ``tasks``: ``out``'s own task order (the task strings), for a base of *another order with the same
    first task* and the same seed. Task 0's training and evaluation are the same there (its frames, seed,
    conditioning and evaluation do not depend on the later tasks: two such runs trained independently on
    fetch_goals gave task-0 weights with the same sha256), so only the state's task list changes. Returns
    False when the first tasks differ.
    """
    ckpt = base / "checkpoints" / f"{steps:06d}"
    state_path = base / "continual" / "state.json"
    if out.exists() or not ckpt.exists() or not state_path.exists():
        return False
    state = json.loads(state_path.read_text())
    if not (state["trained"][0] and state["evaluated"][0]):
        return False
    if tasks is not None:
        if not tasks or list(tasks)[0] != state["tasks"][0] or len(tasks) != len(state["tasks"]):
            return False
        state["tasks"] = list(tasks)
    n = len(state["tasks"])
    state.update(
        trained=[True] + [False] * (n - 1),
        evaluated=[True] + [False] * (n - 1),
        success=[[row[0]] + [None] * (n - 1) for row in state["success"]],
        loss=[[row[0]] + [None] * (n - 1) for row in state["loss"]],
        global_step=steps,
    )
    tmp = out.with_name(f"{out.name}.cloning-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(ckpt, tmp / "checkpoints" / ckpt.name, symlinks=True)
    (tmp / "checkpoints" / "last").symlink_to(ckpt.name)
    for link in (base / "checkpoints").glob("task_00_*"):  # the stable name lerobot-eval is pointed at
        if link.is_symlink() and Path(os.readlink(link)).name == ckpt.name:
            (tmp / "checkpoints" / link.name).symlink_to(ckpt.name)
    task0 = next((base / "continual" / "tasks").glob("00_*"))
    shutil.copytree(task0, tmp / "continual" / "tasks" / task0.name)
    (tmp / "continual" / "state.json").write_text(json.dumps(state, indent=2))
    try:
        tmp.rename(out)
    except OSError:  # another invocation cloned it first
        shutil.rmtree(tmp, ignore_errors=True)
        return False
    return True
