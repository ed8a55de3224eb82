"""benchmarks/gpu_study.py: fails fast without CUDA, and its --dry_run runs the whole pipeline on CPU.

The dry run is the GPU study's pipeline with tiny sizes: camera datasets generated with
``lerobot-anchors-generate --video=true`` (one process per task), three continual runs side by side
(sequential fine-tuning, RandER 1 %, AnchorER 1 %) with the ResNet-18 diffusion policy of ``jobs.GPU_POLICY``
(narrow U-Net), evaluated in the camera env, and the results written. It has never run on a GPU
(docs/gpu.md). The dry run is e2e (the script and its console scripts as processes); the other two are
unit tests of the script's ``main`` and sizes, in-process.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from support import cli_env

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_study.py"


def _run(*args: str, timeout: float) -> subprocess.CompletedProcess:
    env = cli_env()
    env["PATH"] = f"{Path(sys.executable).parent}:{env.get('PATH', '')}"  # its console scripts
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture()
def gpu_study(monkeypatch):
    """``benchmarks/gpu_study.py`` imported as a module (benchmarks/ is a folder of scripts)."""
    monkeypatch.syspath_prepend(str(SCRIPT.parent))
    import gpu_study

    return gpu_study


def test_gpu_study_without_cuda_fails_fast_in_one_line(tmp_path, gpu_study, capsys, monkeypatch):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the study would run")
    import logging

    monkeypatch.setattr(logging.getLogger(), "handlers", [logging.NullHandler()])  # main's basicConfig: a no-op
    code = gpu_study.main([f"--out={tmp_path / 'out'}"])
    err = capsys.readouterr().err
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [lines[-1]] and "no CUDA device" in lines[-1] and "--dry_run" in lines[-1], err
    assert not (tmp_path / "out").exists()  # nothing generated or trained


def test_gpu_study_sizes_use_the_gpu_policy(gpu_study):
    """The GPU mode is the paper's camera policy; the dry run changes only device, widths and sizes."""
    from jobs import GPU_POLICY

    flags = gpu_study.policy_flags(gpu_study.GPU_SIZES)
    assert flags == GPU_POLICY  # nothing replaced at GPU sizes
    assert "--policy.vision_backbone=resnet18" in flags and "--policy.pretrained_backbone_weights=null" in flags
    dry = gpu_study.policy_flags(gpu_study.DRY_SIZES)
    assert "--policy.device=cpu" in dry and "--policy.vision_backbone=resnet18" in dry
    assert gpu_study.GPU_SIZES.crop < gpu_study.GPU_SIZES.image_size


@pytest.mark.e2e
def test_gpu_study_dry_run_end_to_end(tmp_path):
    res = _run("--dry_run", f"--out={tmp_path}", timeout=900)
    assert res.returncode == 0, res.stderr[-4000:]
    record = json.loads((tmp_path / "dry_run" / "results.json").read_text())
    assert record["dry_run"] is True
    assert set(record["runs"]) == {"none", "random_at_0.01", "anchor20_at_0.01"}
    for name, run in record["runs"].items():
        assert run is not None, name
        matrix = run["matrix"]
        assert len(matrix) == 3 and all(len(row) == 3 for row in matrix)
        # every seen task was evaluated after every task (lower triangle and diagonal filled)
        assert all(matrix[i][j] is not None and 0 <= matrix[i][j] <= 1 for j in range(3) for i in range(j + 1))
    # AnchorER mined at both boundaries on the camera latents
    anchor_run = tmp_path / "dry_run" / "runs" / "anchor20_at_0.01"
    assert len(sorted(anchor_run.rglob("mining_report.json"))) == 2, sorted(p.name for p in anchor_run.rglob("*.json"))
    info = json.loads((tmp_path / "dry_run" / "data" / "push_left" / "meta" / "info.json").read_text())
    assert info["features"]["observation.image"]["dtype"] == "video"
    assert set(record["timings_s"]) == {"generate", "runs", "total"}
