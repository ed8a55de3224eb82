"""A user's own data, end to end: no simulator, camera observations, the own-loop API against the CLI.

* ``test_own_data_workflow_on_a_camera_dataset_without_env`` is the worked example of
  ``docs/your-own-data.md`` at tiny sizes: a generated camera dataset (what ``lerobot-record`` writes, minus
  the robot), its tasks listed, a two-task ``anchor`` run with no ``--env.*`` at all and evaluation off,
  the held-out loss matrix and metrics, per-task checkpoints, and the buffer exported for sharing.
* ``test_own_loop_example_matches_the_cli`` runs ``examples/own_loop.py`` (a plain torch loop over
  :mod:`lerobot_anchors.api`) from the CLI's task-0 checkpoint and checks that it builds the CLI's buffer
  manifest and replays the CLI's frames, over LeRobot's own dataset items; its camera version does the
  same on the video dataset of the worked example (the API's video cache, stats and image transforms).

Integration tier, in-process: the CLI runs are ``run_main`` calls trained once per session
(``support.continual_run``); the low-dim CLI run is the tiny AnchorER run that tests/test_forecast.py and
tests/test_concentration.py read (``support.anchor_tiny_run``). The API's refusals are unit tests.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from support import (
    TINY_POLICY,
    TINY_TASKS,
    anchor_tiny_run,
    anchor_tiny_run_flags,
    continual_run,
    generated_by_cli,
)

from lerobot_anchors.samplers import BufferManifest

REPO = Path(__file__).resolve().parents[1]

# The generator's camera mode: the camera as MP4 video through LeRobot's writer (what lerobot-record writes).
CAMERA_SUITE_OPTIONS = {"obs_type": "pixels_agent_pos", "image_size": 64}
CAMERA_TASKS = ["push_left", "push_right"]
CAMERA_REPO = "local/my_robot"

# A diffusion policy with a camera, small enough for a CPU test: ResNet18 without pretrained weights
# (offline), group norm, 56 px crops of the 64 px camera (the layer4 map stays 2x2), 8 keypoints.
TINY_CAMERA_POLICY = [
    *TINY_POLICY,
    "--policy.crop_shape=[56,56]",
    "--policy.pretrained_backbone_weights=null",
    "--policy.use_group_norm=true",
    "--policy.spatial_softmax_num_keypoints=8",
]
CAMERA_RUN = {"seed": 3, "budget": 0.3, "k": 3, "steps_per_task": 2, "batch_size": 4}


def _read(path: Path):
    return json.loads(path.read_text())


@pytest.fixture
def camera_run(session_cache):
    """The docs' worked example at tiny sizes: a generated camera (video) dataset and a two-task ``anchor``
    run on it through ``lerobot-train`` with no ``--env.*`` and evaluation off, both built once per
    session (read only). Returns (dataset root, tasks, run dir, CLI result)."""
    from lerobot.datasets import LeRobotDatasetMetadata

    data, gen = generated_by_cli(
        session_cache,
        "--suite=fetch_goals", f"--tasks=[{','.join(CAMERA_TASKS)}]", "--episodes_per_task=3",
        f"--repo_id={CAMERA_REPO}", f"--suite_options={json.dumps(CAMERA_SUITE_OPTIONS)}",
        "--video=true", "--hold_steps=2", "--progress=false",
    )  # fmt: skip
    assert gen.returncode == 0, gen.stderr[-3000:]
    tasks = list(LeRobotDatasetMetadata(CAMERA_REPO, root=data).tasks.index)
    out, res = continual_run(
        session_cache,
        [
            f"--dataset.repo_id={CAMERA_REPO}", f"--dataset.root={data}", "--dataset.use_imagenet_stats=false",
            *TINY_CAMERA_POLICY,
            "--continual.sampler=anchor",
            f"--continual.tasks=[{','.join(tasks)}]",
            "--continual.eval.enable=false",
            "--continual.heldout_episodes=1",
            f"--continual.buffer.budget={CAMERA_RUN['budget']}",
            f"--continual.miner.k={CAMERA_RUN['k']}",
            f"--continual.steps_per_task={CAMERA_RUN['steps_per_task']}",
            f"--batch_size={CAMERA_RUN['batch_size']}", "--log_freq=0", f"--seed={CAMERA_RUN['seed']}",
        ],
        script="lerobot-train",
    )  # fmt: skip
    return data, tasks, out, res


@pytest.mark.integration
def test_own_data_workflow_on_a_camera_dataset_without_env(camera_run, tmp_path, capsys):
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_anchors.cli.buffer import main as buffer_main
    from lerobot_anchors.cli.tasks import main as tasks_main

    data, tasks, out, res = camera_run
    assert LeRobotDatasetMetadata(CAMERA_REPO, root=data).video_keys == ["observation.image"]  # real video

    # 1. list the tasks (docs: "Which tasks are in my dataset?")
    assert tasks_main([f"--dataset.repo_id={CAMERA_REPO}", f"--dataset.root={data}", "--json=true"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert listing["datasets"][0]["cameras"] == ["observation.image"]
    assert [t["task"] for t in listing["tasks"]] == tasks
    assert len(tasks) == 2 and all(t["episodes"] == 3 and t["train_episodes"] == 2 for t in listing["tasks"])

    # 2. a continual run without a simulator: no --env.*, evaluation off, forgetting from held-out losses
    assert res.returncode == 0, res.stderr[-4000:]
    cdir = out / "continual"
    assert _read(cdir / "config.json").get("env") is None  # no simulator anywhere
    assert (cdir / "video_cache").exists() is False  # the default cache lives in memory
    loss = _read(cdir / "loss_matrix.json")
    assert loss["tasks"] == tasks
    m = np.array([[np.nan if v is None else v for v in row] for row in loss["matrix"]], dtype=float)
    assert np.isfinite(m[0, 0]) and np.isfinite(m[:, 1]).all() and np.isnan(m[1, 0])  # task i after task j
    metrics = _read(cdir / "metrics.json")
    assert metrics["complete"] is True and metrics["tasks_evaluated"] == 2
    assert "fwt" not in metrics  # no success matrix without a simulator
    hl = metrics["heldout_loss"]  # the NBT-style summary of the loss matrix
    assert hl["loss_nbt_per_task"][0] == pytest.approx(m[0, 1] - m[0, 0])
    assert hl["loss_nbt"] == pytest.approx(m[0, 1] - m[0, 0])
    assert (cdir / "plots" / "loss_matrix.png").stat().st_size > 0
    success = _read(cdir / "success_matrix.json")["matrix"]
    assert all(v is None for row in success for v in row)
    manifest = BufferManifest.load(next((cdir / "tasks").glob("01_*")) / "buffer_manifest.json")
    assert len(manifest) > 0 and "anchor" in set(manifest.reasons.tolist())
    assert (next((cdir / "tasks").glob("01_*")) / "mining_report.json").is_file()

    # 3. per-task checkpoints with stable names: what `lerobot-eval --policy.path=` takes on the robot
    named = sorted(p.name for p in (out / "checkpoints").glob("task_*"))
    assert named == ["task_00_push_the_block_to_the_left", "task_01_push_the_block_to_the_right"]
    for name in named:
        assert (out / "checkpoints" / name / "pretrained_model" / "model.safetensors").is_file()
        assert (out / "checkpoints" / name / "pretrained_model" / "policy_preprocessor.json").is_file()

    # 4. share the task-1 buffer as a LeRobot dataset (camera frames included)
    export = tmp_path / "shared_buffer"
    assert buffer_main([
        "--action=export", f"--run_dir={out}", "--task=1", "--repo_id=local/my_robot_buffer", f"--root={export}",
    ]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["selected_frames"] == len(manifest)
    assert "observation.image" in LeRobotDatasetMetadata("local/my_robot_buffer", root=export).camera_keys


def _import_example():
    spec = importlib.util.spec_from_file_location("own_loop", REPO / "examples" / "own_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.integration
def test_own_loop_example_matches_the_cli(tiny_dataset, session_cache, tmp_path):
    repo_id, data = tiny_dataset
    tasks = TINY_TASKS[:2]
    flags = anchor_tiny_run_flags(tiny_dataset)  # the CLI run the example is compared with
    for flag in ("--continual.buffer.budget=0.3", "--continual.miner.k=3", "--seed=7", "--batch_size=8",
                 "--continual.steps_per_task=4", f"--continual.tasks=[{','.join(tasks)}]"):
        assert flag in flags  # the example below runs with the same settings
    shared = ["--budget=0.3", "--seed=7", "--batch_size=8", "--steps_per_task=4"]
    cli = anchor_tiny_run(session_cache, tiny_dataset)
    task0 = next((cli / "checkpoints").glob("task_00_*")) / "pretrained_model"

    own = tmp_path / "own"
    example = _import_example()
    assert example.main([
        f"--dataset={repo_id}@{data}", f"--tasks={'|'.join(tasks)}", f"--policy_path={task0}",
        "--first_task=1", "--sampler=anchor", "--miner_k=3", f"--output_dir={own}", *shared,
    ]) == 0

    cli_dir = next((cli / "continual" / "tasks").glob("01_*"))
    own_dir = own / "continual" / "tasks" / cli_dir.name
    ours, theirs = BufferManifest.load(own_dir / "buffer_manifest.json"), BufferManifest.load(cli_dir / "buffer_manifest.json")
    assert len(theirs) > 0 and "anchor" in set(theirs.reasons.tolist())
    assert ours.equals(theirs)  # same frames, reasons, anchor scores, from pi^0 and the same seed
    record = _read(own_dir / "own_loop.json")
    counts = _read(cli_dir / "replay_counts.json")  # what the CLI's 4 batches replayed
    assert record["replay_counts"] == {"indices": counts["indices"], "counts": counts["counts"]}
    assert sum(counts["counts"]) == 4 * 4  # 4 batches x round(0.5 * 8)
    assert all(np.isfinite(record["losses"])) and set(record["heldout_losses"]) == set(tasks)
    assert any((own / "checkpoints").glob("task_01_*/pretrained_model/model.safetensors"))

    # the API's batches are LeRobot's own items, current-task frames first, then the buffer's
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from torch.utils.data import default_collate

    from lerobot_anchors.api import ContinualReplay

    with ContinualReplay(
        str(task0), [f"{repo_id}@{data}"], tasks=tasks, sampler="anchor", budget=0.3, seed=7, miner={"k": 3},
    ) as replay:  # (the CLI's manifest passed in: the example above already checked the mining)
        batch = next(iter(replay.dataloader(1, batch_size=8, num_batches=3, manifest=theirs)))
        assert batch["index"].tolist() == record["first_batches"][0]
        first = batch["index"].tolist()
        assert set(first[:4]) <= set(replay.frames(1).train.tolist()) and set(first[4:]) <= set(theirs.indices.tolist())
        ds = LeRobotDataset(repo_id, root=data, delta_timestamps=resolve_delta_timestamps(
            replay.policy.config, replay.data.datasets[0].meta))
        want = default_collate([ds[i] for i in first])
        for key, value in want.items():
            if isinstance(value, torch.Tensor):
                torch.testing.assert_close(batch[key], value, rtol=0, atol=0, msg=key)
        assert batch["task"] == want["task"]


@pytest.mark.integration
def test_own_loop_example_matches_the_cli_on_a_camera_video_dataset(camera_run, tmp_path):
    """The same equivalence on the camera run: the API reads its data as the CLI does
    (``build_training_data``: video decoded once into the in-memory cache), so the example mines the CLI's
    boundary-1 buffer from the task-0 checkpoint (ResNet latents) and replays the CLI's frames; its batches
    are LeRobot's own video items, pixel for pixel. Also: the CLI's ImageNet camera stats for a new
    policy, and ``image_transforms`` on training batches only."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.transforms import ImageTransformsConfig
    from lerobot.utils.constants import IMAGENET_STATS
    from torch.utils.data import default_collate

    from lerobot_anchors.api import ContinualReplay
    from lerobot_anchors.data.loading import apply_image_transforms
    from lerobot_anchors.data.windows import ConcatWindowDataset

    data, tasks, cli, res = camera_run
    assert res.returncode == 0, res.stderr[-4000:]
    task0 = next((cli / "checkpoints").glob("task_00_*")) / "pretrained_model"
    own = tmp_path / "own"
    r = CAMERA_RUN
    assert _import_example().main([
        f"--dataset={CAMERA_REPO}@{data}", f"--tasks={'|'.join(tasks)}", f"--policy_path={task0}", "--first_task=1",
        "--sampler=anchor", f"--miner_k={r['k']}", f"--budget={r['budget']}", f"--seed={r['seed']}",
        f"--batch_size={r['batch_size']}", f"--steps_per_task={r['steps_per_task']}", f"--output_dir={own}",
    ]) == 0  # fmt: skip
    cli_dir = next((cli / "continual" / "tasks").glob("01_*"))
    theirs = BufferManifest.load(cli_dir / "buffer_manifest.json")
    assert len(theirs) > 0 and "anchor" in set(theirs.reasons.tolist())
    assert BufferManifest.load(own / "continual" / "tasks" / cli_dir.name / "buffer_manifest.json").equals(theirs)
    record = _read(own / "continual" / "tasks" / cli_dir.name / "own_loop.json")
    counts = _read(cli_dir / "replay_counts.json")
    assert record["replay_counts"] == {"indices": counts["indices"], "counts": counts["counts"]}

    tcfg = ImageTransformsConfig(enable=True, max_num_transforms=1)
    with ContinualReplay(
        str(task0), [f"{CAMERA_REPO}@{data}"], tasks=tasks, sampler="anchor", budget=r["budget"], seed=r["seed"],
    ) as replay, ContinualReplay(
        str(task0), [f"{CAMERA_REPO}@{data}"], tasks=tasks, sampler="anchor", budget=r["budget"], seed=r["seed"],
        image_transforms=tcfg,
    ) as augmented:  # fmt: skip
        assert isinstance(replay.data, ConcatWindowDataset) and replay.data.nbytes > 0  # the video cache
        loader = replay.dataloader(1, batch_size=r["batch_size"], num_batches=r["steps_per_task"], manifest=theirs)
        batch = next(iter(loader))
        assert batch["index"].tolist() == record["first_batches"][0]
        ds = LeRobotDataset(CAMERA_REPO, root=data, video_backend="pyav", delta_timestamps=resolve_delta_timestamps(
            replay.policy.config, replay.data.datasets[0].meta))  # fmt: skip
        want = default_collate([ds[i] for i in batch["index"].tolist()])
        for key, value in want.items():
            if isinstance(value, torch.Tensor):
                torch.testing.assert_close(batch[key], value, rtol=0, atol=0, msg=key)

        # streamed (in_memory=False): LeRobot's own items through a DataLoader, the same batch
        with ContinualReplay(
            str(task0), [f"{CAMERA_REPO}@{data}"], tasks=tasks, sampler="anchor", budget=r["budget"], seed=r["seed"],
            in_memory=False,
        ) as streamed:  # fmt: skip
            sb = next(iter(streamed.dataloader(1, batch_size=r["batch_size"], num_batches=1, manifest=theirs)))
        for key, value in sb.items():
            assert torch.equal(value, batch[key]) if isinstance(value, torch.Tensor) else value == batch[key], key

        # image transforms: applied by the loader to training batches (as the CLI's step loop does) ...
        torch.manual_seed(0)
        aug = next(iter(augmented.dataloader(1, batch_size=r["batch_size"], num_batches=1, manifest=theirs)))
        torch.manual_seed(0)
        expected = apply_image_transforms(replay.data.get_batch(batch["index"].tolist()), augmented._ctx.image_transforms, ["observation.image"])
        assert torch.equal(aug["observation.image"], expected["observation.image"])
        assert not torch.equal(aug["observation.image"], batch["observation.image"])
        # ... never to mining encodes or held-out losses
        _assert_same_batch(augmented.batch(batch["index"].tolist()), replay.batch(batch["index"].tolist()))

    # a new policy's preprocessor: ImageNet camera stats by default, as lerobot-train's
    example = _import_example()
    fresh = example.small_diffusion_policy(f"{CAMERA_REPO}@{data}")
    with ContinualReplay(fresh, [f"{CAMERA_REPO}@{data}"], sampler="random", budget=0.3) as new:
        step = next(s for s in new.preprocessor.steps if hasattr(s, "stats") and s.stats)
        np.testing.assert_allclose(
            np.asarray(step.stats["observation.image"]["mean"]).reshape(-1), np.asarray(IMAGENET_STATS["mean"]).reshape(-1)
        )


