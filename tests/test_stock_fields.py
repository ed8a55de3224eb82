"""Every stock ``lerobot-train`` field of the installed LeRobot is classified, and refused ones stop a run.

``.ci/run`` runs this once per supported LeRobot (0.6.1 and 0.7.1): a release that adds a field to
``TrainPipelineConfig`` or one of its groups fails ``test_every_stock_field_is_classified`` until the field
is given a rule in ``lerobot_anchors.stock_fields.RULES``. Unit tests, except the refusal through
``lerobot-continual-train``'s ``main`` (integration, in-process).
"""

from __future__ import annotations

import pytest
from support import draccus_help_cached, run_main

from lerobot_anchors import stock_fields as sf
from lerobot_anchors.errors import ContinualConfigError


def _cfg(**policy_kwargs):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    policy = DiffusionConfig(**{"device": "cpu", "push_to_hub": False, **policy_kwargs})
    return TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/tiny"), policy=policy)


def test_every_stock_field_is_classified():
    missing = sf.unclassified_fields()
    assert not missing, (
        f"LeRobot fields with no rule in lerobot_anchors.stock_fields.RULES: {missing}. Classify each as "
        "honoured / mapped / inert / refused (with the continual equivalent)."
    )


def test_the_walk_reaches_every_nested_group_of_the_installed_lerobot():
    """Guards the test above: a walk that missed the groups would classify nothing and still pass."""
    paths = {p for p, _f, _g in sf.iter_stock_fields()}
    for must in ("steps", "dataset.repo_id", "dataset.image_transforms.enable", "eval.n_episodes", "peft.r"):
        assert must in paths, must
    assert {"wandb.enable", "trackio.enable"} & paths  # 0.6.1 tracks with W&B, 0.7 with Trackio
    assert "policy" in paths and "env" in paths  # polymorphic groups: classified as a whole
    assert len(paths) > 80


def test_rules_are_well_formed():
    for path, rule in sf.RULES.items():
        assert rule.status in sf.STATUSES, path
        assert rule.note and not rule.note.endswith("."), path  # the message adds the full stop
    # The classes the table exists for, each non-empty.
    statuses = {r.status for r in sf.RULES.values()}
    assert statuses == set(sf.STATUSES)
    table = sf.classification_table()
    assert {row[0] for row in table} >= {"steps", "save_freq", "num_workers", "peft"}


def test_a_default_config_passes():
    sf.check_stock_fields(_cfg(), argv=[])
    sf.check_stock_fields(_cfg(), camera_keys=(), argv=[])


def _set(path: str, value):
    def apply(cfg):
        obj = cfg
        *parents, last = path.split(".")
        for p in parents:
            obj = getattr(obj, p)
        setattr(obj, last, value)

    return apply


def _peft(cfg):
    from lerobot.configs.default import PeftConfig

    cfg.peft = PeftConfig(method_type="LORA", r=4)


def _push(cfg):
    cfg.policy.push_to_hub = True
    cfg.policy.repo_id = "me/policy"


# (how to set it, the flag the message must name, the continual equivalent it must name)
REFUSED = [
    (_set("steps", 10), "--steps=10", "--continual.steps_per_task"),
    (_set("dataset.eval_split", 0.2), "--dataset.eval_split=0.2", "--continual.heldout_episodes"),
    (_set("dataset.streaming", True), "--dataset.streaming=True", "map-style"),
    (_set("env_eval_freq", 0), "--env_eval_freq=0", "--continual.eval"),
    (_set("eval_steps", 100), "--eval_steps=100", "--continual.eval.heldout_loss"),
    (_set("eval.n_episodes", 3), "--eval.n_episodes=3", "--continual.eval.n_episodes"),
    (_set("save_checkpoint", False), "--save_checkpoint=False", "task end"),
    (_set("cudnn_deterministic", True), "--cudnn_deterministic=True", "cuDNN"),
    (_set("job.target", "a10g-small"), "--job.target='a10g-small'", "locally"),
]


@pytest.mark.parametrize("apply,flag,equivalent", REFUSED, ids=[r[1] for r in REFUSED])
def test_refused_fields_stop_with_the_continual_equivalent(apply, flag, equivalent):
    cfg = _cfg()
    apply(cfg)
    with pytest.raises(ContinualConfigError) as e:
        sf.check_stock_fields(cfg, argv=[])
    assert flag in str(e.value) and equivalent in str(e.value), str(e.value)


