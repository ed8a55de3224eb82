"""Stock ``lerobot-train`` flags a continual run honours: ``--peft.*`` (LoRA), ``--save_freq``,
``--save_checkpoint_to_hub`` / ``--policy.push_to_hub`` and the mining statistics sent to the tracker.

The integration test trains a real tiny DiffusionPolicy with a LoRA adapter (LeRobot has no default LoRA
targets for diffusion, so ``--peft.target_modules=all-linear``: its Linear layers) and pushes to the
loopback fake hub of ``tests/hub_support.py``: an uninterrupted reference run, then the same run stopped by
a failed push, killed after a mid-task checkpoint and resumed, must end with the same adapter, every
checkpoint and the final policy on the hub, and nothing local in what was received. Every run is
``lerobot-continual-train``'s ``main()`` in a forked child of the test process (a real process the crash
hook can ``os._exit``, huggingface_hub pointed at the hub in the child), so no interpreter is started.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
from pathlib import Path

import pytest
import torch
from hub_support import HUB_TOKEN, ModelHub, machine_markers, run_hub_forked
from support import TRACKING_OFF, make_lowdim_dataset

from lerobot_anchors.errors import ContinualConfigError

torch.set_num_threads(1)

TASKS = ["reach the left target", "reach the right target"]
TOKEN = HUB_TOKEN
TRAIN_CLI = "lerobot-continual-train"
REPO = "me/lora_policy"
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


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A tiny dataset and a tiny DiffusionPolicy saved as LeRobot saves one (what --policy.path points at)."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies import make_policy
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    base = tmp_path_factory.mktemp("lora")
    make_lowdim_dataset(base / "ds", tasks=TASKS, episodes_per_task=3, length=20)
    meta = LeRobotDatasetMetadata("local/tiny", root=base / "ds")
    torch.manual_seed(0)
    make_policy(DiffusionConfig(**TINY), ds_meta=meta).save_pretrained(base / "pre")
    return base


def _train_cfg(pretrained: Path, **peft):
    from lerobot.configs.default import DatasetConfig, PeftConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    policy = DiffusionConfig(**TINY)
    policy.pretrained_path = str(pretrained / "pre")
    return TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/tiny", root=str(pretrained / "ds")),
        policy=policy,
        peft=PeftConfig(**{"target_modules": "all-linear", "r": 4, **peft}),
    )


# ---- --peft.*: checks and wrapping -------------------------------------------------------------------------


def test_peft_is_checked_before_any_data(pretrained, monkeypatch):
    from lerobot_anchors.train import peft

    cfg = _train_cfg(pretrained, target_modules=None)
    with pytest.raises(ContinualConfigError, match="--peft.target_modules=all-linear"):
        peft.check_peft_config(cfg)
    cfg = _train_cfg(pretrained)
    cfg.policy.pretrained_path = None
    with pytest.raises(ContinualConfigError, match="--policy.path"):
        peft.check_peft_config(cfg)
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "peft" else real(name, *a))
    with pytest.raises(peft.MissingPeftError, match=r"pip install 'lerobot_policy_anchors\[peft\]'"):
        peft.check_peft_config(_train_cfg(pretrained))


def test_lora_wraps_as_stock_and_the_adapters_see_the_base_policy(pretrained):
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from peft import PeftModel

    from lerobot_anchors.adapters import make_adapter
    from lerobot_anchors.train.peft import base_policy, wrap_policy

    cfg = _train_cfg(pretrained)
    meta = LeRobotDatasetMetadata("local/tiny", root=pretrained / "ds")
    plain = make_policy(cfg=cfg.policy, ds_meta=meta)
    wrapped = wrap_policy(cfg, make_policy(cfg=dataclasses.replace(cfg.policy), ds_meta=meta))
    assert isinstance(wrapped, PeftModel) and wrapped.config.use_peft
    trainable = {n for n, p in wrapped.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)  # base weights frozen
    inner = base_policy(wrapped)
    assert isinstance(inner, DiffusionPolicy)
    assert wrap_policy(cfg, wrapped) is wrapped  # a loaded PeftModel (resume) is not wrapped twice

    ds = LeRobotDataset("local/tiny", root=pretrained / "ds", delta_timestamps=resolve_delta_timestamps(cfg.policy, meta))
    pre, _ = make_pre_post_processors(cfg.policy, dataset_stats=meta.stats)
    batch = pre(torch.utils.data.default_collate([ds[i] for i in range(4)]))
    plain.eval(), inner.eval()
    with torch.no_grad():
        # LoRA's B starts at zero: before training the adapted policy encodes exactly as the base one.
        torch.testing.assert_close(make_adapter(inner).encode(batch), make_adapter(plain).encode(batch))


# ---- --save_freq -> --continual.save_freq ---------------------------------------------------------------


def _cont_cfg(save_freq=20_000, continual_save_freq=0, resume=False):
    # The two fields map_save_freq reads, with LeRobot's / the plugin's defaults.
    return types.SimpleNamespace(
        save_freq=save_freq, continual=types.SimpleNamespace(save_freq=continual_save_freq), resume=resume
    )


def test_save_freq_maps_to_continual_save_freq():
    from lerobot_anchors.train.entry import map_save_freq

    cfg = _cont_cfg(save_freq=5)
    map_save_freq(cfg, argv=[])
    assert cfg.continual.save_freq == 5
    cfg = _cont_cfg(continual_save_freq=3)  # only the continual flag: kept
    map_save_freq(cfg, argv=[])
    assert cfg.continual.save_freq == 3
    cfg = _cont_cfg(save_freq=4, continual_save_freq=4)  # both, equal: fine
    map_save_freq(cfg, argv=[])
    assert cfg.continual.save_freq == 4
    with pytest.raises(ContinualConfigError, match=r"--save_freq=5 and --continual.save_freq=3"):
        map_save_freq(_cont_cfg(save_freq=5, continual_save_freq=3), argv=[])
    # On --resume both come back from the checkpoint: only what the command line gives now counts.
    cfg = _cont_cfg(save_freq=2, continual_save_freq=6, resume=True)  # stored --save_freq=2, now 6
    map_save_freq(cfg, argv=["--resume=true", "--continual.save_freq=6"])
    assert cfg.continual.save_freq == 6
    cfg = _cont_cfg(save_freq=7, continual_save_freq=2, resume=True)
    map_save_freq(cfg, argv=["--resume=true", "--save_freq=7"])
    assert cfg.continual.save_freq == 7


# ---- mining statistics to the tracker ------------------------------------------------------------------


class SpyLogger:
    """Records ``log_dict`` calls: the interface LeRobot's WandBLogger (0.6.1) and TrackioLogger (0.7) share."""

    def __init__(self):
        self.calls = []

    def log_dict(self, d, step=None, mode="train", custom_step_key=None):
        assert mode in ("train", "eval")
        self.calls.append((dict(d), step, mode))