def _assert_same_batch(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


def test_api_refuses_bad_input_before_reading_frames(tiny_dataset, tmp_path):
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.api import ContinualReplay
    from lerobot_anchors.errors import ContinualConfigError

    repo_id, root = tiny_dataset
    example = _import_example()
    policy = example.small_diffusion_policy(f"{repo_id}@{root}")
    entry = f"{repo_id}@{root}"
    with pytest.raises(ContinualConfigError, match="continual.tasks names \\['fly'\\]"):
        ContinualReplay(policy, [entry], tasks=["fly"])
    with pytest.raises(ContinualConfigError, match="anchor_share"):
        ContinualReplay(policy, [entry], options={"anchor_share": 2.0})
    with pytest.raises(ContinualConfigError, match="no option"):
        ContinualReplay(policy, [entry], sampler="random", options={"anchor_share": 0.2})
    with pytest.raises(ContinualConfigError, match="miner has no option"):
        ContinualReplay(policy, [entry], miner={"kk": 3})
    with pytest.raises(ContinualConfigError, match="continual.video_cache='disk'"):  # the config's own check
        ContinualReplay(policy, [entry], video_cache="disk")
    with pytest.raises(TypeError, match="ImageTransformsConfig"):
        ContinualReplay(policy, [entry], image_transforms=lambda image: image)
    used = tmp_path / "used" / "continual" / "tasks" / "01_x"
    used.mkdir(parents=True)
    (used / "buffer_manifest.json").write_text("{}")
    with pytest.raises(ContinualConfigError, match="already holds buffer manifests"):
        ContinualReplay(policy, [entry], output_dir=tmp_path / "used")
    with pytest.raises(ValueError, match="delta_timestamps"):
        ContinualReplay(policy, [LeRobotDataset(repo_id, root=root)])
    assert isinstance(policy.config, DiffusionConfig)
