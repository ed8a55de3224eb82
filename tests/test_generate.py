"""Dataset generation -> LeRobotDataset -> one DiffusionPolicy step -> LeRobot's eval_policy_all (all real).

Tiers: unit, except the training + rollout and the SIGKILL-mid-generation test (a forked child of this
process killed by a real SIGKILL, ``support.run_forked``): integration. The two-task dataset is generated
once per session (``support.generated_dataset``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from support import generated_dataset, run_forked

from lerobot_anchors.cli.generate import main as generate_main
from lerobot_anchors.data.generate import (
    REPORT_NAME,
    GenerationError,
    episode_seed,
    generate_dataset,
    load_report,
)
from lerobot_anchors.envs.fetch_goals import FetchGoalsEnv, FetchGoalsSuite

TASKS = ["push_left", "push_right"]
REPO = "local/fetch_goals_test"
HOLD = 4


@pytest.fixture(scope="module")
def generated(session_cache) -> tuple[Path, object]:
    """push_left + push_right, 3 expert demos each (read only: shared by the session)."""
    torch.set_num_threads(1)
    return generated_dataset(
        session_cache, "fetch_goals", TASKS, episodes_per_task=3, repo_id=REPO, seed=0, hold_steps=HOLD
    )


def test_report_and_dataset_load(generated):
    from lerobot.datasets import LeRobotDataset

    root, report = generated
    assert report.complete and report.total_episodes == 6
    for t in report.tasks:
        assert t.successes == 3 and t.attempts >= 3 and len(t.seeds) == 3
        assert t.frames == sum(min(s + HOLD, 50) for s in t.steps_to_success)
    on_disk = load_report(root)
    assert on_disk["vocabulary"] == TASKS and on_disk["suite_options"]["conditioning"] == "onehot"
    assert on_disk["root"] == root.name  # the report is uploaded with the dataset: no local path in it
    assert str(root.parent) not in (root / "meta" / REPORT_NAME).read_text()
    assert (root / "meta" / REPORT_NAME).exists()

    ds = LeRobotDataset(REPO, root=root, video_backend="pyav")  # the extra meta file does not bother it
    assert ds.num_episodes == 6 and ds.num_frames == report.total_frames
    assert ds.fps == 25
    assert set(ds.meta.tasks.index) == {"push the block to the left", "push the block to the right"}
    suite_feats = FetchGoalsSuite(tasks=TASKS).features()
    for key, ft in suite_feats.items():
        assert tuple(ds.meta.features[key]["shape"]) == tuple(ft["shape"])
        assert ds.meta.features[key]["names"] == ft["names"]
    item = ds[0]
    assert item["observation.environment_state"].shape == (17,)
    assert item["task"] == "push the block to the left"
    # the last frame of every episode is a success (the expert held the block at the goal)
    ends = np.asarray(ds.meta.episodes["dataset_to_index"]) - 1
    assert all(bool(ds[int(i)]["next.success"]) for i in ends)


def test_seeds_are_per_task_and_reproducible(generated, tmp_path):
    from lerobot.datasets import LeRobotDataset

    assert episode_seed(0, "push_left", 0) == episode_seed(0, "push_left", 0)
    assert len({episode_seed(0, t, a) for t in TASKS for a in range(20)}) == 40
    root, report = generated
    # push_right alone (same vocabulary) gives the same demos as inside the two-task dataset
    solo = generate_dataset(
        FetchGoalsSuite(tasks=TASKS), ["push_right"], episodes_per_task=1, repo_id="local/solo",
        root=tmp_path / "solo", seed=0, hold_steps=HOLD, progress=False,
    )  # fmt: skip
    assert solo.tasks[0].seeds[0] == report.tasks[1].seeds[0]
    a = LeRobotDataset("local/solo", root=tmp_path / "solo", video_backend="pyav")
    b = LeRobotDataset(REPO, root=root, video_backend="pyav")
    start = int(b.meta.episodes["dataset_from_index"][3])
    for k in range(a.num_frames):
        for key in ("observation.state", "observation.environment_state", "action"):
            torch.testing.assert_close(a[k][key], b[start + k][key])


def test_bad_arguments(tmp_path):
    suite = FetchGoalsSuite(tasks=TASKS)
    with pytest.raises(GenerationError, match="allowed: push_left, push_right"):
        generate_dataset(suite, ["lift_center"], episodes_per_task=1, repo_id=REPO, root=tmp_path / "x")
    with pytest.raises(GenerationError, match="already exists"):
        generate_dataset(suite, TASKS, episodes_per_task=1, repo_id=REPO, root=tmp_path)
    with pytest.raises(GenerationError, match="episodes_per_task"):
        generate_dataset(suite, TASKS, episodes_per_task=0, repo_id=REPO, root=tmp_path / "y")
    with pytest.raises(GenerationError, match="obs_type='pixels_agent_pos'"):  # state-only: no camera
        generate_dataset(suite, TASKS, episodes_per_task=1, repo_id=REPO, root=tmp_path / "z", video=True)
    assert not (tmp_path / "z").exists()


def test_cli(tmp_path, capsys):
    assert generate_main(["--suite=fetch_goal"]) == 2
    assert "allowed: fetch_goals" in capsys.readouterr().err
    assert generate_main(["--tasks=[push_left,push_up]", f"--root={tmp_path / 'a'}"]) == 2
    assert "allowed: push_left,push_right" in capsys.readouterr().err
    assert generate_main(["--tasks=[push_left]", "--vocabulary=[push_right]"]) == 2
    assert "not in --vocabulary" in capsys.readouterr().err
    assert generate_main(["--video=true", f"--root={tmp_path / 'v'}"]) == 2  # no camera to encode
    assert '"obs_type": "pixels_agent_pos"' in capsys.readouterr().err
    assert not (tmp_path / "a").exists()  # nothing was written before validation passed
    code = generate_main(
        ["--suite=fetch_goals", "--tasks=[lift_center]", "--vocabulary=[push_left,lift_center]",
         "--episodes_per_task=1", "--repo_id=local/cli", f"--root={tmp_path / 'cli'}", "--progress=false"]
    )  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "lift_center" in out and "--env.task=push_left,lift_center" in out
    report = json.loads((tmp_path / "cli" / "meta" / REPORT_NAME).read_text())
    assert report["tasks"][0]["successes"] == 1 and report["vocabulary"] == ["push_left", "lift_center"]


@pytest.mark.integration
def test_train_one_step_and_eval_in_lerobot(generated):
    """A tiny DiffusionPolicy trained one step on the generated data rolls out through eval_policy_all."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.scripts.lerobot_eval import eval_policy_all

    torch.manual_seed(0)
    root, _ = generated
    meta_ds = LeRobotDataset(REPO, root=root, video_backend="pyav")
    cfg = DiffusionConfig(
        n_obs_steps=2, horizon=8, n_action_steps=4, down_dims=(16, 32), diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM", num_train_timesteps=10, num_inference_steps=2, device="cpu",
    )  # fmt: skip
    ds = LeRobotDataset(
        REPO, root=root, video_backend="pyav", delta_timestamps=resolve_delta_timestamps(cfg, meta_ds.meta)
    )
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True))))
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    loss, _ = policy.forward(batch)
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)

    env_cfg = FetchGoalsEnv(task=",".join(TASKS))
    envs = make_env(env_cfg, n_envs=2)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, cfg)
    seen_tasks: list[str] = []

    class RecordingPre:
        """Instrumentation only: the real pipeline does the work (and LeRobot 0.7 calls its ``reset()``)."""

        def __call__(self, obs):
            seen_tasks.extend(obs["task"])
            return pre(obs)

        def __getattr__(self, name):
            return getattr(pre, name)

    recording_pre = RecordingPre()

    info = eval_policy_all(  # by keyword: LeRobot 0.7 changed the positional order
        envs=envs,
        policy=policy,
        env_preprocessor=env_pre,
        env_postprocessor=env_post,
        preprocessor=recording_pre,
        postprocessor=post,
        n_episodes=2,
        start_seed=100_000,
    )
    from lerobot_anchors import compat

    # 0.6 groups the tasks under the suite; 0.7's make_env builds one suite per task
    expected = (
        [(t, 0) for t in TASKS] if compat.make_env_uses_sim_settings() else [("fetch_goals", i) for i in range(len(TASKS))]
    )
    assert [(t["task_group"], t["task_id"]) for t in info["per_task"]] == expected
    for t in info["per_task"]:
        assert len(t["metrics"]["successes"]) == 2
    assert info["overall"]["n_episodes"] == 4
    assert set(seen_tasks) == set(meta_ds.meta.tasks.index)  # the rollout read the dataset's task strings


