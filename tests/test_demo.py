"""The demo's code path (``examples/demo.py``, issue 23) at its tiny size, not its full length: the three runs
(sequential fine-tuning, RandER, AnchorER), the first task trained once and copied into all three, the
figure, ``demo_results.json`` and the progress lines. The full demo is measured by hand (docs/demo.md).

The runs are forked children of the test process (``--launch=fork``): the same trainer ``main()`` the
console script runs, without an interpreter start per run.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import re
import shutil
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
RUN_NAMES = {"sequential": "none", "RandER": "random", "AnchorER": "anchor"}
PROGRESS = re.compile(r"^\[demo\] (\S+)\s+task (\d+) (\S+)\s+(\d+) steps\s+(\d+) s\s+success (\S+)", re.M)


def load_demo():
    spec = importlib.util.spec_from_file_location("examples_demo", ROOT / "examples" / "demo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def run_demo(demo, *argv: str) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = demo.main(list(argv))
    return code, buf.getvalue()


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    """One tiny demo for the module's tests: (demo module, out folder, exit code, stdout)."""
    demo = load_demo()
    out = tmp_path_factory.mktemp("demo") / "out"
    code, stdout = run_demo(demo, "--size=tiny", f"--out={out}", "--launch=fork")
    return demo, out, code, stdout


def results_of(out: Path) -> dict:
    return json.loads((out / "demo_results.json").read_text())


def log_text(out: Path, name: str) -> str:
    return (out / "logs" / f"{name}.log").read_text(errors="replace")


def test_three_runs_finish_with_their_samplers(tiny_demo):
    _, out, code, stdout = tiny_demo
    assert code == 0, stdout[-3000:]
    res = results_of(out)
    assert set(res["runs"]) == set(RUN_NAMES)
    n = len(res["tasks"])
    assert n == 2
    for name, sampler in RUN_NAMES.items():
        run = res["runs"][name]
        assert run["sampler"] == sampler
        c = run["success_matrix"]
        assert len(c) == n and all(len(row) == n for row in c)
        assert c[1][0] is None  # task 1 not trained yet after task 0
        assert all(0.0 <= c[i][j] <= 1.0 for i in range(n) for j in range(i, n))
        state = json.loads((out / run["dir"] / "continual" / "state.json").read_text())
        assert state["trained"] == [True] * n and state["evaluated"] == [True] * n
    cfg = json.loads((out / res["runs"]["AnchorER"]["dir"] / "continual" / "config.json").read_text())
    assert cfg["continual"]["anchor"]["anchor_share"] == pytest.approx(0.2)
    assert cfg["continual"]["buffer"]["unit"] == "frames"
    rand = json.loads((out / res["runs"]["RandER"]["dir"] / "continual" / "config.json").read_text())
    assert rand["continual"]["buffer"] == cfg["continual"]["buffer"]  # the same buffer size for both


def test_first_task_is_trained_once_and_shared(tiny_demo):
    _, out, code, _ = tiny_demo
    assert code == 0
    res = results_of(out)
    steps = res["settings"]["steps"]
    base = out / res["shared_task0"]["dir"]
    shared = (base / "checkpoints" / f"{steps:06d}" / "pretrained_model" / "model.safetensors").read_bytes()
    task1_weights = {}
    for name in RUN_NAMES:
        run_dir = out / res["runs"][name]["dir"]
        (link,) = (run_dir / "checkpoints").glob("task_00_*")  # the stable name of task 0's checkpoint
        assert (link / "pretrained_model" / "model.safetensors").read_bytes() == shared, name
        (link1,) = (run_dir / "checkpoints").glob("task_01_*")
        task1_weights[name] = (link1 / "pretrained_model" / "model.safetensors").read_bytes()
        assert res["runs"][name]["success_matrix"][0][0] == res["shared_task0"]["success"]
        # the run resumed after task 0: its log has task-1 training steps and none of task 0
        text = log_text(out, name)
        assert re.search(r"task 1 step:\d", text), name
        assert not re.search(r"task 0 step:\d", text), name
    assert re.search(r"task 0 step:\d", log_text(out, res["shared_task0"]["dir"].split("/")[-1]))
    assert len(set(task1_weights.values())) == 3  # task 1 was trained three ways
    assert res["shared_task0"]["copied_into"] == list(RUN_NAMES)


def test_figure_results_and_reading(tiny_demo):
    _, out, code, stdout = tiny_demo
    assert code == 0
    res = results_of(out)
    assert {"tasks", "settings", "runs", "shared_task0", "targets", "reading", "figure", "timings_s"} <= set(res)
    for run in res["runs"].values():
        assert {"fwt", "nbt", "auc"} <= set(run["metrics"])
        assert run["command"][0] == "lerobot-continual-train"
    assert {"competent", "sequential_forgets", "success_after_own_training", "sequential_nbt"} <= set(res["targets"])
    fig = out / res["figure"]
    assert fig.parent == out and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    h, w = matplotlib.image.imread(fig).shape[:2]
    assert w > 2 * h  # three matrices side by side
    assert len(res["reading"]) == 2
    assert "one seed" in res["reading"][1] and "docs/results/" in res["reading"][1]
    for line in res["reading"]:
        assert line in stdout
    met = "yes" if res["targets"]["competent"] else "no"
    assert re.search(rf"^\[demo\] targets: every task >= 0.7 right after its training: {met} ", stdout, re.M)
    # the three matrices side by side: one header line names all three runs
    assert any(all(k in line for k in ("sequential", "RandER", "AnchorER")) for line in stdout.splitlines())


def test_progress_lines(tiny_demo):
    _, out, code, stdout = tiny_demo
    assert code == 0
    res = results_of(out)
    lines = [m.groups() for m in PROGRESS.finditer(stdout)]
    task0 = [g for g in lines if g[1] == "0"]
    assert len(task0) == 1 and task0[0][0] == "shared"  # task 0 trained (and reported) once
    assert task0[0][2] == res["tasks"][0] and int(task0[0][3]) == res["settings"]["steps"]
    task1 = {g[0]: g for g in lines if g[1] == "1"}
    assert set(task1) == set(RUN_NAMES)
    for name, g in task1.items():
        assert g[2] == res["tasks"][1]
        assert float(g[5]) == pytest.approx(res["runs"][name]["success_matrix"][1][1])


def test_rerun_trains_nothing_and_other_settings_are_refused(tiny_demo, tmp_path):
    demo, out, code, _ = tiny_demo
    assert code == 0
    again = tmp_path / "again"
    shutil.copytree(out, again, symlinks=True)
    (again / "demo_results.json").unlink()
    code2, stdout2 = run_demo(demo, "--size=tiny", f"--out={again}", "--launch=fork")
    assert code2 == 0, stdout2[-2000:]
    assert not PROGRESS.search(stdout2)  # every run was finished: nothing retrained
    assert results_of(again)["runs"]["RandER"]["success_matrix"] == results_of(out)["runs"]["RandER"]["success_matrix"]
    with pytest.raises(SystemExit, match="demo_config.json"):
        run_demo(demo, "--size=tiny", f"--out={again}", "--launch=fork", "--steps=5")
