"""The draccus-parsed entry point shared by ``lerobot-train --continual.*`` and ``lerobot-continual-train``.

The entry point, not the run, owns everything about the command line: turning ``--resume=true`` into
the checkpoint LeRobot's own validation expects (it reads ``--config_path`` from ``sys.argv``), LeRobot's
``cfg.validate()``, and turning a config error into a one-line message with exit code 2.

No ``from __future__ import annotations``: ``parser.wrap()`` needs the real class object.
"""

import sys
from pathlib import Path

from lerobot.configs import parser

from lerobot_anchors.errors import ContinualConfigError
from lerobot_anchors.train.pipeline_config import ContinualTrainPipelineConfig
from lerobot_anchors.train.state import check_resume_config, recover_last_checkpoint


def _inject_resume_config_path(cfg) -> None:
    """``--resume=true --output_dir=D`` without ``--config_path``: resume from ``D/checkpoints/last``."""
    if not cfg.resume or parser.parse_arg("config_path"):
        return
    if cfg.output_dir is None:
        raise ContinualConfigError("--resume=true needs --output_dir=<the run's directory> (or --config_path).")
    last = Path(cfg.output_dir) / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.is_file():
        sys.argv.append(f"--config_path={last}")


def prepare_config(cfg) -> bool:
    """Validate ``cfg`` (ours, then LeRobot's) before any data is read; returns whether the run resumes.

    A ``--resume`` of a run killed before its first checkpoint has only ``continual/state.json`` (if
    anything): LeRobot's validation would insist on a checkpoint, so it is validated as a fresh run and
    the state is still read back.
    """
    cc = cfg.continual
    map_save_freq(cfg)
    cc.validate()  # values first: fail before touching any data
    resuming = bool(cfg.resume)
    if cfg.resume:
        if cfg.output_dir is None:
            raise ContinualConfigError("--resume=true needs --output_dir=<the run's directory> (or --config_path).")
        recover_last_checkpoint(Path(cfg.output_dir))
        _inject_resume_config_path(cfg)
    without_checkpoint = bool(
        cfg.resume and cfg.output_dir and not (Path(cfg.output_dir) / "checkpoints" / "last").exists()
    )
    if without_checkpoint:
        cfg.resume = False  # LeRobot's validate() would insist on a checkpoint to resume from
        out_dir = Path(cfg.output_dir)
        # ... and would refuse the existing output dir of a non-resumed run: validate a stand-in path.
        cfg.output_dir = out_dir.with_name(out_dir.name + ".validate-placeholder")
        try:
            cfg.validate()
        finally:
            cfg.output_dir = out_dir
    else:
        cfg.validate()
    if cfg.optimizer is None and cfg.use_policy_training_preset:
        cfg.optimizer = cfg.trainable_config.get_optimizer_preset()
        cfg.scheduler = cfg.trainable_config.get_scheduler_preset()
    from lerobot_anchors.stock_fields import check_stock_fields

    check_stock_fields(cfg)  # every stock field a continual run does not honour is refused, by name
    from lerobot_anchors.train.hub import check_hub_config
    from lerobot_anchors.train.peft import check_peft_config

    check_peft_config(cfg)  # --peft.*: the peft extra, a pretrained policy, target modules
    check_hub_config(cfg)  # --policy.push_to_hub / --save_checkpoint_to_hub: a repo id and the Hub
    if cfg.env is None and cc.eval.enable:
        raise ContinualConfigError(
            "--continual.eval.enable=true (the default) needs an env to evaluate in: pass --env.type=... "
            "(e.g. fetch_goals) or --continual.eval.enable=false."
        )
    check_policy_for_strategy(cfg)
    from lerobot_anchors.train.preflight import check_flags_apply

    check_flags_apply(cc)
    if resuming:
        check_resume_config(Path(cfg.output_dir), cfg.to_dict())
    return resuming


def _stock_default(name: str):
    import dataclasses

    from lerobot.configs.train import TrainPipelineConfig

    return next(f.default for f in dataclasses.fields(TrainPipelineConfig) if f.name == name)


def map_save_freq(cfg, argv: list[str] | None = None) -> None:
    """Stock ``--save_freq=N`` is ``--continual.save_freq=N`` (a checkpoint every N steps inside each task).

    A flag counts as given when it differs from its default; on ``--resume`` (the config comes from the
    checkpoint, where both are stored equal) only the flags on the command line count. Both given and
    different is an error naming both.
    """
    from lerobot_anchors.stock_fields import _cli_paths

    cc = cfg.continual
    stock_default = _stock_default("save_freq")
    if cfg.resume:
        given = _cli_paths(sys.argv[1:] if argv is None else argv)
        stock_given, cont_given = "save_freq" in given, "continual.save_freq" in given
    else:
        stock_given, cont_given = cfg.save_freq != stock_default, cc.save_freq != 0
    if not stock_given:
        return
    if cont_given and cc.save_freq != cfg.save_freq:
        raise ContinualConfigError(
            f"--save_freq={cfg.save_freq} and --continual.save_freq={cc.save_freq} disagree: --save_freq is "
            "the stock name of --continual.save_freq (a checkpoint every N steps inside each task); pass one."
        )
    if cfg.save_freq < 0:
        raise ContinualConfigError(f"--save_freq={cfg.save_freq} must be >= 0 (0: checkpoints at task ends only).")
    cc.save_freq = int(cfg.save_freq)


def check_policy_for_strategy(cfg) -> None:
    """Strategies that need the policy's internals need an adapter for its type (and that adapter's
    dependencies): say so now, not at the first task boundary. Also resolves the miner's step-2 rule
    when it was left to the policy (``heldout`` for diffusion, ``top_share`` for the VLAs)."""
    from lerobot_anchors.adapters import DEFAULT_DISAGREEMENT_THRESHOLD, adapter_dependency_error

    cc = cfg.continual
    strategy = cc.strategy()
    policy_type = getattr(cfg.policy, "type", None)
    if strategy.needs_adapter:
        problem = adapter_dependency_error(policy_type)
        if problem:
            raise ContinualConfigError(
                f"--continual.sampler={strategy.name} needs a policy adapter for --policy.type={policy_type}: "
                f"{problem}. Samplers that work with any policy: none, fixed, random, joint."
            )
    if cc.miner.disagreement_threshold is None:
        cc.miner.disagreement_threshold = DEFAULT_DISAGREEMENT_THRESHOLD.get(policy_type, "heldout")
        cc.validate()  # the held-out episodes the resolved rule needs


PROG = "lerobot-continual-train"


@parser.wrap()
def continual_train(cfg: ContinualTrainPipelineConfig, accelerator=None):
    """The run under the package's one error contract (:func:`lerobot_anchors.exits.exit_contract`): 2 for
    flags and data refused before work, 1 for a run that failed, 128 + signal for a stop at a safe point;
    one line on stderr, the traceback with ``--debug`` (taken out of ``sys.argv`` before LeRobot parses it)."""
    from lerobot_anchors.exits import exit_contract
    from lerobot_anchors.train.loop import run_continual

    with exit_contract(PROG):
        resuming = prepare_config(cfg)
        return run_continual(cfg, accelerator=accelerator, resuming=resuming)
