"""A 3-task continual study on camera observations with the paper's ResNet-18 diffusion policy, in < 10 minutes
on one GPU (issue 16). NOT RUN ON A GPU YET: the sizes below come from CPU measurements and an assumed GPU
speed-up (docs/gpu.md, "Sizing"); the first GPU session should read ``timings`` in the results and resize.

::

    python benchmarks/gpu_study.py                      # on the GPU machine (fails in one line without CUDA)
    python benchmarks/gpu_study.py --dry_run            # the same pipeline on CPU, tiny sizes (~1 minute)

Pipeline (the same in both modes, only the sizes differ):

1. **Camera datasets**: ``lerobot-anchors-generate --suite=fetch_goals --video=true`` with the camera on
   (``obs_type=pixels_agent_pos``, 84 px; dry run 32 px), one process and one dataset per task side by side
   (generation is single-threaded CPU work; the GPU machine has 16 cores), every dataset with the same
   conditioning vocabulary. The runs read them together through ``--continual.datasets``.
2. **Three runs side by side** on the one GPU, one order (push_left -> push_right -> push_far), seed 1000:
   sequential fine-tuning (``none``), RandER at 1 % of past data (``random@0.01``) and AnchorER at 1 %
   (``anchor20@0.01``: 20 % of the buffer from mined anchors, the rest RandER). The policy is
   ``jobs.GPU_POLICY`` (``--scale=gpu`` of the studies). The miner encodes frames with the diffusion
   adapter, whose latent includes the ResNet-18 features of the camera (docs/policies.md).
3. **Results** in ``--out``/``results.json`` and ``README.md``: each run's success matrix, FWT/NBT/AUC,
   the device, the sizes and the wall time of every phase.

Resumable: a finished dataset or run is never redone (``jobs.run_jobs``), an interrupted run resumes.
Exit codes: 0 all runs complete; 1 a phase failed (its log is named); 2 no CUDA device (without
``--dry_run``) or bad flags.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/ is a folder of scripts, not a package
from jobs import (  # noqa: E402
    GPU_CAMERA_ENV_FLAGS,
    GPU_CAMERA_SUITE_OPTIONS,
    GPU_DATA_FLAGS,
    GPU_POLICY,
    Job,
    format_matrix,
    load_run,
    run_jobs,
    tracking_off,
)

logger = logging.getLogger("gpu_study")

SUITE = "fetch_goals"
TASKS = ["push_left", "push_right", "push_far"]
CONDITIONS: dict[str, list[str]] = {
    "none": ["--continual.sampler=none"],
    "random@0.01": [
        "--continual.sampler=random",
        "--continual.buffer.unit=fraction",
        "--continual.buffer.budget=0.01",
    ],
    "anchor20@0.01": [
        "--continual.sampler=anchor",
        "--continual.anchor.anchor_share=0.2",
        "--continual.buffer.unit=fraction",
        "--continual.buffer.budget=0.01",
    ],
}
SEED = 1000


@dataclass(frozen=True)
class Sizes:
    """Everything that decides the cost of the study (docs/gpu.md, "Sizing", for how these were chosen)."""

    demos_per_task: int
    steps_per_task: int
    batch_size: int
    eval_episodes: int
    eval_batch_size: int
    image_size: int
    crop: int
    heldout_episodes: int
    down_dims: str
    eval_episode_length: int | None  # None: the suite's own (fetch_goals: 50 steps)
    device: str


# One GPU, < 10 minutes wall (assumed ~0.2 s per step of one of three concurrent runs at batch 64; docs/gpu.md).
GPU_SIZES = Sizes(
    demos_per_task=30,
    steps_per_task=300,
    batch_size=64,
    eval_episodes=10,
    eval_batch_size=10,
    image_size=84,
    crop=76,
    heldout_episodes=2,
    down_dims="[256,512,1024]",
    eval_episode_length=None,
    device="cuda",
)
# The same pipeline on CPU in about a minute (the test tests/test_gpu_study.py runs it).
DRY_SIZES = Sizes(
    demos_per_task=2,
    steps_per_task=2,
    batch_size=4,
    eval_episodes=1,
    eval_batch_size=1,
    image_size=32,
    crop=28,
    heldout_episodes=1,
    down_dims="[16,32]",
    eval_episode_length=8,
    device="cpu",
)


def cuda_device_name() -> str | None:
    """The first CUDA device's name, or None when torch sees none."""
    import torch

    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else None


