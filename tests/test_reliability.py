"""Nothing wrong goes through silently (trainer side): resume checks its config, a lost ``last`` link is
recovered (never fresh weights once a task is trained), NaN data and NaN losses stop with their place,
every boundary's budget is checked before training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import (
    CRASH_RC,
    HUB_TOKEN,
    SIGTERM_RC,
    fault_env,
    fault_schedule,
    has_traceback,
    outcome,
    run_train_forked,
)
from support import TINY_POLICY, make_lowdim_dataset, run_cli, run_main, tiny_base_flags

from lerobot_anchors.errors import ContinualConfigError, DataError, NonFiniteError, RunStateError
from lerobot_anchors.train.state import (
    CKPT_STATE_FILE,
    RunState,
    check_resume_config,
    config_differences,
    recover_last_checkpoint,
    relink_last,
)


def parse(args: list[str]):
    """The continual pipeline config as ``lerobot-continual-train`` parses these flags (no run)."""
    import draccus
    import lerobot.envs  # noqa: F401 - registers --env.type choices
    import lerobot.policies  # noqa: F401 - registers --policy.type choices

    from lerobot_anchors.plugin import register_envs
    from lerobot_anchors.train.pipeline_config import ContinualTrainPipelineConfig

    register_envs()
    return draccus.parse(ContinualTrainPipelineConfig, args=args)


def args_for(dataset, out: Path, *extra: str) -> list[str]:
    return [
        *tiny_base_flags(dataset),
        "--continual.sampler=random",
        "--continual.steps_per_task=4",
        f"--output_dir={out}",
        *extra,
    ]


# ---- resume compares the config -------------------------------------------------------------------


def test_config_differences_ignore_safe_fields_and_list_the_rest():
    saved = {
        "seed": 1,
        "log_freq": 10,
        "continual": {"sampler": "anchor", "steps_per_task": 20, "eval": {"batch_size": 4}},
    }
    new = {
        "seed": 1,
        "log_freq": 99,
        "continual": {"sampler": "random", "steps_per_task": 5, "eval": {"batch_size": 8}},
    }
    diffs = config_differences(saved, new)
    assert [d[0] for d in diffs] == ["continual.sampler", "continual.steps_per_task"]
    assert diffs[0][1:] == ("anchor", "random")


def test_a_field_added_by_a_newer_plugin_at_its_default_is_not_a_difference():
    """Upgrading the plugin between a kill and its resume: a new field left at its default changes nothing."""
    from lerobot_anchors.train.state import _continual_defaults

    defaults = _continual_defaults()
    saved = {"continual": {"sampler": "anchor", "miner": {"k": 10}}}
    at_default = {"continual": {"sampler": "anchor", "miner": {"k": 10, "independent_concentration": False}}}
    assert config_differences(saved, at_default, defaults=defaults) == []
    changed = {"continual": {"sampler": "anchor", "miner": {"k": 10, "independent_concentration": True}}}
    assert config_differences(saved, changed, defaults=defaults) == [
        ("continual.miner.independent_concentration", "<absent>", True)
    ]
    assert config_differences(saved, at_default) != []  # without defaults, any absent field differs


def _write_run(out: Path, cfg) -> None:
    from lerobot_anchors.utils import atomic_write_json

    (out / "continual").mkdir(parents=True)
    atomic_write_json(out / "continual" / "config.json", cfg.to_dict())
    RunState.fresh(["a", "b"]).save(out / "continual" / "state.json")


def test_resume_with_a_changed_result_field_is_refused_and_a_safe_one_allowed(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    _write_run(out, parse(args_for(tiny_dataset, out, "--continual.buffer.budget=0.1")))
    changed = parse(
        args_for(
            tiny_dataset,
            out,
            "--continual.buffer.budget=0.2",
            "--continual.steps_per_task=5",
            "--resume=true",
        )
    )
    with pytest.raises(ContinualConfigError) as err:
        check_resume_config(out, changed.to_dict())
    msg = str(err.value)
    assert "continual.buffer.budget: 0.1 -> 0.2" in msg and "continual.steps_per_task: 4 -> 5" in msg
    safe = parse(
        args_for(tiny_dataset, out, "--continual.buffer.budget=0.1", "--log_freq=3", "--resume=true")
    )
    check_resume_config(out, safe.to_dict())  # logging is safe to change


def test_resume_of_a_directory_without_a_run_is_an_error(tiny_dataset, tmp_path):
    from lerobot_anchors.train.entry import prepare_config

    cfg = parse(args_for(tiny_dataset, tmp_path / "nothing_here", "--resume=true"))
    with pytest.raises(ContinualConfigError, match="holds no continual run to resume"):
        prepare_config(cfg)


# ---- checkpoints/last ------------------------------------------------------------------------------


def _fake_checkpoint(out: Path, step: int, task: int, complete: bool = True) -> Path:
    ckpt = out / "checkpoints" / f"{step:06d}"
    (ckpt / "pretrained_model").mkdir(parents=True)
    (ckpt / "training_state").mkdir(parents=True)
    (ckpt / "pretrained_model" / "model.safetensors").write_bytes(b"x")
    if complete:
        state = {"task_index": task, "step_in_task": 4, "replay_counts": []}
        (ckpt / "training_state" / CKPT_STATE_FILE).write_text(json.dumps(state))
    return ckpt


def test_missing_or_broken_last_falls_back_to_the_newest_complete_checkpoint(tmp_path):
    out = tmp_path / "run"
    _fake_checkpoint(out, 4, 0)
    good = _fake_checkpoint(out, 8, 1)
    _fake_checkpoint(out, 10, 2, complete=False)  # killed mid-write
    assert recover_last_checkpoint(out) == good
    assert (out / "checkpoints" / "last").resolve() == good.resolve()
    relink_last(out / "checkpoints" / "000010")  # a `last` pointing at the incomplete one
    assert recover_last_checkpoint(out) == good


def test_a_trained_run_without_any_checkpoint_stops_instead_of_retraining(tmp_path):
    out = tmp_path / "run"
    (out / "continual").mkdir(parents=True)
    state = RunState.fresh(["a", "b"])
    state.trained[0] = True
    state.save(out / "continual" / "state.json")
    with pytest.raises(RunStateError, match="no complete checkpoint"):
        recover_last_checkpoint(out)


def test_corrupted_state_is_a_one_line_error_naming_the_file(tmp_path):
    path = tmp_path / "state.json"
    path.write_text('{"tasks": ["a"], "trained": [tr')
    with pytest.raises(RunStateError, match=str(path)):
        RunState.load(path)


def test_a_corrupt_buffer_manifest_met_on_resume_is_one_line_naming_the_file(tmp_path):
    from types import SimpleNamespace

    from lerobot_anchors.train.buffers import MANIFEST_FILE, load_manifest

    ctx = SimpleNamespace(task_dir=lambda n: tmp_path / f"{n:02d}")
    assert load_manifest(ctx, 1) is None  # not built yet: the boundary is mined
    (tmp_path / "01").mkdir()
    (tmp_path / "01" / MANIFEST_FILE).write_text('{"indices": [1, 2')
    with pytest.raises(RunStateError, match=MANIFEST_FILE) as err:
        load_manifest(ctx, 1)
    assert str(tmp_path / "01" / MANIFEST_FILE) in str(err.value) and "--resume=true" in str(err.value)


def test_a_plot_interrupted_mid_write_leaves_the_previous_png(tmp_path):
    from matplotlib.figure import Figure

    from lerobot_anchors.eval.plots import _save

    out = tmp_path / "plots" / "success_matrix.png"
    _save(Figure(), out)
    before = out.read_bytes()
    assert before.startswith(b"\x89PNG")

    class Interrupted(Figure):
        def savefig(self, fname, **kw):
            Path(fname).write_bytes(b"\x89PNG half")  # a kill mid-write
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _save(Interrupted(), out)
    assert out.read_bytes() == before and sorted(p.name for p in out.parent.iterdir()) == [out.name]


def test_sigint_and_sigterm_are_a_request_to_stop_at_a_safe_point_and_a_second_one_stops_now():
    """The first signal only asks (the step loop checkpoints, then exits 130 / 143); the second interrupts."""
    import os
    import signal

    from lerobot_anchors.train.state import SafeStop

    for sig in (signal.SIGINT, signal.SIGTERM):
        with SafeStop() as stop:
            assert not stop.requested()
            os.kill(os.getpid(), sig)
            assert stop.requested() and stop.signum == sig
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), sig)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored


# ---- finite data and finite training ---------------------------------------------------------------


def test_nan_in_a_feature_is_refused_with_its_episode_and_frame(tmp_path):
    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.data.finite import check_finite

    root = tmp_path / "nan"
    make_lowdim_dataset(root, repo_id="local/nan", episodes_per_task=1, length=10, nan_at=(2, 7))
    ds = LeRobotDataset("local/nan", root=root)
    with pytest.raises(DataError, match="'observation.state' holds NaN at episode 2, frame 7"):
        check_finite(ds, "local/nan")


def test_a_non_finite_loss_stops_the_step_with_its_place():
    from lerobot.utils.logging_utils import AverageMeter

    from lerobot_anchors.train.steps import check_finite_step

    class Tracker:
        loss = AverageMeter("loss")
        grad_norm = AverageMeter("grdn")

    t = Tracker()
    t.loss.update(0.5)
    t.grad_norm.update(1.0)
    check_finite_step(t, 1, 3, 7, [1, 2])
    t.loss.update(float("nan"))
    with pytest.raises(NonFiniteError, match="task 1, step 3 \\(batch 7\\)"):
        check_finite_step(t, 1, 3, 7, [1, 2])


@pytest.mark.integration
def test_a_diverging_run_stops_at_the_first_non_finite_step_without_checkpointing_it(tiny_dataset, tmp_path):
    """The real run in-process: a learning rate of 1e30 makes the loss overflow within a few steps; the run
    exits 1 naming task, step and batch, and every checkpoint on disk holds finite weights (``save_freq=1``)."""
    import re

    from safetensors.numpy import load_file

    out = tmp_path / "run"
    args = [a for a in args_for(tiny_dataset, out) if not a.startswith("--continual.steps_per_task")]
    res = run_main("lerobot-continual-train", *args, "--continual.steps_per_task=8", "--continual.save_freq=1",
                   "--policy.optimizer_lr=1e30", "--batch_size=4", "--log_freq=0")  # fmt: skip
    rc, err = res.returncode, res.stderr
    assert rc == 1 and "Traceback" not in err, err[-3000:]
    found = re.search(r"task 0, step (\d+) \(batch \d+\): loss .* is not finite", err)
    assert found, err[-3000:]
    bad = int(found.group(1))
    ckpts = sorted(p for p in (out / "checkpoints").iterdir() if p.name.isdigit())
    assert [int(p.name) for p in ckpts] == list(range(1, bad))
    for ckpt in ckpts:
        weights = load_file(str(ckpt / "pretrained_model" / "model.safetensors"))
        assert all(np.isfinite(w).all() for w in weights.values()), ckpt.name


# ---- flags without effect: the warnings (the errors are TRAIN_CASES of tests/test_bad_inputs_cli.py) ---


def _flag_config(sampler: str, miner_k: int | None = None, eval_enable: bool = True, **fields):
    """A ``ContinualConfig`` built directly (a draccus parse costs seconds here)."""
    import dataclasses

    from lerobot_anchors.config import BufferConfig, ContinualConfig, ContinualEvalConfig, MinerConfig

    miner = MinerConfig() if miner_k is None else dataclasses.replace(MinerConfig(), k=miner_k)
    buffer = BufferConfig(**{k[7:]: fields.pop(k) for k in list(fields) if k.startswith("buffer_")})
    evalc = ContinualEvalConfig(
        enable=eval_enable, **{k[5:]: fields.pop(k) for k in list(fields) if k.startswith("eval_")}
    )
    return ContinualConfig(sampler=sampler, miner=miner, buffer=buffer, eval=evalc, **fields)


def test_flags_a_sampler_never_reads_are_warned_about_by_name(caplog):
    from lerobot_anchors.train.preflight import check_flags_apply, flags_without_effect

    assert flags_without_effect(_flag_config("anchor", miner_k=3, buffer_budget=0.1)) == []
    assert flags_without_effect(_flag_config("random", miner_k=3)) == ["--continual.miner.k=3"]
    measured = _flag_config("random", miner_k=3)
    measured.miner.measure_concentration = True  # RandER's concentration is mined: the miner flags apply
    assert flags_without_effect(measured) == []
    cc = _flag_config("none", miner_k=3, buffer_budget=0.2, replay_share=0.3)
    assert flags_without_effect(cc) == [
        "--continual.buffer.budget=0.2",
        "--continual.replay_share=0.3",
        "--continual.miner.k=3",
    ]
    off = _flag_config("random", eval_enable=False, eval_n_episodes=50)
    assert flags_without_effect(off) == ["--continual.eval.n_episodes=50"]
    with caplog.at_level("WARNING"):
        check_flags_apply(cc)
    assert "--continual.replay_share=0.3 has no effect with --continual.sampler=none" in caplog.text


def test_the_per_task_success_line_keeps_tasks_with_a_long_common_prefix_apart():
    """Three carry tasks share their first 25+ characters; the log line printed them as one."""
    from lerobot_anchors.train.results import _task_label

    tasks = [
        "pick up the block and hold it high on the left",
        "pick up the block and hold it high on the right",
        "pick up the block and hold it low in the center",
    ]
    labels = {_task_label(t, tasks): 0.5 for t in tasks}
    assert len(labels) == 3 and all(label.startswith(f"{i}:") for i, label in enumerate(labels))


# ---- everything checked before training: the run-level cases (budget per boundary, flags without
# effect, held-out episodes, order_seed, mining memory, NaN data) run through the real CLI in
# tests/test_bad_inputs_cli.py::TRAIN_CASES, under the harness that fails a run whose first step begins.


# ---- fault injection: a kill at every point, resumed, equals the uninterrupted run ----------------------
#
# One uninterrupted run (shared per session) and one faulted run killed at each point in turn, every kill
# resumed by the next command. Every command is a forked child of the test process (reliability_helpers.
# run_train_forked): a real process the fault hooks os._exit or send a real SIGTERM, without the ~30 s
# interpreter start of a console script. The one e2e test below does the SIGTERM and the resume with the
# real console script. Tiny sizes: 2 fetch_goals tasks x 4 steps, 1 eval episode per task. The tiny policy
# succeeds 0 of 1 episode here, so the success matrices compare zeros; benchmarks/fault_matrix.py runs the
# same schedule (tests/reliability_helpers.py) long enough to succeed (docs/results/reliability_faults.md).

FAULT_TASKS = ["push the block to the left", "push the block to the right"]
FAULT_SHORT = "push_left,push_right,push_far"  # the dataset's whole vocabulary: the one-hot width


def fault_args(dataset, out: Path, *extra: str) -> list[str]:
    repo_id, root = dataset
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_POLICY,
        "--env.type=fetch_goals",
        f"--env.task={FAULT_SHORT}",
        "--continual.sampler=anchor",
        f"--continual.tasks=[{','.join(FAULT_TASKS)}]",
        "--continual.steps_per_task=4",
        "--continual.save_freq=2",
        "--continual.eval.n_episodes=1",
        "--continual.eval.batch_size=1",
        "--continual.buffer.budget=0.3",
        "--continual.miner.k=3",
        "--batch_size=8",
        "--log_freq=0",
        "--seed=7",
        f"--output_dir={out}",
        *extra,
    ]


@pytest.mark.integration
def test_a_forked_child_renders_after_the_test_process_rendered():
    """The forked runs below render (LeRobot 0.7's env wrapper renders at every reset), often in a test
    process that rendered before (camera datasets, env rollouts). With Mesa's llvmpipe worker threads the
    child then hangs at its first render, so ``support.TEST_ENV`` turns them off (``LP_NUM_THREADS=0``)."""
    import os
    import signal

    from lerobot_anchors.envs.fetch_sim import FetchGoalsTaskEnv

    def render() -> bytes:
        env = FetchGoalsTaskEnv("push_left", ["push_left"], obs_type="pixels_agent_pos", image_size=32)
        obs, _ = env.reset(seed=0)
        env.close()
        return obs["pixels"].tobytes()

    assert os.environ.get("LP_NUM_THREADS") == "0"
    here = render()
    pid = os.fork()
    if pid == 0:  # the child: a hang ends it by SIGALRM
        signal.alarm(120)
        os._exit(0 if render() == here else 3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, f"child status {status} (14: hung)"


@pytest.fixture(scope="module")
def uninterrupted(fetch_dataset, session_cache) -> dict:
    """The reference: the same run, never interrupted, no push (pushing is resume-safe: no effect on results).

    Built once per session (a forked child) and only read: ``outcome`` of its folder."""

    def build(folder: Path) -> dict:
        res = run_train_forked(fault_args(fetch_dataset, folder / "run"), fault_env(folder))
        assert res.returncode == 0, res.stderr[-4000:]
        assert not has_traceback(res.stderr), res.stderr[-4000:]
        return outcome(folder / "run")

    _, result = session_cache.get(("fault_uninterrupted", fault_args(fetch_dataset, Path("<out>"))), build)
    return result


def _assert_same_outcome(got: dict, want: dict) -> None:
    """A faulted-and-resumed run ended exactly as the uninterrupted one."""
    assert got["metrics_complete"] is True
    assert got["success"] == want["success"]
    np.testing.assert_allclose(got["loss"], want["loss"], rtol=1e-5)
    assert len(got["manifests"]) == len(want["manifests"]) == 2
    assert len(got["manifests"][1]) > 0 and "anchor" in set(got["manifests"][1].reasons.tolist())
    for a, b in zip(want["manifests"], got["manifests"]):
        assert a.equals(b)
    assert got["weights"] == want["weights"]
    common = set(got["checkpoints"]) & set(want["checkpoints"])
    assert common == {"000002", "000004", "000006", "000008"}
    assert {c: got["checkpoints"][c] for c in common} == {c: want["checkpoints"][c] for c in common}


def _check(res, rc: int) -> None:
    assert res.returncode == rc, f"exit {res.returncode}, expected {rc}:\n{res.stderr[-4000:]}"
    assert not has_traceback(res.stderr), res.stderr[-4000:]


@pytest.mark.e2e
def test_sigterm_to_the_console_script_then_resume_equals_the_uninterrupted_run(
    fetch_dataset, uninterrupted, tmp_path
):
    """The installed ``lerobot-continual-train`` as a process: a real SIGTERM after step 1 of task 1 stops
    it at a safe point (exit 143, a step-exact checkpoint); the console script resumed ends as the
    uninterrupted run (a forked child of the test process: the same result either way)."""
    out = tmp_path / "run"
    args = fault_args(fetch_dataset, out)
    env = fault_env(tmp_path, signal="step:5")
    res = run_cli("lerobot-continual-train", *args, env=env, timeout=900)
    _check(res, SIGTERM_RC)
    assert "stopped at a safe point (task 1" in res.stderr
    assert (out / "checkpoints" / "000005").is_dir()
    assert json.loads((out / "continual" / "state.json").read_text())["trained"] == [True, False]
    res = run_cli("lerobot-continual-train", *args, "--resume=true", env=fault_env(tmp_path), timeout=900)
    _check(res, 0)
    _assert_same_outcome(outcome(out), uninterrupted)


@pytest.mark.integration
def test_kill_at_every_point_then_resume_equals_the_uninterrupted_run(fetch_dataset, uninterrupted, tmp_path):
    """Killed (SIGKILL-like ``os._exit``) before the first checkpoint, mid-task between ``save_freq``
    checkpoints, after mining a boundary, between a buffer's export and its upload, with the hub down,
    by a real SIGTERM mid-task and during an evaluation; each command (a forked child pointed at the
    loopback hub) resumes the previous one."""
    import shutil

    from hub_support import FakeHub, machine_markers

    from lerobot_anchors.train.buffers import PUSHED_FILE

    out = tmp_path / "run"
    args = fault_args(
        fetch_dataset,
        out,
        "--continual.buffer.push_to_hub=true",
        "--continual.buffer.push_repo_prefix=me/faults",
    )
    resume = [*args, "--resume=true"]
    task1 = out / "continual" / "tasks" / "01_push_the_block_to_the_right"
    ckpts = out / "checkpoints"
    # The schedule benchmarks/fault_matrix.py runs at length: step:1, step:3, mining:1, push:1, hub down,
    # SIGTERM at step:5, eval:1, the end.
    faults = fault_schedule(steps_per_task=4, save_freq=2)
    assert [f.crash or f.signal for f in faults[:3]] + [faults[5].signal] == [
        "step:1",
        "step:3",
        "mining:1",
        "step:5",
    ]
    assert [f.rc for f in faults] == [CRASH_RC] * 4 + [1, SIGTERM_RC, CRASH_RC, 0]

    with FakeHub() as hub:
        # 1. Before the first checkpoint (save_freq 2, killed after step 1): nothing to resume weights from.
        _check(run_train_forked(args, fault_env(tmp_path, hub, crash="step:1")), CRASH_RC)
        assert not ckpts.exists() or not any(p.name.isdigit() for p in ckpts.iterdir())
        # 2. Mid-task: after step 3 of task 0, one step past the save_freq checkpoint 000002.
        _check(run_train_forked(resume, fault_env(tmp_path, hub, crash="step:3")), CRASH_RC)
        assert sorted(p.name for p in ckpts.iterdir() if p.name.isdigit()) == ["000002"]
        # 3. Mining boundary 1: mined and built, manifest not yet written.
        _check(run_train_forked(resume, fault_env(tmp_path, hub, crash="mining:1")), CRASH_RC)
        state = json.loads((out / "continual" / "state.json").read_text())
        assert state["trained"] == [True, False] and state["evaluated"] == [True, False]
        assert not (task1 / "buffer_manifest.json").exists()
        # 4. The buffer push: manifest saved and buffer exported, killed before the upload.
        _check(run_train_forked(resume, fault_env(tmp_path, hub, crash="push:1")), CRASH_RC)
        assert (task1 / "buffer_manifest.json").exists() and (
            task1 / "buffer_dataset" / "meta" / "info.json"
        ).exists()
        assert not (task1 / PUSHED_FILE).exists() and not hub.files
        # 5. The hub is down: the resumed run retries the push, fails cleanly (exit 1) and says how to go on.
        hub.fail["commit"] = 500
        res = run_train_forked(resume, fault_env(tmp_path, hub))
        _check(res, 1)
        assert "me/faults_task01" in res.stderr and "--resume=true" in res.stderr and "HTTP 500" in res.stderr
        assert HUB_TOKEN not in res.stderr + res.stdout
        assert not (task1 / PUSHED_FILE).exists() and not hub.files
        hub.fail.clear()
        # 6. The hub is back: the push is retried and lands; then a real SIGTERM after step 1 of task 1 stops
        #    at a safe point (a step-exact checkpoint 000005, exit 143).
        res = run_train_forked(resume, fault_env(tmp_path, hub, signal="step:5"))
        _check(res, 143)
        assert "stopped at a safe point (task 1" in res.stderr
        assert (task1 / PUSHED_FILE).exists() and (ckpts / "000005").is_dir()
        assert {"meta/info.json", "meta/anchors_provenance.json", "README.md"} <= set(hub.files)
        commits = len(hub.commits)
        # What the hub received from the training run names no local path, user name or token.
        markers = machine_markers(tmp_path, fetch_dataset[1], out)
        for rel, data in hub.files.items():
            text = data.decode("latin-1")
            assert HUB_TOKEN not in text, rel
            assert not [m for m in markers if m in text], f"{rel} names a local path"
        # `last` lost and a newer checkpoint killed mid-write (no continual_state.json): the resume falls
        # back to 000005, never to fresh weights (000007 is a step this run never checkpoints).
        shutil.copytree(ckpts / "000005", ckpts / "000007", symlinks=True)
        (ckpts / "000007" / "training_state" / CKPT_STATE_FILE).unlink()
        (ckpts / "last").unlink()
        # 7. During task 1's evaluation: rollouts done, results not yet written.
        _check(run_train_forked(resume, fault_env(tmp_path, hub, crash="eval:1")), CRASH_RC)
        assert json.loads((out / "continual" / "state.json").read_text())["evaluated"] == [True, False]
        # 8. Resumed to the end; the pushed buffer is not pushed again.
        res = run_train_forked(resume, fault_env(tmp_path, hub))
        _check(res, 0)
        assert len(hub.commits) == commits

    _assert_same_outcome(outcome(out), uninterrupted)