def test_mining_statistics_reach_the_tracker(tmp_path):
    from lerobot_anchors.train.tracking import log_mining

    report = {
        "n_old": 56,
        "n_new": 57,
        "seconds": 2.5,
        "encoding": {"encode_frames_per_s": 750.0, "probe_s": 0.26, "latent_cache": {"hits": 0, "misses": 56}},
        "summary": {"n_overlap": 43, "n_disagreement": 2, "n_anchors": 56, "timings": {"step3": 0.29}},
        "step2": {"pass_rate": 2 / 43},
        "thresholds": {"mu": 0.02, "threshold": 0.03},
        "top_anchors": [{"task": "a"}],
    }
    task_dir = tmp_path / "tasks" / "01"
    task_dir.mkdir(parents=True)
    (task_dir / "mining_report.json").write_text(json.dumps(report))
    spy = SpyLogger()
    ctx = types.SimpleNamespace(tracker=spy, is_main=True, steps_per_task=10, task_dir=lambda n: task_dir)
    log_mining(ctx, 1)  # read from the boundary's mining_report.json
    (logged, step, mode), = spy.calls
    assert step == 10 and logged["task_index"] == 1
    assert logged["mining/n_overlap"] == 43 and logged["mining/n_disagreement"] == 2
    assert logged["mining/n_anchors"] == 56 and logged["mining/pass_rate"] == pytest.approx(2 / 43)
    assert logged["mining/encoding/encode_frames_per_s"] == 750.0 and logged["mining/timings/step3"] == 0.29
    assert logged["mining/encoding/latent_cache/misses"] == 56
    assert all(isinstance(v, int | float) for v in logged.values())
    log_mining(types.SimpleNamespace(tracker=None, is_main=True), 1, report)  # no tracker: nothing to do


# ---- end to end: LoRA, --save_freq kill + resume, pushes with retry ----------------------------------------


def _args(base: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={base / 'ds'}",
        f"--policy.path={base / 'pre'}",
        "--policy.device=cpu",
        "--peft.target_modules=all-linear",
        "--peft.r=4",
        *TRACKING_OFF,
        f"--continual.tasks=[{','.join(TASKS)}]",
        "--continual.sampler=random",
        "--continual.steps_per_task=4",
        "--continual.eval.enable=false",
        "--continual.buffer.budget=0.3",
        "--batch_size=4",
        "--log_freq=0",
        "--seed=3",
        "--save_freq=2",  # mapped to --continual.save_freq: checkpoints at steps 2, 4 (task 0 end), 6, 8
        f"--output_dir={out}",
        *extra,
    ]


def _adapter(ckpt: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(ckpt / "pretrained_model" / "adapter_model.safetensors"))


