"""Experiment tracking for real: a continual run logs to the installed LeRobot's own tracker, read back from
that tracker's own local store (not a spy).

* LeRobot 0.7: a local Trackio run (``--trackio.push_to_hub=false``; ``TRACKIO_DIR`` points Trackio's
  SQLite store at a temporary folder), read back with Trackio's ``SQLiteStorage.get_logs``.
* LeRobot 0.6.1: W&B in offline mode (``--wandb.mode=offline``), whose run file
  (``<output_dir>/wandb/offline-run-*/run-*.wandb``) is read back with W&B's own record reader.

Either way the run must have received, at every boundary: the per-task success of every seen task
(``eval/success/<task>``), the mining statistics (``train/mining/*``) and the success matrix so far
(``eval/matrix/success``, a table). The rollouts run in the toy suite of ``tests/fixtures/toy_suite``.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
from fixtures.visible import visible_package

from lerobot_anchors.train.tracking import matrix_table, mining_scalars

TOY_TASKS = ["reach_left", "reach_right", "reach_up"]
DESCRIPTIONS = [f"move the point to the {t.split('_')[1]} goal" for t in TOY_TASKS]
STEPS = 2


# ----------------------------------------------------------------------------------------------------------
# Pure pieces (unit)
# ----------------------------------------------------------------------------------------------------------
def test_matrix_table_has_a_row_per_task_and_a_column_per_evaluation():
    m = [[0.5, 0.25, None], [None, 1.0, math.nan], [None, None, None]]
    columns, rows = matrix_table(m, ["a", "b", "c"], upto=1)
    assert columns == ["task", "after_0", "after_1"]
    assert rows == [["a", 0.5, 0.25], ["b", None, 1.0], ["c", None, None]]
    _, full = matrix_table(m, ["a", "b", "c"], upto=2)
    assert full[1] == ["b", None, 1.0, None]  # NaN is not a measurement


def test_mining_scalars_flattens_the_report():
    report = {
        "n_old": 40,
        "n_new": 20,
        "seconds": 1.5,
        "summary": {"n_overlap": 7, "n_disagreement": 3, "n_anchors": 8, "timings": {"step1": 0.1}},
        "step2": {"pass_rate": 0.43},
        "thresholds": {"threshold": 0.2, "mu": math.nan},
        "encoding": {"old_per_s": 100.0, "cache": {"hits": 2}},
        "top_anchors": [{"index": 1}],
    }
    s = mining_scalars(report)
    assert s["mining/n_anchors"] == 8 and s["mining/pass_rate"] == 0.43 and s["mining/timings/step1"] == 0.1
    assert s["mining/encoding/cache/hits"] == 2 and "mining/thresholds/mu" not in s  # not finite
    assert not any("top_anchors" in k for k in s)


# ----------------------------------------------------------------------------------------------------------
# A real run (integration)
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture
def toy_dataset(tmp_path):
    """3 toy_reach tasks x 3 expert demos, with the toy suite visible (and forgotten afterwards)."""
    from lerobot.envs.configs import EnvConfig

    from lerobot_anchors.data.generate import generate_dataset
    from lerobot_anchors.envs import common

    common.reload_suites()
    with visible_package("toy_suite", tmp_path):
        common.reload_suites()
        try:
            root = tmp_path / "toy_ds"
            suite = common.make_suite("toy_reach", tasks=TOY_TASKS)
            generate_dataset(suite, TOY_TASKS, episodes_per_task=3, repo_id="local/toy", root=root, progress=False)
            yield "local/toy", root
        finally:
            common.SUITES.pop("toy_reach", None)
            getattr(EnvConfig, "_choice_registry", {}).pop("toy_reach", None)
    common.reload_suites()


def _run_flags(dataset, out: Path) -> list[str]:
    from support import TINY_POLICY, TRACKING_OFF

    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *[f for f in TINY_POLICY if f not in TRACKING_OFF],
        "--env.type=toy_reach",
        f"--env.task={','.join(TOY_TASKS)}",
        f"--continual.tasks=[{','.join(DESCRIPTIONS)}]",
        "--continual.eval.n_episodes=1",
        "--continual.eval.batch_size=1",
        "--continual.sampler=anchor",
        "--continual.miner.disagreement_threshold=top_share",
        "--continual.buffer.budget=0.3",
        f"--continual.steps_per_task={STEPS}",
        "--batch_size=4",
        "--log_freq=1",
        "--job_name=tracking_test",
        f"--output_dir={out}",
    ]


def _expected(out: Path) -> tuple[list[dict], list[dict], list[list]]:
    """What the run wrote itself: eval.json and mining_report.json per task, and the final success matrix."""
    tasks = sorted((out / "continual" / "tasks").iterdir())
    evals = [json.loads((t / "eval.json").read_text()) for t in tasks]
    mining = [json.loads((t / "mining_report.json").read_text()) for t in tasks[1:]]
    matrix = json.loads((out / "continual" / "success_matrix.json").read_text())["matrix"]
    return evals, mining, matrix


def _check_logged(by_step: dict[int, dict], out: Path) -> None:
    """Every boundary's success, mining statistics and matrix are in the tracker's store at its step."""
    evals, mining, matrix = _expected(out)
    assert len(evals) == len(TOY_TASKS) and len(mining) == len(TOY_TASKS) - 1
    for n, ev in enumerate(evals):
        row = by_step[(n + 1) * STEPS]
        assert row["eval/after_task"] == n
        assert set(ev["success"]) == set(DESCRIPTIONS[: n + 1])  # every seen task
        for task, r in ev["success"].items():
            assert row[f"eval/success/{task}"] == pytest.approx(r["success"])
        table = row["eval/matrix/success"]
        columns, rows = matrix_table(matrix, DESCRIPTIONS, n)
        assert [[r.get(c) for c in columns] for r in table] == rows  # the matrix as it stood after task n
    for n, report in enumerate(mining, start=1):
        row = by_step[n * STEPS]
        assert row["train/task_index"] == n
        for key, value in mining_scalars(report).items():
            assert row[f"train/{key}"] == pytest.approx(value), key
        assert row["train/mining/n_anchors"] == report["summary"]["n_anchors"] > 0
    assert any(k.startswith("train/loss") for k in by_step[1])  # the training metrics share the run


@pytest.fixture
def trackio_store(tmp_path, monkeypatch):
    """Trackio's local store in ``tmp_path/trackio``: TRACKIO_DIR for a Trackio imported from now on, and
    the same folder in the module constants of one already imported (Trackio reads it at import)."""
    pytest.importorskip("trackio")
    import trackio.utils

    store = tmp_path / "trackio"
    monkeypatch.setenv("TRACKIO_DIR", str(store))
    monkeypatch.delenv("TRACKIO_SPACE_ID", raising=False)
    monkeypatch.delenv("TRACKIO_SERVER_URL", raising=False)
    old = Path(trackio.utils.TRACKIO_DIR)
    for name, mod in list(sys.modules.items()):
        if name == "trackio" or name.startswith("trackio."):
            for attr, value in list(vars(mod).items()):
                if isinstance(value, Path) and (value == old or old in value.parents):
                    monkeypatch.setattr(mod, attr, store / value.relative_to(old))
    return store


@pytest.mark.integration
def test_a_local_trackio_run_receives_every_boundary(toy_dataset, tmp_path, trackio_store):
    from lerobot_anchors.compat import tracking_flag_prefix

    if tracking_flag_prefix() != "trackio":
        pytest.skip("LeRobot 0.6.1 tracks with W&B (the next test)")
    from support import run_main
    from trackio.sqlite_storage import SQLiteStorage

    project = f"anchors_tracking_{tmp_path.name}"
    out = tmp_path / "run"
    res = run_main(
        "lerobot-continual-train",
        *_run_flags(toy_dataset, out),
        "--trackio.enable=true",
        "--trackio.push_to_hub=false",
        "--trackio.capture_console=false",
        f"--trackio.project={project}",
        "--trackio.run_name=boundaries",
    )
    assert res.returncode == 0, res.stderr[-4000:]
    assert (trackio_store / f"{project}.db").is_file()  # the temporary store, not ~/.cache
    logs = SQLiteStorage.get_logs(project, "boundaries")
    assert logs, "nothing in the Trackio store"
    by_step: dict[int, dict] = {}
    for row in logs:
        by_step.setdefault(int(row["step"]), {}).update(row)
    tables = {s: r["eval/matrix/success"] for s, r in by_step.items() if "eval/matrix/success" in r}
    for step, table in tables.items():  # Trackio stores a table as {"_type": "trackio.table", "_value": rows}
        assert table["_type"] == "trackio.table"
        by_step[step]["eval/matrix/success"] = table["_value"]
    _check_logged(by_step, out)


def _wandb_history(out: Path) -> dict[int, dict]:
    """``{step: {key: value}}`` of the history records in the offline W&B run file under ``out``."""
    from wandb.proto import wandb_internal_pb2
    from wandb.sdk.internal import datastore

    (run_file,) = sorted(out.glob("wandb/offline-run-*/run-*.wandb"))
    ds = datastore.DataStore()
    ds.open_for_scan(str(run_file))
    by_step: dict[int, dict] = {}
    while True:
        data = ds.scan_data()
        if data is None:
            break
        rec = wandb_internal_pb2.Record()
        rec.ParseFromString(data)
        if rec.WhichOneof("record_type") != "history":
            continue
        items: dict = {}
        for it in rec.history.item:  # a logged dict (a Table's reference) comes as nested keys
            path = [it.key] if it.key else list(it.nested_key)
            node = items
            for k in path[:-1]:
                node = node.setdefault(k, {})
            node[path[-1]] = json.loads(it.value_json)
        step = int(items.get("_step", rec.history.step.num))
        by_step.setdefault(step, {}).update(items)
    return by_step


@pytest.mark.integration
def test_an_offline_wandb_run_receives_every_boundary(toy_dataset, tmp_path, monkeypatch):
    from lerobot_anchors.compat import tracking_flag_prefix

    if tracking_flag_prefix() != "wandb":
        pytest.skip("LeRobot 0.7 tracks with Trackio (the test above)")
    pytest.importorskip("wandb")
    from support import cli_env, run_main

    out = tmp_path / "run"
    env = cli_env(WANDB_MODE="offline", WANDB_DIR=str(tmp_path), WANDB_SILENT="true")
    res = run_main(
        "lerobot-continual-train",
        *_run_flags(toy_dataset, out),
        "--wandb.enable=true",
        "--wandb.mode=offline",
        "--wandb.project=anchors_tracking",
        "--wandb.disable_artifact=true",
        env=env,
    )
    assert res.returncode == 0, res.stderr[-4000:]
    by_step = _wandb_history(out)
    for row in by_step.values():  # W&B stores a table as a reference to its JSON file in the run folder
        table = row.get("eval/matrix/success")
        if isinstance(table, dict) and table.get("_type") == "table-file":
            (path,) = sorted(out.glob(f"wandb/offline-run-*/files/{table['path']}"))
            data = json.loads(path.read_text())
            row["eval/matrix/success"] = [dict(zip(data["columns"], r)) for r in data["data"]]
    _check_logged(by_step, out)
