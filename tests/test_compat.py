"""The compatibility layer against the LeRobot that is installed (``.ci/run`` runs this on 0.6.1 and 0.7.1).

Each test drives a ``compat`` function with real LeRobot objects (a tiny real DiffusionPolicy built from a
real local dataset, real optimizers, real checkpoints on disk) and checks what a continual run depends on:
the checkpoint layout ``lerobot-eval`` loads, a step-exact resume (weights, optimizer, scheduler, RNG), the
metrics bookkeeping, the experiment tracker of the installed version, and that each shim took the branch
that the installed LeRobot's own API calls for.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import shutil
from pathlib import Path

import pytest
import torch

from lerobot_anchors import compat

# Unit tier (the default): the compat shims on a tiny in-process policy; one test is integration.

TINY = dict(
    device="cpu",
    push_to_hub=False,
    horizon=8,
    n_action_steps=4,
    drop_n_last_frames=3,
    down_dims=(16, 32),
    diffusion_step_embed_dim=16,
    num_inference_steps=4,
    noise_scheduler_type="DDIM",
)


def _cfg(tmp_path, repo_id="local/tiny", root=None, **policy_kwargs):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=repo_id, root=str(root) if root else None),
        policy=DiffusionConfig(**{**TINY, **policy_kwargs}),
        output_dir=tmp_path / "run",
        batch_size=4,
    )
    if hasattr(cfg, "trackio"):
        cfg.trackio.enable = False  # 0.7 tracks by default; these tests do not want a Trackio run
    cfg.optimizer = cfg.policy.get_optimizer_preset()
    cfg.scheduler = cfg.policy.get_scheduler_preset()
    return cfg


@pytest.fixture(autouse=True)
def _fresh_accelerate_state():
    """accelerate keeps one process-wide state; each test builds its own Accelerator."""
    from accelerate.state import AcceleratorState, GradientState, PartialState

    yield
    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()
    PartialState._reset_state()


@pytest.fixture
def tiny_run(tiny_dataset, tmp_path):
    """(cfg, accelerator, policy, optimizer, scheduler, pre, post, batch) for the tiny dataset."""
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies import make_policy, make_pre_post_processors

    repo_id, root = tiny_dataset
    cfg = _cfg(tmp_path, repo_id, root)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    acc = compat.make_accelerator(cfg)
    torch.manual_seed(0)
    policy = make_policy(cfg=cfg.policy, ds_meta=meta)
    pre, post = make_pre_post_processors(policy_cfg=cfg.policy, dataset_stats=meta.stats)
    optimizer = cfg.optimizer.build(policy.get_optim_params())
    scheduler = cfg.scheduler.build(optimizer, 100)
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(cfg.policy, meta))
    batch = pre(torch.utils.data.default_collate([ds[i] for i in range(4)]))
    return cfg, acc, policy, optimizer, scheduler, pre, post, batch


def _train_steps(policy, optimizer, scheduler, batch, n: int) -> None:
    policy.train()
    for _ in range(n):
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        scheduler.step()


# ----------------------------------------------------------------------------------------------------
# Accelerator
# ----------------------------------------------------------------------------------------------------


def test_make_accelerator_is_a_cpu_single_process_accelerator(tmp_path):
    from accelerate import Accelerator

    acc = compat.make_accelerator(_cfg(tmp_path))
    assert isinstance(acc, Accelerator)
    assert acc.device.type == "cpu"
    assert acc.num_processes == 1 and acc.is_main_process
    assert acc.mixed_precision == "no"
    # The per-task schedule counts optimizer steps: accelerate must not step it once per process.
    assert acc.step_scheduler_with_optimizer is False


def test_make_accelerator_honours_the_installed_versions_precision_flag(tmp_path):
    """0.7: ``--accelerator.mixed_precision``; 0.6.1: ``--policy.use_amp`` (CPU autocast is bf16)."""
    cfg = _cfg(tmp_path)
    if hasattr(cfg, "accelerator"):  # LeRobot >= 0.7
        cfg.accelerator.mixed_precision = "bf16"
    else:
        cfg.policy.use_amp = True
    assert compat.make_accelerator(cfg).mixed_precision == "bf16"


def test_make_accelerator_on_07_resolves_the_parallelism_topology(tmp_path):
    cfg = _cfg(tmp_path)
    if not hasattr(cfg, "parallelism"):
        pytest.skip("LeRobot 0.6.1 has no --parallelism.* group")
    compat.make_accelerator(cfg)
    assert cfg.parallelism.dp_world_size == 1


# ----------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------


def test_save_checkpoint_writes_the_layout_lerobot_eval_loads(tiny_run, tmp_path):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg, acc, policy, optimizer, scheduler, pre, post, batch = tiny_run
    _train_steps(policy, optimizer, scheduler, batch, 2)
    ckpt = tmp_path / "ckpt" / "000002"
    compat.save_checkpoint(
        ckpt,
        step=2,
        cfg=cfg,
        policy=policy,
        optimizer=optimizer,
        scheduler=scheduler,
        preprocessor=pre,
        postprocessor=post,
        accelerator=acc,
    )
    pm = ckpt / "pretrained_model"
    for name in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json"):
        assert (pm / name).is_file(), name
    meta = json.loads((ckpt / "training_state" / "training_step.json").read_text())
    assert meta["step"] == 2
    # The world size is recorded under the installed version's own key.
    assert meta.get("num_processes", meta.get("dp_world_size")) == 1
    assert compat.checkpoint_step(ckpt) == 2
    loaded = DiffusionPolicy.from_pretrained(pm)
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)


def test_resume_continues_exactly_like_the_uninterrupted_run(tiny_run, tmp_path):
    """Save at step 3, go on to 5; then resume from step 3 and redo 2 steps: same weights, lr and RNG."""
    from safetensors.torch import load_file

    cfg, acc, policy, optimizer, scheduler, pre, post, batch = tiny_run
    _train_steps(policy, optimizer, scheduler, batch, 3)
    ckpt = tmp_path / "ckpt" / "000003"
    compat.save_checkpoint(
        ckpt,
        step=3,
        cfg=cfg,
        policy=policy,
        optimizer=optimizer,
        scheduler=scheduler,
        preprocessor=pre,
        postprocessor=post,
        accelerator=acc,
    )
    rng_at_save = torch.get_rng_state()
    _train_steps(policy, optimizer, scheduler, batch, 2)  # the uninterrupted run (noise from the RNG)
    want = {k: v.clone() for k, v in policy.state_dict().items()}
    want_lr = scheduler.get_last_lr()

    policy.load_state_dict(load_file(str(ckpt / "pretrained_model" / "model.safetensors")))
    fresh_opt = cfg.optimizer.build(policy.get_optim_params())
    fresh_sched = cfg.scheduler.build(fresh_opt, 100)
    torch.manual_seed(12345)  # a restarted process has another RNG state
    step, opt2, sched2 = compat.load_training_state(ckpt, fresh_opt, fresh_sched, accelerator=acc)
    assert step == 3
    assert torch.equal(torch.get_rng_state(), rng_at_save)
    assert sched2.last_epoch == 3
    assert int(opt2.state_dict()["state"][0]["step"]) == 3
    _train_steps(policy, opt2, sched2, batch, 2)
    assert sched2.get_last_lr() == pytest.approx(want_lr)
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(v, want[k], rtol=0, atol=1e-7, msg=k)


def test_load_training_state_names_a_bad_checkpoint_dir(tmp_path, tiny_run):
    cfg, _, policy, optimizer, scheduler, *_ = tiny_run
    with pytest.raises(NotADirectoryError, match="not a LeRobot training checkpoint"):
        compat.load_training_state(tmp_path / "nope", optimizer, scheduler)


def test_save_checkpoint_takes_the_installed_versions_branch():
    """0.7's collective ``save_checkpoint(accelerator=)``, or 0.6.1's ``num_processes=``: one or the other."""
    from lerobot.common.train_utils import save_checkpoint

    params = inspect.signature(save_checkpoint).parameters
    assert ("accelerator" in params) != ("num_processes" in params)


# ----------------------------------------------------------------------------------------------------
# Metrics and tracking
# ----------------------------------------------------------------------------------------------------


def test_metrics_tracker_counts_samples_from_the_initial_step(tmp_path):
    from lerobot.utils.logging_utils import AverageMeter

    acc = compat.make_accelerator(_cfg(tmp_path))
    meters = {"loss": AverageMeter("loss", ":.3f", reduction="mean")}
    tracker = compat.metrics_tracker(8, 400, 10, meters, initial_step=5, accelerator=acc)
    tracker.step()
    tracker.loss = 0.5
    tracker.reduce_across_ranks()  # a no-op on one process, on both versions
    d = tracker.to_dict()
    assert d["steps"] == 6
    assert d["samples"] == 6 * 8
    assert d["loss"] == pytest.approx(0.5)


def test_tracking_is_off_when_disabled_and_named_by_the_installed_version(tmp_path):
    cfg = _cfg(tmp_path)
    prefix = compat.tracking_flag_prefix(cfg)
    assert prefix == compat.tracking_flag_prefix()
    assert prefix in {f.name for f in dataclasses.fields(cfg)}
    assert prefix == ("wandb" if hasattr(cfg, "wandb") else "trackio")
    assert compat.make_experiment_logger(cfg) is None  # wandb off by default; trackio turned off above
    compat.finish_experiment_logger(None)
    compat.log_experiment_images(None, {"x": tmp_path / "x.png"}, step=0)


@pytest.mark.integration  # wandb (LeRobot 0.6) starts its wandb-core service process
def test_experiment_logger_logs_scalars_and_images_offline(tmp_path, monkeypatch):
    """The tracker the installed LeRobot would open, in its offline mode, takes scalars and a plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = _cfg(tmp_path)
    cfg.job_name = "compat_test"
    if hasattr(cfg, "wandb"):
        monkeypatch.setenv("WANDB_MODE", "offline")
        monkeypatch.setenv("WANDB_DIR", str(tmp_path))
        cfg.wandb.enable, cfg.wandb.mode, cfg.wandb.disable_artifact = True, "offline", True
        pytest.importorskip("wandb")
    else:
        monkeypatch.delenv("TRACKIO_SPACE_ID", raising=False)
        cfg.trackio.enable, cfg.trackio.push_to_hub, cfg.trackio.capture_console = True, False, False
        cfg.trackio.project = f"lerobot_anchors_test_{tmp_path.name}"  # trackio's local store is per project
        pytest.importorskip("trackio")
    fig = plt.figure()
    plt.plot([0, 1], [1, 0])
    png = tmp_path / "plot.png"
    fig.savefig(png)
    plt.close(fig)
    tracker = compat.make_experiment_logger(cfg)
    assert tracker is not None
    try:
        tracker.log_dict({"loss": 0.25, "task_index": 0}, 1)
        tracker.log_dict({"success/a": 1.0}, 1, mode="eval")
        compat.log_experiment_images(tracker, {"success_matrix": png}, step=1)
    finally:
        compat.finish_experiment_logger(tracker)
    if hasattr(cfg, "wandb"):  # offline W&B writes the run under WANDB_DIR
        written = [p for p in tmp_path.rglob("*.wandb")]
        assert written, sorted(str(p) for p in tmp_path.rglob("*"))[:20]
    else:  # Trackio's local database (its directory is fixed when trackio is imported)
        from trackio.utils import TRACKIO_DIR

        db = Path(TRACKIO_DIR) / f"{cfg.trackio.project}.db"
        try:
            data = db.read_bytes()
            assert b"train/loss" in data and b"eval/success/a" in data
            assert any((Path(TRACKIO_DIR) / "media" / cfg.trackio.project).rglob("*.png"))
        finally:
            for p in Path(TRACKIO_DIR).glob(f"{cfg.trackio.project}.*"):
                p.unlink()
            shutil.rmtree(Path(TRACKIO_DIR) / "media" / cfg.trackio.project, ignore_errors=True)