def policy_flags(s: Sizes) -> list[str]:
    """``jobs.GPU_POLICY`` with this mode's device, crop and (dry run only) U-Net width."""
    replace = {
        "--policy.device=": f"--policy.device={s.device}",
        "--policy.crop_shape=": f"--policy.crop_shape=[{s.crop},{s.crop}]",
        "--policy.down_dims=": f"--policy.down_dims={s.down_dims}",
    }
    out = []
    for flag in GPU_POLICY:
        key = next((k for k in replace if flag.startswith(k)), None)
        out.append(replace[key] if key else flag)
    if s.device == "cpu":
        out += ["--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8"]
        out = [f if not f.startswith("--policy.num_inference_steps=") else "--policy.num_inference_steps=2" for f in out]
    return out


def camera_options(s: Sizes) -> dict:
    opts = dict(GPU_CAMERA_SUITE_OPTIONS[SUITE])
    opts["image_size"] = s.image_size
    return opts


def env_flags(s: Sizes) -> list[str]:
    flags = [f for f in GPU_CAMERA_ENV_FLAGS[SUITE] if not f.startswith("--env.image_size=")]
    flags.append(f"--env.image_size={s.image_size}")
    if s.eval_episode_length is not None:
        flags.append(f"--env.episode_length={s.eval_episode_length}")
    return flags


def generate(s: Sizes, data_root: Path, log_dir: Path) -> dict[str, Path]:
    """One camera dataset per task, generated side by side; existing complete ones are kept."""
    exe = Path(sys.executable).parent / "lerobot-anchors-generate"
    roots = {t: data_root / t for t in TASKS}
    procs = []
    for k, task in enumerate(TASKS):
        if (roots[task] / "meta" / "info.json").exists():
            continue
        cmd = [
            str(exe),
            f"--suite={SUITE}",
            f"--tasks=[{task}]",
            f"--vocabulary=[{','.join(TASKS)}]",
            f"--episodes_per_task={s.demos_per_task}",
            f"--repo_id=local/gpu_study_{task}",
            f"--root={roots[task]}",
            f"--seed={10_000 * k}",
            f"--suite_options={json.dumps(camera_options(s))}",
            "--video=true",
            "--progress=false",
        ]
        log_dir.mkdir(parents=True, exist_ok=True)
        log = open(log_dir / f"generate_{task}.log", "w")  # noqa: SIM115 - closed below
        procs.append((task, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log))
    failed = []
    for task, proc, log in procs:
        if proc.wait() != 0:
            failed.append(task)
        log.close()
    if failed:
        raise RuntimeError(
            f"generation failed for {failed}; see {[str(log_dir / f'generate_{t}.log') for t in failed]}"
        )
    return roots


