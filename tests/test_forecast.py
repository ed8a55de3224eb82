"""The forgetting forecast: the pure function on planted cases (unit), the mining report's forecast and
step-2 diagnostics in a real run, and the ``lerobot-anchors-forecast`` CLI on that run's checkpoint
(integration: the tiny AnchorER run shared through ``support.anchor_tiny_run``, the CLI in-process)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import TINY_TASKS, anchor_tiny_run, assert_clean_error, run_main

from lerobot_anchors.anchors.forecast import FORECAST_METHOD, forecast_forgetting


def _planted(conflict_task: int, n_old_tasks: int = 3, per_task: int = 60, seed: int = 0):
    """Old tasks in well-separated latent clusters; the new task has frames near *every* old task, but
    only the frames near ``conflict_task`` carry a high disagreement (the planted conflict)."""
    rng = np.random.default_rng(seed)
    centres = np.eye(n_old_tasks, 8, dtype=np.float32) * 10.0
    old = np.concatenate([c + rng.normal(size=(per_task, 8)).astype(np.float32) * 0.3 for c in centres])
    tids = np.repeat(np.arange(n_old_tasks), per_task)
    new = np.concatenate([c + rng.normal(size=(20, 8)).astype(np.float32) * 0.3 for c in centres])
    near = np.repeat(np.arange(n_old_tasks), 20)
    d = np.where(near == conflict_task, 1.0, 0.12) + rng.uniform(0, 0.02, size=len(new))
    return old, tids, new, near, d


@pytest.mark.parametrize("conflict", [0, 1, 2])
def test_forecast_ranks_the_planted_conflicting_task_first(conflict):
    old, tids, new, _, d = _planted(conflict)
    mu = 0.1  # baseline: held-out old-task disagreement
    dis = np.flatnonzero(d > mu + 2 * 0.01)  # step 2 keeps every frame above mu + 2 sigma
    fc = forecast_forgetting(old, tids, new, dis, d, baseline=mu, k=5, task_names=TINY_TASKS)
    assert fc["method"] == FORECAST_METHOD
    assert fc["ranking"][0] == TINY_TASKS[conflict]
    values = [r["forecast"] for r in fc["per_task"]]
    others = [v for i, v in enumerate(values) if i != conflict]
    assert values[conflict] > 10 * max(others)  # low-disagreement neighbours get almost nothing
    assert fc["total"] == pytest.approx(sum(values))
    assert fc["per_task"][conflict]["anchor_share"] == pytest.approx(1 / 3, abs=0.05)  # share alone: no signal
    json.dumps(fc)  # JSON-safe as written into the report


def test_forecast_scales_with_the_conflict_and_handles_the_ablation():
    old, tids, new, near, d = _planted(1)
    dis = np.flatnonzero(d > 0.12)
    strong = forecast_forgetting(old, tids, new, dis, d, baseline=0.1, k=5)
    weak = forecast_forgetting(old, tids, new, dis, np.minimum(d, 0.2), baseline=0.1, k=5)
    assert weak["total"] < strong["total"]  # a milder disagreement forecasts less forgetting
    # no probe (the no-disagreement ablation): the overlap set counts with weight 1 -> share of the anchors
    ablation = forecast_forgetting(old, tids, new, np.flatnonzero(near == 2), None, k=5)
    assert ablation["ranking"][0] == "task 2" and ablation["baseline"] is None
    with pytest.raises(ValueError, match="disagreement_indices"):
        forecast_forgetting(old, tids, new, [len(new)], d)
    with pytest.raises(ValueError, match="old_task_ids"):
        forecast_forgetting(old, tids[:-1], new, dis, d)


# ---- a real run: the report's forecast and step-2 diagnostics, then the CLI on its checkpoint --------


@pytest.fixture
def anchor_run(tiny_dataset, session_cache):
    return anchor_tiny_run(session_cache, tiny_dataset)


@pytest.mark.integration
def test_mining_report_has_forecast_step2_and_positions(anchor_run):
    (report_path,) = sorted((anchor_run / "continual" / "tasks").glob("01_*/mining_report.json"))
    report = json.loads(report_path.read_text())
    s2 = report["step2"]
    assert s2["rule"] == "heldout" and s2["n_overlap"] >= s2["n_disagreement"] >= 0
    assert s2["pass_rate"] is not None and 0.0 <= s2["pass_rate"] <= 1.0
    assert s2["threshold"] == pytest.approx(s2["mu"] + 2 * s2["sigma"])
    pos = report["episode_positions"]
    for key in ("disagreement_set", "top_anchors"):
        assert sum(pos[key]["histogram_10_bins"]) == pos[key]["n"]
        assert pos[key]["n"] == 0 or 0.0 <= pos[key]["mean"] <= 1.0
    fc = report["forecast"]
    assert fc["method"] == FORECAST_METHOD and [r["task"] for r in fc["per_task"]] == [TINY_TASKS[0]]
    assert fc["n_disagreement"] == report["summary"]["n_disagreement"]
    assert (report_path.parent / "step2_diagnostics.png").stat().st_size > 0


@pytest.mark.integration
def test_forecast_cli_reproduces_the_runs_report_from_its_checkpoint(anchor_run, tiny_dataset, tmp_path):
    repo_id, root = tiny_dataset
    (ckpt,) = sorted((anchor_run / "checkpoints").glob("task_00_*"))
    out = tmp_path / "fc.json"
    r = run_main(
        "lerobot-anchors-forecast",
        f"--policy.path={ckpt / 'pretrained_model'}",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--continual.tasks=[{TINY_TASKS[0]}]",
        f"--new_task={TINY_TASKS[1]}",
        "--continual.miner.k=3",
        "--seed=7",
        f"--output={out}",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "rank" in r.stdout and TINY_TASKS[0] in r.stdout and "pass rate" in r.stdout
    record = json.loads(out.read_text())
    (report_path,) = sorted((anchor_run / "continual" / "tasks").glob("01_*/mining_report.json"))
    report = json.loads(report_path.read_text())
    assert record["step2"]["n_disagreement"] == report["step2"]["n_disagreement"]
    assert record["forecast"]["per_task"][0]["forecast"] == pytest.approx(
        report["forecast"]["per_task"][0]["forecast"], rel=1e-4, abs=1e-6
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--continual.tasks=[a]", "--new_task=b"], "--policy.path"),
        (["--policy.path=/nonexistent/pretrained_model", "--continual.tasks=[a]", "--new_task=b"], "--policy.path"),
        (["--new_task=x"], "--continual.tasks"),
        (["--continual.tasks=[a]", "--new_task=a"], "--new_task"),
        (["--continual.tasks=[a]"], "--new_task"),
        (["--continual.tasks=[a]", "--new_task=b", "--continual.miner.k=0"], "--continual.miner.k"),
        ([f"--continual.tasks=[{TINY_TASKS[0]}]", "--new_task=fly to the moon"], "--new_task"),
        (["--continual.tasks=[fly to the moon]", f"--new_task={TINY_TASKS[1]}"], "--continual.tasks"),
    ],
)
def test_forecast_cli_refuses_bad_input_naming_the_flag(args, needle, tmp_path, tiny_dataset, capsys):
    """Checked before the policy is loaded (the task names against the dataset's metadata only): exit 2,
    one line, the flag named."""
    from lerobot_anchors.cli.forecast import main

    policy = tmp_path / "pretrained_model"  # looks like a checkpoint; never loaded by these cases
    policy.mkdir()
    (policy / "config.json").write_text("{}")
    (policy / "model.safetensors").write_bytes(b"")
    repo_id, root = tiny_dataset
    base = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    if needle != "--policy.path":
        base.append(f"--policy.path={policy}")
    code = main([*base, *args])
    assert_clean_error(code, capsys.readouterr().err, 2, needle)


def test_step2_stats_and_plot_on_a_boundary_where_nothing_passes(tmp_path):
    """The one-hot failure mode made visible: no overlap frame passes mu + 2 sigma, the miner falls back
    to the whole overlap set, and the report says pass rate 0 (not 100 %)."""
    from lerobot_anchors.anchors import mine_anchors
    from lerobot_anchors.eval.plots import plot_step2_diagnostics
    from lerobot_anchors.train.mining import step2_stats

    old, tids, new, _, d = _planted(1)
    heldout = np.full(50, 5.0) + np.linspace(0, 0.1, 50)  # far above every new frame's disagreement
    res = mine_anchors(old, new, d, heldout_disagreement=heldout, k=3, seed=0)
    s2 = step2_stats(res, heldout, d)
    assert res.fallback is not None and s2["pass_rate"] == 0.0 and s2["n_disagreement"] == s2["n_overlap"]
    passing = mine_anchors(old, new, d, heldout_disagreement=np.full(50, 0.5), k=3, seed=0)
    s2p = step2_stats(passing, np.full(50, 0.5), d)
    assert passing.fallback is None and s2p["threshold"] == pytest.approx(0.5)
    assert s2p["pass_rate"] == pytest.approx(s2p["n_disagreement"] / s2p["n_overlap"]) and s2p["pass_rate"] > 0
    png = plot_step2_diagnostics(
        tmp_path / "s2.png", new_disagreement=d, overlap_idx=res.overlap_indices,
        disagreement_idx=res.disagreement_indices, threshold=s2["threshold"], rule="heldout",
        heldout_disagreement=heldout, disagreement_positions=np.linspace(0, 1, 9), anchor_positions=np.zeros(5),
        fallback=res.fallback,
    )  # fmt: skip
    assert png.stat().st_size > 0
