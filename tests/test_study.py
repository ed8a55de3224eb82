"""benchmarks/study.py: its runs and flags, the committed-run queue and the pages built from committed runs.

All in-process: fake finished run folders with the files a real run writes under ``continual/`` (no
training, no dataset, no subprocess).
"""

from __future__ import annotations

import importlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
TASKS = ["push_left", "push_right", "push_far"]


@pytest.fixture(scope="module")
def study():
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module("study")
    finally:
        sys.path.remove(str(BENCH))


@pytest.fixture(scope="module")
def jobs_mod(study):
    return sys.modules["jobs"]


def _jobs(study, argv, tmp_path):
    args = study.parse_args(["--study", "baselines", "--only", "none,random@0.01,anchor20@0.01", *argv])
    scale = dict(study.SCALES[args.scale])
    conds, _ = study.conditions(args.study, "off")
    conds = {k: v for k, v in conds.items() if k in args.only.split(",")}
    jobs = study.build_jobs(args, scale, TASKS, {t: t for t in TASKS}, conds, tmp_path, "tag")
    return args, jobs


def test_cpu_scale_is_the_competent_configuration(study):
    cpu = study.SCALES["cpu"]
    assert (cpu["steps"], cpu["episodes"], cpu["eval_episodes"], cpu["batch_size"]) == (3000, 50, 100, 64)
    assert "--policy.down_dims=[32,64,128]" in cpu["policy"]