def build_jobs(s: Sizes, roots: dict[str, Path], runs_root: Path) -> list[Job]:
    from lerobot_anchors.envs.common import make_suite

    suite = make_suite(SUITE, tasks=TASKS)
    descriptions = [suite.task_description(t) for t in TASKS]
    first, *rest = TASKS
    common = [
        f"--dataset.repo_id=local/gpu_study_{first}",
        f"--dataset.root={roots[first]}",
        f"--continual.datasets=[{','.join(f'local/gpu_study_{t}@{roots[t]}' for t in rest)}]",
        *GPU_DATA_FLAGS,
        *policy_flags(s),
        f"--env.type={SUITE}",
        f"--env.task={','.join(TASKS)}",
        *env_flags(s),
        f"--continual.tasks=[{','.join(descriptions)}]",
        f"--continual.steps_per_task={s.steps_per_task}",
        f"--batch_size={s.batch_size}",
        "--continual.replay_share=0.5",
        f"--continual.eval.n_episodes={s.eval_episodes}",
        f"--continual.eval.batch_size={s.eval_batch_size}",
        f"--continual.heldout_episodes={s.heldout_episodes}",
        "--log_freq=50",
        f"--seed={SEED}",
        *tracking_off(),
    ]
    return [
        Job(name.replace("@", "_at_"), runs_root / name.replace("@", "_at_"), [*common, *cargs])
        for name, cargs in CONDITIONS.items()
    ]


def summarize(jobs: list[Job], s: Sizes, timings: dict, device: str, dry_run: bool, out: Path) -> dict:
    """``results.json`` and ``README.md`` from the runs' own files."""
    runs = {}
    lines = [
        "# GPU study (benchmarks/gpu_study.py)" + (" — DRY RUN on CPU, tiny sizes" if dry_run else ""),
        "",
        f"Device: {device}. Sizes: `{json.dumps(asdict(s))}`. Timings (s): `{json.dumps(timings)}`.",
        "",
    ]
    for job in jobs:
        run = load_run(job.out_dir)
        if run is None:
            runs[job.name] = None
            lines += [f"## {job.name}: not complete (log: {job.out_dir.parent / 'logs' / (job.name + '.log')})", ""]
            continue
        m = run["metrics"]
        keep = {k: m.get(k) for k in ("fwt", "nbt", "auc", "final_mean") if k in m}
        runs[job.name] = {"tasks": run["tasks"], "matrix": run["c"].tolist(), "metrics": keep}
        lines += [f"## {job.name}", "", "```", format_matrix(run["c"], run["tasks"], width=40), "```", f"{keep}", ""]
    record = {
        "dry_run": dry_run,
        "device": device,
        "sizes": asdict(s),
        "conditions": CONDITIONS,
        "timings_s": timings,
        "runs": runs,
        "machine": {"python": platform.python_version(), "host": platform.node()},
    }
    (out / "results.json").write_text(json.dumps(record, indent=2, default=str))
    (out / "README.md").write_text("\n".join(lines))
    return record


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/gpu_study"), help="datasets, runs and results")
    p.add_argument("--dry_run", action="store_true", help="the same pipeline on CPU with tiny sizes")
    p.add_argument("--parallel", type=int, default=3, help="runs at a time (all on the one GPU)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[gpu_study] %(message)s")
    device = "cpu (dry run)"
    if not args.dry_run:
        name = cuda_device_name()
        if name is None:
            print(
                "gpu_study: no CUDA device visible to torch; run it on a GPU machine, or pass --dry_run for the "
                "CPU pipeline check.",
                file=sys.stderr,
            )
            return 2
        device = name
    s = DRY_SIZES if args.dry_run else GPU_SIZES
    out = args.out.resolve() / ("dry_run" if args.dry_run else "gpu")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.time()
    try:
        roots = generate(s, out / "data", out / "logs")
    except RuntimeError as e:
        print(f"gpu_study: {e}", file=sys.stderr)
        return 1
    timings["generate"] = round(time.time() - t0, 1)
    logger.info("camera datasets ready in %.0f s", timings["generate"])
    jobs = build_jobs(s, roots, out / "runs")
    t1 = time.time()
    codes = run_jobs(jobs, parallel=args.parallel, log_dir=out / "runs" / "logs")
    timings["runs"] = round(time.time() - t1, 1)
    timings["total"] = round(time.time() - t0, 1)
    summarize(jobs, s, timings, device, args.dry_run, out)
    logger.info("results: %s (total %.0f s)", out / "results.json", timings["total"])
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        print(f"gpu_study: runs failed {bad}; logs in {out / 'runs' / 'logs'}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