# ---- atomic output: interrupted generation leaves nothing; kill + rerun = uninterrupted ----------------

GEN_ARGS = [
    "--suite=fetch_goals",
    "--tasks=[push_left,push_right]",
    "--episodes_per_task=3",
    f"--hold_steps={HOLD}",
    "--seed=0",
    f"--repo_id={REPO}",
    "--progress=false",
]


def _dataset_digest(root: Path) -> dict[str, str]:
    """sha256 of every file of a generated dataset except the timing-dependent report."""
    import hashlib

    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != REPORT_NAME
    }


def _report_without_timing(root: Path) -> dict:
    report = load_report(root)
    report.pop("wall_s")
    report.pop("root")
    return report


def test_sigterm_mid_generation_leaves_nothing(tmp_path, monkeypatch):
    import os
    import signal

    from lerobot.datasets import LeRobotDataset

    from lerobot_anchors.data.export.atomic import Terminated

    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        pytest.skip("another SIGTERM handler is installed in this test process")
    original = LeRobotDataset.save_episode

    def save_then_sigterm(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(LeRobotDataset, "save_episode", save_then_sigterm)
    with pytest.raises(Terminated):
        generate_dataset(
            FetchGoalsSuite(tasks=TASKS), TASKS, episodes_per_task=2, repo_id=REPO, root=tmp_path / "ds",
            seed=0, hold_steps=HOLD, progress=False,
        )  # fmt: skip
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


@pytest.mark.integration
def test_killed_generation_rerun_equals_uninterrupted(generated, tmp_path):
    """SIGKILL the CLI mid-generation (no cleanup possible), rerun the same command: the same dataset.

    The CLI runs in a forked child (``run_forked``: a real process, none of this one's cleanup) that sends
    itself SIGKILL once an episode's data is on disk in its partial folder."""
    import os
    import signal

    root = tmp_path / "fetch_goals"
    partial_data = ".fetch_goals.partial-*/data/*/*.parquet"

    def sigkill_once_data_is_written() -> None:  # runs in the child only
        from lerobot.datasets import LeRobotDataset

        original = LeRobotDataset.save_episode

        def save_then_maybe_die(self, *args, **kwargs):
            out = original(self, *args, **kwargs)
            if list(tmp_path.glob(partial_data)):
                os.kill(os.getpid(), signal.SIGKILL)
            return out

        LeRobotDataset.save_episode = save_then_maybe_die

    res = run_forked(
        "lerobot-anchors-generate", *GEN_ARGS, f"--root={root}", timeout=600, before=sigkill_once_data_is_written
    )
    assert res.returncode == -signal.SIGKILL, f"generation was not killed mid-run: {res.stderr[-2000:]}"
    assert list(tmp_path.glob(partial_data)), "the kill came before any episode was written"
    assert not root.exists(), "a killed generator must not leave a dataset at --root"
    assert len(list(tmp_path.glob(".fetch_goals.partial-*"))) == 1  # what SIGKILL leaves behind

    assert generate_main([*GEN_ARGS, f"--root={root}"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fetch_goals"]  # the stale partial is gone
    uninterrupted, _ = generated
    assert _dataset_digest(root) == _dataset_digest(uninterrupted)
    assert _report_without_timing(root) == _report_without_timing(uninterrupted)