@pytest.mark.integration
def test_lora_save_freq_resume_and_hub_pushes(pretrained, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies import make_policy
    from peft import PeftModel
    from safetensors.torch import load_file

    base = pretrained
    ref = tmp_path / "ref"
    res = run_hub_forked(tmp_path, None, TRAIN_CLI, *_args(base, ref), timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    ckpts = ref / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir() if p.name.isdigit()) == ["000002", "000004", "000006", "000008"]
    initial = load_file(str(base / "pre" / "model.safetensors"))
    for task in ("task_00_reach_the_left_target", "task_01_reach_the_right_target"):
        pm = ckpts / task / "pretrained_model"
        # The task's checkpoint holds the adapter, not a copy of the (frozen) base weights.
        assert (pm / "adapter_config.json").is_file() and not (pm / "model.safetensors").exists()
        lora = _adapter(ckpts / task)
        assert lora and all("lora_" in k for k in lora)
        assert any(float(v.abs().sum()) > 0 for k, v in lora.items() if "lora_B" in k)  # trained
    # LeRobot loads the final checkpoint as lerobot-eval does: base from --policy.path, adapter on top.
    pcfg = PreTrainedConfig.from_pretrained(ckpts / "last" / "pretrained_model")
    pcfg.pretrained_path = str(ckpts / "last" / "pretrained_model")
    assert pcfg.use_peft
    loaded = make_policy(pcfg, ds_meta=LeRobotDatasetMetadata("local/tiny", root=base / "ds"))
    assert isinstance(loaded, PeftModel)
    with loaded.disable_adapter():
        base_now = {k.replace("base_model.model.", "").replace(".base_layer", ""): v
                    for k, v in loaded.state_dict().items() if "lora_" not in k}  # fmt: skip
    assert set(initial) <= set(base_now)
    for k, v in initial.items():
        torch.testing.assert_close(base_now[k], v, rtol=0, atol=0)  # base weights unchanged

    out = tmp_path / "pushed"
    push = ["--save_checkpoint_to_hub=true", "--policy.push_to_hub=true", f"--policy.repo_id={REPO}"]
    args = _args(base, out, *push)
    with ModelHub(fail={"commit": 500}) as hub:
        # 1. The first checkpoint's push fails: the run stops (exit 1) with the checkpoint kept on disk.
        r1 = run_hub_forked(tmp_path, hub, TRAIN_CLI, *args, timeout=600)
        assert r1.returncode == 1, r1.stderr[-3000:]
        (line,) = [x for x in r1.stderr.splitlines() if x.startswith("lerobot-continual-train:")]
        assert line.startswith("lerobot-continual-train: failed: pushing checkpoint 000002"), line
        assert "HTTP 500" in line and "--resume=true" in line, line
        assert (out / "checkpoints" / "000002").is_dir() and not hub.files
        hub.fail.clear()
        # 2. Resumed (the failed push is retried first), killed right after the mid-task checkpoint at step 6.
        r2 = run_hub_forked(
            tmp_path, hub, TRAIN_CLI, *args, "--resume=true", timeout=600, LEROBOT_ANCHORS_CRASH_AT="step:6"
        )
        assert r2.returncode == 17, r2.stderr[-3000:]
        assert {f"checkpoints/{s}/training_state/continual_state.json" for s in ("000002", "000004", "000006")} <= set(
            hub.files
        )
        # 3. Resumed to the end.
        r3 = run_hub_forked(tmp_path, hub, TRAIN_CLI, *args, "--resume=true", timeout=600)
        assert r3.returncode == 0, r3.stderr[-3000:]
        assert "Resumed weights" in r3.stderr
        received = dict(hub.files)
        tags = dict(hub.tags)
    # Every checkpoint under checkpoints/<step>/ (tagged with the step), the final policy at the root.
    for step in ("000002", "000004", "000006", "000008"):
        assert f"checkpoints/{step}/pretrained_model/adapter_model.safetensors" in received and step in tags
    for name in ("adapter_model.safetensors", "adapter_config.json", "config.json", "train_config.json",
                 "policy_preprocessor.json", "README.md"):  # fmt: skip
        assert name in received, sorted(received)
    assert "model.safetensors" not in received  # LoRA: the adapter replaces the full weights
    assert received["adapter_model.safetensors"] == (
        out / "checkpoints" / "000008" / "pretrained_model" / "adapter_model.safetensors"
    ).read_bytes()
    assert json.loads((out / "continual" / "hub_pushed.json").read_text())["policy"] == "000008"
    # Nothing local and no token in anything received.
    markers = machine_markers(base, out, tmp_path, tmp_path.parent)
    for rel, data in received.items():
        text = data.decode("latin-1")
        assert TOKEN not in text, rel
        if rel.endswith((".json", ".md")):
            for m in markers:
                assert m not in text, f"{rel} contains the local path fragment {m!r}"
    pushed_cfg = json.loads(received["train_config.json"])
    assert pushed_cfg["output_dir"] is None and pushed_cfg["dataset"]["root"] is None
    assert pushed_cfg["dataset"]["repo_id"] == "local/tiny" and pushed_cfg["peft"]["r"] == 4
    # The interrupted, resumed run ends with exactly the adapter of the uninterrupted one.
    for step in ("000006", "000008"):
        a, b = _adapter(ref / "checkpoints" / step), _adapter(out / "checkpoints" / step)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert not os.path.exists(out / ".hub_staging") or not any((out / ".hub_staging").iterdir())