def test_lerobot_07_runtime_groups_are_refused_when_set():
    cfg = _cfg()
    if not hasattr(cfg, "accelerator"):
        pytest.skip("LeRobot 0.6.1 has no --accelerator.* / --parallelism.* / --ema.*")
    from lerobot.optim import EMAConfig

    cfg.accelerator.gradient_accumulation.steps = 4
    cfg.parallelism.dp_shard = 2
    cfg.ema = EMAConfig.get_choice_class("constant")()
    with pytest.raises(ContinualConfigError) as e:
        sf.check_stock_fields(cfg, argv=[])
    msg = str(e.value)
    assert "--accelerator.gradient_accumulation.*" in msg and "--parallelism.dp_shard=2" in msg
    assert "--ema.*" in msg
    # Honoured: mixed precision through the accelerator, DDP replicas (one per torchrun process).
    cfg = _cfg()
    cfg.accelerator.mixed_precision = "bf16"
    cfg.parallelism.dp_replicate = 2
    sf.check_stock_fields(cfg, argv=[])


def test_every_problem_is_reported_at_once():
    cfg = _cfg()
    cfg.steps, cfg.eval_steps = 5, 100
    with pytest.raises(ContinualConfigError) as e:
        sf.check_stock_fields(cfg, argv=[])
    assert "--steps=5" in str(e.value) and "--eval_steps=100" in str(e.value)


def test_data_flags_are_honoured():
    """Honoured by the data layer (tests/test_video.py tests what they do), with LeRobot's defaults."""
    cfg = _cfg()
    assert cfg.dataset.use_imagenet_stats  # LeRobot's default, now applied to camera datasets as in stock
    sf.check_stock_fields(cfg, camera_keys=["observation.images.top"], argv=[])
    for apply in (
        _set("num_workers", 2),
        _set("dataset.episodes", [0, 1]),
        _set("dataset.image_transforms.enable", True),
        _set("prefetch_factor", 4),
    ):
        cfg = _cfg()
        apply(cfg)
        sf.check_stock_fields(cfg, camera_keys=["observation.images.top"], argv=[])
    for path in ("num_workers", "dataset.episodes", "dataset.image_transforms.enable", "dataset.use_imagenet_stats"):
        assert sf.rule_for(path)[1].status == sf.HONOURED, path


def test_on_resume_only_the_flags_given_now_are_checked():
    """A resumed config comes from the checkpoint, where the trainer wrote ``steps`` (and 0.7 the topology)."""
    cfg = _cfg()
    cfg.resume, cfg.steps, cfg.eval_steps = True, 3000, 100
    sf.check_stock_fields(cfg, argv=["--resume=true", "--config_path=out/checkpoints/last/pretrained_model"])
    with pytest.raises(ContinualConfigError, match="--eval_steps=100"):
        sf.check_stock_fields(cfg, argv=["--resume=true", "--eval_steps=100"])


def test_peft_push_and_save_freq_are_accepted():
    """Honoured since the trainer implements them (tests/test_stock_flags.py tests what they do)."""
    for apply in (_peft, _push, _set("save_checkpoint_to_hub", True), _set("save_freq", 7)):
        cfg = _cfg()
        apply(cfg)
        sf.check_stock_fields(cfg, argv=[])
    for path in ("peft.r", "policy.push_to_hub", "save_checkpoint_to_hub", "policy.repo_id"):
        assert sf.rule_for(path)[1].status == sf.HONOURED, path
    assert sf.rule_for("save_freq")[1].status == sf.MAPPED


def test_mapped_fields_are_accepted():
    cfg = _cfg()
    cfg.scheduler = cfg.policy.get_scheduler_preset()
    cfg.scheduler.num_warmup_steps = 123  # replaced per task by --continual.warmup_share
    sf.check_stock_fields(cfg, argv=[])


@pytest.mark.integration
def test_a_refused_flag_exits_2_before_any_data_is_read(tmp_path):
    missing_root = tmp_path / "no-such-dataset"
    with draccus_help_cached():
        out = run_main(
            "lerobot-continual-train",
            "--dataset.repo_id=local/none",
            f"--dataset.root={missing_root}",
            "--policy.type=diffusion",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--continual.sampler=random",
            "--continual.tasks=[a,b]",
            "--continual.eval.enable=false",
            "--steps=10",
            f"--output_dir={tmp_path / 'out'}",
        )
    assert out.returncode == 2, out.stderr[-2000:]
    assert "--steps=10" in out.stderr and "--continual.steps_per_task" in out.stderr, out.stderr[-2000:]
    assert "Could not read dataset" not in out.stderr  # refused before the dataset was looked at
