"""LoRA / PEFT continual fine-tuning (``--peft.*``), wrapped the way stock ``lerobot-train`` wraps it.

Stock ``lerobot-train`` (0.6.1 and 0.7.x alike) builds the policy with ``make_policy`` and, when
``cfg.peft`` is set, calls ``policy.wrap_with_peft(peft_cli_overrides=dataclasses.asdict(cfg.peft))``
unless ``make_policy`` already returned a ``PeftModel`` (a resumed run: LeRobot loads the adapter of the
checkpoint on top of the base policy named in its ``adapter_config.json``). :func:`wrap_policy` does
exactly that, once, for the whole continual run: every task trains the same adapter, the base weights stay
frozen, and each checkpoint's ``pretrained_model/`` holds the adapter (``adapter_model.safetensors`` +
``adapter_config.json``) instead of ``model.safetensors`` (LeRobot's ``save_checkpoint`` does that for a
``PeftModel`` with ``cfg.peft`` set; ``lerobot-eval --policy.path=`` loads it).

The rest of the trainer (mining adapters, evaluation, held-out losses) works on the *base* policy object
with the LoRA layers injected and active (:func:`base_policy`): a ``PeftModel`` is not a
``DiffusionPolicy``, but its base model is, and it computes what the wrapper computes.

Checked before any data is read (:func:`check_peft_config`): the ``peft`` package (the plugin's ``[peft]``
extra), a pretrained policy to adapt (``--policy.path``, as LeRobot requires), and target modules for a
policy type that has no LeRobot default (``--peft.target_modules``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
from pathlib import Path
from typing import Any

from lerobot_anchors.errors import ContinualConfigError

logger = logging.getLogger(__name__)

ADAPTER_WEIGHTS = "adapter_model.safetensors"
ADAPTER_CONFIG = "adapter_config.json"


class MissingPeftError(ContinualConfigError):
    """``--peft.*`` without the ``peft`` package: stops before any work with the install command."""


def peft_requested(cfg) -> bool:
    """Whether the run asks for PEFT (``--peft.*``, or ``--policy.use_peft=true`` which 0.7 normalises)."""
    return getattr(cfg, "peft", None) is not None


def check_peft_config(cfg) -> None:
    """Refuse a ``--peft.*`` run that LeRobot would only refuse after the data and weights are loaded."""
    if not peft_requested(cfg):
        return
    from lerobot_anchors.envs.extras import install_command

    if importlib.util.find_spec("peft") is None:
        raise MissingPeftError(
            f"--peft.method_type={cfg.peft.method_type} needs the `peft` package, which is not installed. "
            f"Install it with: {install_command('peft')}"
        )
    if not getattr(cfg.policy, "pretrained_path", None):
        raise ContinualConfigError(
            "--peft.* adapts a pretrained policy (LeRobot does not train a LoRA adapter from scratch): pass "
            "--policy.path=<a pretrained policy folder or Hub repo>, or drop --peft.* for full fine-tuning."
        )
    if cfg.peft.target_modules is None and not _has_default_targets(cfg.policy.type):
        raise ContinualConfigError(
            f"--peft.*: LeRobot has no default LoRA target modules for --policy.type={cfg.policy.type}; pass "
            "--peft.target_modules=all-linear (or a list of module-name suffixes / a regular expression)."
        )


def _has_default_targets(policy_type: str) -> bool:
    """Whether LeRobot's policy class of ``policy_type`` overrides ``_get_default_peft_targets``."""
    from lerobot.policies.factory import get_policy_class
    from lerobot.policies.pretrained import PreTrainedPolicy

    try:
        cls = get_policy_class(policy_type)
    except Exception:  # noqa: BLE001 - an unknown type is make_policy's error to report
        return True
    return cls._get_default_peft_targets is not PreTrainedPolicy._get_default_peft_targets


def wrap_policy(cfg, policy):
    """``policy`` wrapped with the configured PEFT adapter, as stock ``lerobot-train`` wraps it.

    A no-op without ``--peft.*``. A policy that ``make_policy`` already loaded as a ``PeftModel`` (resume
    from a LoRA checkpoint) is kept, adapter and all.
    """
    if not peft_requested(cfg):
        return policy
    check_peft_config(cfg)
    from peft import PeftModel

    if isinstance(policy, PeftModel):
        logger.info("PEFT adapter already loaded from %s; not wrapping again", cfg.policy.pretrained_path)
        return policy
    wrapped = policy.wrap_with_peft(peft_cli_overrides=dataclasses.asdict(cfg.peft))
    trainable = sum(p.numel() for p in wrapped.parameters() if p.requires_grad)
    total = sum(p.numel() for p in wrapped.parameters())
    logger.info("PEFT %s: %d of %d parameters trainable", cfg.peft.method_type, trainable, total)
    return wrapped


def is_peft_model(model) -> bool:
    """Whether ``model`` is a ``peft.PeftModel`` (False when peft is not installed)."""
    if importlib.util.find_spec("peft") is None:
        return False
    from peft import PeftModel

    return isinstance(model, PeftModel)


def base_policy(model):
    """The LeRobot policy inside a ``PeftModel`` (LoRA layers injected and active), else ``model``."""
    return model.get_base_model() if is_peft_model(model) else model


def has_adapter(pretrained_dir: Path) -> bool:
    """Whether a checkpoint's ``pretrained_model/`` holds a PEFT adapter instead of full weights."""
    return (Path(pretrained_dir) / ADAPTER_WEIGHTS).is_file()


def load_adapter_weights(model, pretrained_dir: Path) -> None:
    """Load a checkpoint's adapter weights into the (already wrapped) ``PeftModel`` ``model``."""
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    if not is_peft_model(model):
        raise ContinualConfigError(
            f"{pretrained_dir} holds a PEFT adapter ({ADAPTER_WEIGHTS}) but this run is not a --peft.* run; "
            "resume with the run's own flags (its --peft.* settings are in the checkpoint's train_config.json)."
        )
    result = set_peft_model_state_dict(model, load_file(str(Path(pretrained_dir) / ADAPTER_WEIGHTS)))
    unexpected: Any = getattr(result, "unexpected_keys", [])
    if unexpected:
        raise RuntimeError(f"adapter {pretrained_dir} has unexpected weights {list(unexpected)[:5]}")