def test_help_prints_and_exits_zero(study, capsys):
    with pytest.raises(SystemExit) as exc:
        study.parse_args(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "top 10 % of the overlap set" in out and "--commit_dir" in out and "--n_pairs" in out
    for flag in ("--reference_seeds",):
        assert flag not in out


def test_disagreement_steps_reaches_every_run_and_defaults_to_the_studies_setting(study, tmp_path):
    argv = ["--orders=2", "--seeds=1", "--disagreement_steps=2", "--disagreement_rule=heldout"]
    args, jobs = _jobs(study, argv, tmp_path)
    assert args.disagreement_steps == 2
    scale = study.SCALES["cpu"]
    assert study.run_tag(args, scale) == "s3000_b64_e50_ev100_ds2"
    args.disagreement_steps, args.conditioning, args.disagreement_rule = 0, "language", "top_share"
    assert study.run_tag(args, scale) == "s3000_b64_e50_ev100_cpu_language_top_share"
    assert len(jobs) == 6  # 3 conditions x 2 orders x 1 seed
    for meta in jobs.values():
        assert "--continual.miner.disagreement_steps=2" in meta["job"].args
        assert "--continual.miner.disagreement_threshold=heldout" in meta["job"].args
    args, jobs = _jobs(study, ["--orders=1", "--seeds=1"], tmp_path)
    flags = [a for m in jobs.values() for a in m["job"].args if a.startswith("--continual.miner.disagreement_steps")]
    if study.DISAGREEMENT_STEPS:
        assert len(flags) == len(jobs) and flags[0].endswith(f"={study.DISAGREEMENT_STEPS}")
    else:
        assert not flags  # the whole chunk: the trainer's own default, no flag
    rule = f"--continual.miner.disagreement_threshold={study.DISAGREEMENT_RULE}"
    assert all(rule in m["job"].args for m in jobs.values())
    with pytest.raises(SystemExit):
        study.parse_args(["--study", "baselines", "--disagreement_steps=-1"])


def test_no_reference_runs_and_the_run_folders_keep_their_names(study, tmp_path):
    args, jobs = _jobs(study, ["--orders=all", "--seeds=3"], tmp_path / "runs")
    assert len(jobs) == 3 * 6 * 3 and args.n_pairs == study.N_PAIRS and args.pair_method == "permutation"
    assert {m["seed"] for m in jobs.values()} == {1000, 1001, 1002}  # no separate RandER reference seeds
    meta = jobs[("anchor20@0.01", 4, 1002)]
    assert meta["job"].out_dir == tmp_path / "runs" / "tag" / "anchor20_at_0.01" / "order4_seed2"
    assert meta["commit"] == Path("docs/results/runs") / "fetch_goals" / "tag" / "anchor20_at_0.01" / "order4_seed2"
    with pytest.raises(SystemExit):
        study.parse_args(["--study", "baselines", "--reference_seeds=1"])
    with pytest.raises(SystemExit):
        study.parse_args(["--study", "baselines", "--summarize_only", "--export_only"])


# ---------------------------------------------------------------------------------------------- fake runs
def _write(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _matrix(seed: int, cond: str, order: int) -> list[list[float | None]]:
    """A plausible lower-triangular-free success matrix: learnt to ~0.9, forgotten by condition."""
    keep = {"random@0.01": 0.3, "anchor20@0.01": 0.5}.get(cond, 0.0) + 0.01 * (seed % 7) + 0.02 * order
    c = [[None] * 3 for _ in range(3)]
    for i in range(3):
        c[i][i] = 0.9
        for j in range(i + 1, 3):
            c[i][j] = round(max(0.0, min(1.0, c[i][j - 1] * (keep + 0.1 * (i == 1)))), 4)
    return c


def fake_run(out: Path, tasks: list[str], cond: str, order: int, seed: int, *, steps: int = 3000) -> Path:
    """The files a finished ``lerobot-continual-train`` run leaves (continual/ and a task-0 checkpoint),
    with machine paths where real runs have them and the per-frame arrays the export drops."""
    from lerobot_anchors.utils import slugify

    c = _matrix(seed, cond, order)
    cdir = out / "continual"
    _write(cdir / "success_matrix.json", {"tasks": tasks, "matrix": c})
    _write(cdir / "loss_matrix.json", {"tasks": tasks, "matrix": [[0.1] * 3 for _ in range(3)]})
    _write(cdir / "metrics.json", {"tasks_evaluated": 3, "complete": True, "nbt": 0.3, "task_names": tasks})
    _write(
        cdir / "state.json",
        {"tasks": tasks, "trained": [True] * 3, "evaluated": [True] * 3, "success": c, "loss": c, "global_step": 3 * steps},
    )
    _write(
        cdir / "config.json",
        {"output_dir": str(out), "dataset": {"root": str(out.parents[2] / "data_50ep")}, "policy": {"device": "cpu"},
         "note": f"saved to {out}/checkpoints and /opt/elsewhere/cache"},
    )  # fmt: skip
    for n, task in enumerate(tasks):
        tdir = cdir / "tasks" / f"{n:02d}_{slugify(task)}"
        _write(tdir / "eval.json", {"success": {t: {"success": 0.9} for t in tasks[: n + 1]}, "eval_s": 60.0})
        if n == 0:
            continue
        # boundary 1 starts from the shared task-0 policy: the same forecast in every condition
        fc = 0.5 + 0.01 * order + (0.0 if n == 1 else {"random@0.01": 0.1, "anchor20@0.01": 0.2}.get(cond, 0.3))
        _write(
            tdir / "mining_report.json",
            {
                "task_index": n,
                "summary": {"n_overlap": 40},
                "forecast": {"per_task": [{"task_index": i, "forecast": fc + 0.05 * i} for i in range(n)]},
                "overlap_new_indices": list(range(4000)),
                "disagreement_new_indices": list(range(2000)),
                "new_disagreement": [0.5] * 4000,
                "top_anchors": [{"index": 3, "episode": 0, "task": tasks[0], "score": 1.0, "frame_index": 3}],
                "latent_cache": {"dir": str(out / "continual" / "latents")},
            },
        )
        _write(tdir / "buffer_stats.json", {"task_index": n, "size": 12, "anchor_concentration": 0.4})
        _write(tdir / "buffer_manifest.json", {"indices": [1, 2, 3], "reasons": ["anchor", "random", "random"]})
        _write(tdir / "independent_mining.json", {"summary": {}, "indices": list(range(3000)), "scores": [0.1] * 3000})
        (tdir / "latent_pca.png").write_bytes(b"\x89PNG" + b"0" * 1000)
    (cdir / "plots").mkdir(parents=True, exist_ok=True)
    (cdir / "plots" / "success_matrix.png").write_bytes(b"\x89PNG")
    ckpt = out / "checkpoints" / f"{steps:06d}"
    (ckpt / "pretrained_model").mkdir(parents=True, exist_ok=True)
    (ckpt / "pretrained_model" / "model.safetensors").write_bytes(b"w" * 2048)
    log = out.parents[1] / "logs" / f"{cond}-o{order}-s{seed - 1000}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_text("\n$ lerobot-continual-train ...\nINFO 2026-01-01 10:00:00 start\nINFO 2026-01-01 10:14:30 end\n")
    return out


STUDY_ARGV = ["--study", "ablation", "--only", "random@0.01,anchor20@0.01", "--orders=2", "--seeds=2"]


def _setup(study, tmp_path):
    """Fake finished live runs of a 2-condition x 2-order x 2-seed study; the main() arguments for it."""
    argv = [*STUDY_ARGV, "--runs", str(tmp_path / "runs"), "--commit_dir", str(tmp_path / "repo" / "runs"),
            "--results", str(tmp_path / "repo" / "results")]  # fmt: skip
    args = study.parse_args(argv)
    scale = dict(study.SCALES[args.scale])
    tag = study.run_tag(args, scale)
    conds, _ = study.conditions(args.study, args.joint)
    conds = {k: v for k, v in conds.items() if k in args.only.split(",")}
    jobs = study.build_jobs(args, scale, TASKS, {t: t for t in TASKS}, conds, (tmp_path / "runs" / "fetch_goals"), tag)
    for (cond, k, seed), meta in jobs.items():
        fake_run(meta["job"].out_dir, meta["order_tasks"], cond, k, seed)
    return argv, jobs


def _all_strings(obj):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield k
            yield from _all_strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _all_strings(v)
    elif isinstance(obj, str):
        yield obj


def test_export_then_summarize_only_from_committed_runs(study, jobs_mod, tmp_path, monkeypatch):
    argv, jobs = _setup(study, tmp_path)
    monkeypatch.setattr(study, "ensure_dataset", lambda *a, **k: pytest.fail("the dataset must not be needed"))
    plots = study.write_plots
    monkeypatch.setattr(study, "write_plots", lambda *a, **k: None)  # drawn once, below
    assert study.main([*argv, "--export_only"]) == 0
    monkeypatch.setattr(study, "write_plots", plots)
    commit = tmp_path / "repo" / "runs"
    for meta in jobs.values():
        assert jobs_mod.is_committed(meta["commit"]), meta["commit"]
    one = jobs[("anchor20@0.01", 1, 1001)]["commit"]
    assert one == commit / "fetch_goals" / study.run_tag(study.parse_args(argv), study.SCALES["cpu"]) / \
        "anchor20_at_0.01" / "order1_seed1"  # fmt: skip
    files = sorted(str(p.relative_to(one)) for p in one.rglob("*") if p.is_file())
    assert "run.json" in files and "continual/success_matrix.json" in files and "continual/state.json" in files
    assert not any(f.endswith((".png", ".safetensors")) or "checkpoints" in f for f in files)
    report = json.loads(next(one.glob("continual/tasks/01_*/mining_report.json")).read_text())
    assert "overlap_new_indices" not in report and "new_disagreement" not in report and report["forecast"]
    assert "scores" not in json.loads(next(one.glob("continual/tasks/01_*/independent_mining.json")).read_text())
    record = json.loads((one / "run.json").read_text())
    assert record["condition"] == "anchor20@0.01" and record["order"] == 1 and record["seed"] == 1001
    assert record["wall_s"] == 870.0 and record["versions"]["python"] and record["total_bytes"] < 1_000_000
    assert record["command"].startswith("lerobot-continual-train ") and "--seed=1001" in record["command"]
    assert "--output_dir=<runs>/fetch_goals/" in record["command"] and record["run_dir"].startswith("<runs>/")
    # no absolute path of any kind in any committed JSON
    for path in commit.rglob("*.json"):
        text = path.read_text()
        assert str(tmp_path) not in text and "/opt/elsewhere" not in text, path
        leftover = jobs_mod.absolute_paths(json.loads(text))
        assert not leftover, (path, leftover)
    cfg = json.loads(next(commit.rglob("config.json")).read_text())
    assert cfg["output_dir"].startswith("<runs>/fetch_goals/") and cfg["dataset"]["root"] == "<runs>/fetch_goals/data_50ep"
    assert "<local path>" in cfg["note"]

    # a fresh clone: no run folder at all, the pages come from the committed copies only
    shutil.rmtree(tmp_path / "runs")
    shutil.rmtree(tmp_path / "repo" / "results", ignore_errors=True)
    assert study.main([*argv, "--summarize_only"]) == 0
    out = tmp_path / "repo" / "results" / "ablation_fetch_goals"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs_committed"] == summary["runs_planned"] == 8
    assert summary["conditions"]["anchor20@0.01"]["n_runs"] == 4
    regen = summary["regenerate"]
    assert regen.endswith("--summarize_only") and "--seeds=2" in regen and "--orders=2" in regen
    assert "--export_only" not in regen and "--runs" not in regen
    assert not [s for s in _all_strings(summary) if str(tmp_path) in s]
    assert not jobs_mod.absolute_paths(summary)
    assert (out / "comparison.png").is_file() and (out / "paired.png").is_file()
    page = (out / "README.md").read_text()
    assert "k = 2" in page and str(tmp_path) not in page and "8 of 8 committed" in page
    # forecast: boundary 1 is one forecast per (order, seed) shared by both conditions -> counted once
    fv = summary["forecast_validation"]
    assert fv["n_run_points"] == 8 * (1 + 2)  # per run: 1 old task at boundary 1, 2 at boundary 2
    assert fv["n_points"] == 4 * 1 + 8 * 2  # 4 (order, seed) x 1 shared + 8 runs x 2 distinct
    # paired comparisons are exact permutation tests over the 4 (order, seed) pairs
    nbt = next(c for c in summary["comparisons"] if c["metric"] == "nbt")
    assert nbt["n"] == 4 and nbt["method"] == "permutation (exact)" and nbt["p_value"] is not None
    # conflict pairs: cross-fitted on RandER, each seed's fold chosen on the other seed's runs only
    folds = summary["conflict_pairs"]["random@0.01"]["folds"]
    assert {f["fold"] for f in folds} == {1000, 1001}
    for f in folds:
        assert f["pairs"] and len(f["pairs"]) <= 2 and all(r[2] != f["fold"] for r in f["selection_runs"])
        assert all(r[0] == "random@0.01" for r in f["selection_runs"])
    for r in summary["conditions"]["anchor20@0.01"]["per_run"]:
        fold = next(f for f in folds if f["fold"] == r["seed"])
        assert r["conflict_pairs"] == fold["pairs"]


def test_the_queue_skips_committed_runs_and_clones_task0_only_from_a_live_run(study, jobs_mod, tmp_path, monkeypatch):
    argv, jobs = _setup(study, tmp_path)
    monkeypatch.setattr(study, "ensure_dataset", lambda suite, tasks, *a, **k: list(tasks))
    monkeypatch.setattr(study, "write_plots", lambda *a, **k: None)
    # commit everything, then lose the live folders of two runs that still have to be trained again
    assert study.main([*argv, "--export_only"]) == 0
    todo = jobs[("anchor20@0.01", 0, 1000)]
    shutil.rmtree(todo["commit"])
    shutil.rmtree(todo["job"].out_dir)
    seen = {}

    def fake_run_jobs(queue, **kw):
        seen["queue"] = [j.name for j in queue]
        return {}

    monkeypatch.setattr(study, "run_jobs", fake_run_jobs)
    assert study.main(argv) == 0
    assert seen["queue"] == [todo["job"].name]  # committed runs are done: never retrained

    # prepare(): a live base with its task-0 checkpoint is cloned ...
    prepare, failed = study.make_prepare(jobs, 3000, tmp_path / "logs")
    assert prepare(todo["job"]) is True
    assert (todo["job"].out_dir / "checkpoints" / "003000").is_dir()
    state = json.loads((todo["job"].out_dir / "continual" / "state.json").read_text())
    assert state["trained"] == [True, False, False] and state["global_step"] == 3000
    # ... a base that exists only as a committed copy cannot be: the run trains task 0 itself, and says so
    shutil.rmtree(todo["job"].out_dir)
    for meta in jobs.values():
        if (meta["order"], meta["seed"]) == (0, 1000) and meta is not todo:
            shutil.rmtree(meta["job"].out_dir)
    assert prepare(todo["job"]) is True and not todo["job"].out_dir.exists()
    log = (tmp_path / "logs" / f"{todo['job'].name}.log").read_text()
    assert "trains task 0 itself" in log and "committed" in log
    # a base still to be trained here is waited for
    base = jobs[("random@0.01", 1, 1001)]
    other = jobs[("anchor20@0.01", 1, 1001)]
    shutil.rmtree(base["commit"])
    shutil.rmtree(base["job"].out_dir)
    shutil.rmtree(other["job"].out_dir)
    assert prepare(other["job"]) is False
    failed.add(base["job"].name)
    assert prepare(other["job"]) is True


def test_scrub_paths_rewrites_every_machine_path(jobs_mod, tmp_path):
    runs = tmp_path / "runs"
    ph = jobs_mod.path_placeholders(runs=runs, root=tmp_path / "repo")
    data = {
        "a": f"--dataset.root={runs}/fetch_goals/data",
        str(tmp_path / "repo" / "x.json"): [f"{tmp_path}/other", "~/secret", "push_left/push_right", "https://h/x"],
        "n": 3,
        "frac": "c[i, n-1] / c[i, n]",
    }
    out = jobs_mod.scrub_paths(data, ph)
    assert out["a"] == "--dataset.root=<runs>/fetch_goals/data"
    assert "<root>/x.json" in out
    assert out["<root>/x.json"] == ["<local path>", "<local path>", "push_left/push_right", "https://h/x"]
    assert out["n"] == 3 and out["frac"] == data["frac"]
    assert not jobs_mod.absolute_paths(out) and jobs_mod.absolute_paths(data)
    assert np.isfinite(jobs_mod.run_wall_seconds(None) or 0.0)


def test_buffer_composition_counts_anchors_and_what_they_displaced(study):
    """The page's "why" rows: anchors by their task of origin, RandER frames displaced by task."""
    order = ["push_left", "push_right", "push_far"]
    anchor = {
        "indices": [10, 11, 40, 41, 42],
        "reasons": ["anchor", "anchor", "random", "random", "anchor"],
        "scores": [0.5, 1.5, None, None, 1.0],
        "task_ids": [0, 0, 1, 1, 1],
        "meta": {"displaced_rander_indices": [12, 43, 44]},
    }
    rander = {"indices": [12, 40, 41, 43, 44], "task_ids": [0, 1, 1, 1, 1]}
    comp = study.buffer_composition(anchor, order, rander)
    assert comp["buffer_frames"] == 5
    assert comp["anchors"] == {"push_left": 2, "push_right": 1}
    assert comp["anchor_score_mean"] == pytest.approx(1.0)
    assert comp["displaced"] == 3 and comp["displaced_from"] == {"push_left": 1, "push_right": 2}
    # without RandER's manifest only the count is known; a buffer without anchors has none
    assert "displaced_from" not in study.buffer_composition(anchor, order)
    plain = study.buffer_composition({"indices": [1], "reasons": ["random"], "task_ids": [0]}, order)
    assert plain["anchors"] == {} and plain["anchor_score_mean"] is None and plain["displaced"] == 0
    lines = study.format_why(
        [{"condition": "anchor20@0.01", "baseline": "random@0.01", "order": 0, "seed": 1000, "boundary": 1,
          "new_task": "push_right", **comp,
          "pairs": [{"old": "push_left", "delta": 0.1, "delta_baseline": 0.3, "a_minus_b": -0.2}]}]
    )
    assert any("push_left: +0.10 / +0.30 (-0.20)" in line and "push_left 1, push_right 2" in line for line in lines)


def test_task0_is_shared_across_orders_with_the_same_first_task(study, jobs_mod, tmp_path):
    """Orders 0 and 1 both start with push_left: order 1's base starts from order 0's live task 0, with
    its own task list, instead of training it again; a different first task is never cloned."""
    argv = ["--study", "ablation", "--only", "random@0.01,anchor20@0.01", "--orders=all", "--seeds=1"]
    args = study.parse_args([*argv, "--runs", str(tmp_path / "runs"), "--commit_dir", str(tmp_path / "c")])
    scale = dict(study.SCALES[args.scale])
    conds, _ = study.conditions(args.study, args.joint)
    conds = {k: v for k, v in conds.items() if k in args.only.split(",")}
    jobs = study.build_jobs(args, scale, TASKS, {t: t for t in TASKS}, conds, tmp_path / "runs", "tag")
    for (cond, k, seed), meta in jobs.items():
        fake_run(meta["job"].out_dir, meta["order_tasks"], cond, k, seed)
    base1, other1 = jobs[("random@0.01", 1, 1000)], jobs[("anchor20@0.01", 1, 1000)]
    assert base1["order_tasks"][0] == jobs[("random@0.01", 0, 1000)]["order_tasks"][0]
    assert base1["order_tasks"] != jobs[("random@0.01", 0, 1000)]["order_tasks"]
    for meta in (base1, other1):
        shutil.rmtree(meta["job"].out_dir)
    # without the task strings the base of order 1 trains task 0 itself (as before)
    prepare, _ = study.make_prepare(jobs, 3000, tmp_path / "logs")
    assert prepare(base1["job"]) is True and not base1["job"].out_dir.exists()
    prepare, _ = study.make_prepare(jobs, 3000, tmp_path / "logs", desc_of={t: t for t in TASKS})
    assert prepare(base1["job"]) is True
    state = json.loads((base1["job"].out_dir / "continual" / "state.json").read_text())
    assert state["tasks"] == base1["order_tasks"]  # its own order, not order 0's
    assert state["trained"] == [True, False, False] and state["global_step"] == 3000
    assert (base1["job"].out_dir / "checkpoints" / "003000").is_dir()
    assert "same first task" in (tmp_path / "logs" / f"{base1['job'].name}.log").read_text()
    # the other condition of order 1 starts from its own order's base now
    assert prepare(other1["job"]) is True
    assert json.loads((other1["job"].out_dir / "continual" / "state.json").read_text())["tasks"] == other1["order_tasks"]
    # a different first task (or length) is refused, and nothing is copied
    src = jobs[("random@0.01", 0, 1000)]["job"].out_dir
    assert not jobs_mod.clone_first_task(src, tmp_path / "x", 3000, tasks=["push_far", "push_left", "push_right"])
    assert not jobs_mod.clone_first_task(src, tmp_path / "y", 3000, tasks=["push_left", "push_far"])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
