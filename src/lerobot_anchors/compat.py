"""The one place where LeRobot version differences are handled.

Every function here adapts by *feature detection* (does the function take this argument, does this module
exist), not by comparing version strings, so a patch release that back-ports a change needs no edit. Each
shim names the version whose change it absorbs, so it can be dropped once that version is the minimum.

The trainer never imports ``lerobot.common.train_utils`` / ``lerobot.utils.logging_utils`` /
``lerobot.common.wandb_utils`` / ``lerobot.common.trackio_utils`` / ``lerobot.distributed`` directly: it
calls these functions, which exist with the same names and keyword signatures on every supported LeRobot
(0.6.1 and 0.7.x). ``tests/test_compat.py`` runs against whichever LeRobot is installed; ``.ci/run`` runs
it once per supported version.

Sections: accelerator, checkpoints (save / resume / step), metrics and experiment tracking, and the two
env differences (where ``metaworld_config.json`` lives, how ``make_env`` builds a plugin env) at the end.
Fixes for the simulators themselves (MuJoCo, gymnasium-robotics, MetaWorld) are not LeRobot differences:
they are in ``lerobot_anchors.envs.sim_fixes``, beside the envs that use them.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import logging
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: The oldest and the newest LeRobot release this plugin is tested against (``.ci/run`` runs both).
SUPPORTED_LEROBOT = ("0.6.1", "0.7.1")


def lerobot_version() -> str:
    """The installed LeRobot's version string (for messages and logs only: never branch on it)."""
    import lerobot

    return getattr(lerobot, "__version__", "unknown")


def _accepts(fn, name: str) -> bool:
    """Whether callable ``fn`` takes a parameter called ``name`` (the feature test used throughout)."""
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


# ----------------------------------------------------------------------------------------------------
# Accelerator
# ----------------------------------------------------------------------------------------------------


def make_accelerator(cfg):
    """The run's ``accelerate.Accelerator``, built exactly as stock ``lerobot-train`` builds it for ``cfg``.

    * LeRobot >= 0.7 (``lerobot.distributed.make_accelerator`` exists): delegate to it. It resolves
      ``cfg.parallelism`` against the launched world size (in place) and builds from ``cfg.accelerator``,
      so ``--accelerator.mixed_precision`` / ``--accelerator.gradient_accumulation.steps`` /
      ``--accelerator.ddp.*`` are honoured as in a stock run. It raises if ``ACCELERATE_USE_FSDP`` or
      ``ACCELERATE_GRADIENT_ACCUMULATION_STEPS`` is set in the environment (launch with ``torchrun``).
    * LeRobot 0.6.1: built by hand the way its ``train()`` does (DDP with ``find_unused_parameters``,
      scheduler not stepped by accelerate, CPU forced by ``--policy.device=cpu``, mixed precision from
      ``policy.dtype`` or else ``policy.use_amp``).
    """
    try:
        from lerobot.distributed import make_accelerator as _make  # LeRobot >= 0.7
    except ImportError:
        _make = None
    if _make is not None:
        return _make(cfg)

    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    trainable = cfg.trainable_config if hasattr(cfg, "trainable_config") else cfg.policy
    return Accelerator(
        step_scheduler_with_optimizer=False,
        mixed_precision=_mixed_precision_061(trainable),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        cpu=trainable.device == "cpu",
    )


def _mixed_precision_061(policy_cfg) -> str | None:
    """LeRobot 0.6.1's ``train()``: autocast from ``policy.dtype`` (pi0-style str), else from ``use_amp``."""
    import torch

    if hasattr(policy_cfg, "dtype"):
        return {"bfloat16": "bf16", "float16": "fp16", "float32": "no"}.get(
            getattr(policy_cfg, "dtype", None)
        )
    if getattr(policy_cfg, "use_amp", False):
        autocast = torch.get_autocast_dtype(torch.device(policy_cfg.device or "cpu").type)
        return {torch.bfloat16: "bf16", torch.float16: "fp16"}[autocast]
    return None


# ----------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------


def save_checkpoint(
    checkpoint_dir: Path,
    *,
    step: int,
    cfg,
    policy,
    optimizer,
    scheduler,
    preprocessor,
    postprocessor,
    accelerator,
    ema=None,
) -> None:
    """LeRobot's ``save_checkpoint`` into ``checkpoint_dir``. Call it on EVERY rank, with the same arguments.

    * LeRobot >= 0.7 (``save_checkpoint`` takes ``accelerator=``): a collective. Every rank calls it; it
      gates the rank-0 writes itself, records ``dp_world_size`` / grad accumulation / precision in
      ``training_step.json``, writes the PEFT adapter for ``--peft.*`` runs and EMA weights with ``ema``.
    * LeRobot 0.6.1 (``num_processes=`` / ``batch_size=``): only the main process writes; other ranks
      return at once. ``ema`` is refused (0.6.1 has no EMA).

    The caller adds its own files (``continual_state.json``) and moves ``last`` on the main process after
    this returns, then synchronises the ranks.
    """
    from lerobot.common.train_utils import save_checkpoint as _save

    kwargs = dict(
        checkpoint_dir=Path(checkpoint_dir),
        step=step,
        cfg=cfg,
        policy=policy,
        optimizer=optimizer,
        scheduler=scheduler,
        preprocessor=preprocessor,
        postprocessor=postprocessor,
    )
    if _accepts(_save, "accelerator"):  # LeRobot >= 0.7: collective
        kwargs["accelerator"] = accelerator
        if ema is not None:
            kwargs["ema"] = ema
        _save(**kwargs)
        return
    if ema is not None:
        raise ValueError(f"EMA checkpoints need LeRobot >= 0.7 (installed: {lerobot_version()}).")
    if accelerator is not None and not accelerator.is_main_process:
        return
    _save(
        **kwargs,
        num_processes=accelerator.num_processes if accelerator is not None else 1,
        batch_size=cfg.batch_size,
    )


def checkpoint_step(checkpoint_dir: Path) -> int:
    """The training step a LeRobot checkpoint was written at (``training_state/training_step.json``).

    Same file on 0.6.1 (``{step, num_processes, batch_size}``) and 0.7 (``{step, dp_world_size, ...}``);
    read through ``load_training_metadata`` (0.7) or ``load_training_step`` (0.6.1) when present, so a
    future format change in LeRobot is picked up here.
    """
    from lerobot.common import train_utils
    from lerobot.utils.constants import TRAINING_STATE_DIR, TRAINING_STEP

    state_dir = Path(checkpoint_dir) / TRAINING_STATE_DIR
    if hasattr(train_utils, "load_training_metadata"):  # LeRobot >= 0.7
        return int(train_utils.load_training_metadata(state_dir)["step"])
    if hasattr(train_utils, "load_training_step"):  # LeRobot 0.6.1
        return int(train_utils.load_training_step(state_dir))
    return int(json.loads((state_dir / TRAINING_STEP).read_text())["step"])


def load_training_state(
    checkpoint_dir: Path, optimizer, scheduler, *, accelerator=None
) -> tuple[int, Any, Any]:
    """(step, optimizer, scheduler) restored from ``checkpoint_dir``, RNG state included.

    Call it *before* ``accelerator.prepare`` (as LeRobot 0.6.1's ``load_training_state`` was used).
    LeRobot 0.7 removed ``load_training_state``; its parts (``load_rng_state``, ``load_optimizer_state``,
    ``load_scheduler_state`` and the step file) exist unchanged in 0.6.1 and 0.7, so both versions take this
    one path, in 0.6.1's order: RNG, step, optimizer, scheduler. With ``accelerator`` given and an fp16
    loss scaler on it (0.7's ``--accelerator.mixed_precision=fp16``), the saved scaler state is restored too.
    """
    from lerobot.optim import load_optimizer_state, load_scheduler_state
    from lerobot.utils.constants import TRAINING_STATE_DIR
    from lerobot.utils.random_utils import load_rng_state

    state_dir = Path(checkpoint_dir) / TRAINING_STATE_DIR
    if not state_dir.is_dir():
        raise NotADirectoryError(
            f"{state_dir} does not exist: {checkpoint_dir} is not a LeRobot training checkpoint."
        )
    load_rng_state(state_dir)
    step = checkpoint_step(checkpoint_dir)
    optimizer = load_optimizer_state(optimizer, state_dir)
    if scheduler is not None:
        scheduler = load_scheduler_state(scheduler, state_dir)
    scaler = getattr(accelerator, "scaler", None)
    if scaler is not None:
        import lerobot.optim as optim

        loader = getattr(optim, "load_scaler_state", None)  # LeRobot >= 0.7; warns itself when absent
        if loader is not None:
            loader(scaler, state_dir)
    return step, optimizer, scheduler


def push_checkpoint_to_hub(checkpoint_dir: Path, repo_id: str, *, private: bool | None = None) -> None:
    """LeRobot's ``push_checkpoint_to_hub`` (``--save_checkpoint_to_hub``): ``checkpoint_dir`` goes to
    ``checkpoints/<name>/`` of model repo ``repo_id`` (created if missing), the commit tagged ``<name>``.
    Same function and signature on 0.6.1 and 0.7.x."""
    from lerobot.common.train_utils import push_checkpoint_to_hub as _push

    _push(Path(checkpoint_dir), repo_id, private=private)


def policy_model_card(policy, cfg, dataset_meta=None):
    """The model card stock ``lerobot-train`` publishes with a policy (``policy`` is the LeRobot policy, not a
    PEFT wrapper).

    * LeRobot >= 0.7: the free function ``lerobot.common.train_utils.generate_model_card(model_cfg, cfg=,
      dataset_meta=)`` (a local ``pretrained_path`` gives no ``base_model``).
    * LeRobot 0.6.1: the method ``PreTrainedPolicy.generate_model_card(dataset_repo_id, model_type, license,
      tags, cfg=, dataset_meta=)``.
    """
    from lerobot.common import train_utils

    pc = policy.config
    if hasattr(train_utils, "generate_model_card"):  # LeRobot >= 0.7
        return train_utils.generate_model_card(pc, cfg=cfg, dataset_meta=dataset_meta)
    return policy.generate_model_card(
        cfg.dataset.repo_id, pc.type, pc.license, pc.tags, cfg=cfg, dataset_meta=dataset_meta
    )


# ----------------------------------------------------------------------------------------------------
# Metrics and experiment tracking
# ----------------------------------------------------------------------------------------------------


def metrics_tracker(
    batch_size: int, num_frames: int, num_episodes: int, metrics: dict, *, initial_step, accelerator
):
    """LeRobot's ``MetricsTracker`` for a run on ``accelerator``.

    LeRobot 0.6.1 takes ``accelerator=`` (and reduces across ranks through it); 0.7 removed that argument
    for ``dp_world_size=`` (the number of data-parallel workers, which for the DDP runs this trainer makes is
    the number of processes) and reduces through ``torch.distributed`` itself.
    """
    from lerobot.utils.logging_utils import MetricsTracker

    kwargs: dict[str, Any] = {"initial_step": initial_step}
    if _accepts(MetricsTracker.__init__, "accelerator"):  # LeRobot 0.6.1
        kwargs["accelerator"] = accelerator
    elif _accepts(MetricsTracker.__init__, "dp_world_size"):  # LeRobot >= 0.7
        kwargs["dp_world_size"] = getattr(accelerator, "num_processes", 1) if accelerator is not None else 1
    return MetricsTracker(batch_size, num_frames, num_episodes, metrics, **kwargs)


def tracking_flag_prefix(cfg=None) -> str:
    """The stock flag group of experiment tracking on this LeRobot: ``wandb`` (0.6.1) or ``trackio`` (0.7)."""
    if cfg is not None:
        return "wandb" if hasattr(cfg, "wandb") else "trackio"
    from lerobot.configs.train import TrainPipelineConfig

    names = {f.name for f in dataclasses.fields(TrainPipelineConfig)}
    return "wandb" if "wandb" in names else "trackio"


def make_experiment_logger(cfg):
    """The experiment tracker stock ``lerobot-train`` would open for ``cfg``, or None when tracking is off.

    * LeRobot 0.6.1 (``cfg.wandb`` exists): ``WandBLogger`` when ``--wandb.enable=true`` and a project is
      set (off by default).
    * LeRobot 0.7 (``cfg.wandb`` is gone): ``make_trackio_logger(cfg)``, i.e. a ``TrackioLogger`` unless
      ``--trackio.enable=false`` (ON by default, as in a stock 0.7 run; offline it logs to the local
      Trackio database and warns).

    Call it on the main process only. The returned object has ``log_dict(d, step, mode)`` (``mode`` is
    ``"train"`` or ``"eval"``) and ``log_policy(checkpoint_dir)``; close it with
    :func:`finish_experiment_logger`, log figures with :func:`log_experiment_images`.
    """
    wandb_cfg = getattr(cfg, "wandb", None)
    if wandb_cfg is not None:  # LeRobot 0.6.1
        if wandb_cfg.enable and wandb_cfg.project:
            from lerobot.common.wandb_utils import WandBLogger

            return WandBLogger(cfg)
        return None
    if getattr(cfg, "trackio", None) is not None:  # LeRobot >= 0.7
        from lerobot.common.trackio_utils import make_trackio_logger

        return make_trackio_logger(cfg)
    return None


def _tracking_module(tracker):
    """The ``wandb`` or ``trackio`` module behind a LeRobot logger (both have ``log`` and ``Image``)."""
    lib = getattr(tracker, "_wandb", None)  # WandBLogger keeps the imported wandb module
    if lib is not None:
        return lib
    import trackio

    return trackio


def log_experiment_images(tracker, images: dict[str, Path], step: int, mode: str = "eval") -> None:
    """Log image files (plots) as ``<mode>/<name>`` on the run of ``tracker`` (a no-op for None).

    LeRobot's loggers only wrap scalars and videos, so this goes to the library itself: ``wandb.Image`` on
    0.6.1, ``trackio.Image`` on 0.7. Missing files are skipped (a plot that failed must not stop a run).
    """
    if tracker is None:
        return
    lib = _tracking_module(tracker)
    payload = {
        f"{mode}/{name}": lib.Image(str(path)) for name, path in images.items() if Path(path).is_file()
    }
    if payload:
        lib.log(payload, step=step)


def finish_experiment_logger(tracker) -> None:
    """Flush and close the run of ``tracker`` (a no-op for None). 0.7's ``TrackioLogger.finish()``; 0.6.1's
    ``WandBLogger`` has no ``finish``, so ``wandb.finish()``."""
    if tracker is None:
        return
    if hasattr(tracker, "finish"):
        tracker.finish()
        return
    lib = getattr(tracker, "_wandb", None)
    if lib is not None:
        lib.finish()


# ----------------------------------------------------------------------------------------------------
# Envs: where LeRobot keeps its MetaWorld task list, and how its ``make_env`` builds a plugin env
# ----------------------------------------------------------------------------------------------------
# (The simulator fixes themselves, for MuJoCo / gymnasium-robotics / MetaWorld, are not LeRobot version
# differences: they live beside the envs that need them, in ``lerobot_anchors.envs.sim_fixes``.)


def lerobot_metaworld_config_path() -> Path:
    """LeRobot's ``metaworld_config.json`` (the MT50 task list and descriptions), found without importing
    LeRobot's MetaWorld module (which imports MetaWorld): ``lerobot/envs/`` on 0.6, ``lerobot/sim/integrations/``
    on 0.7."""
    import importlib.util

    spec = importlib.util.find_spec("lerobot")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("LeRobot is not installed", name="lerobot")
    root = Path(spec.origin).parent
    candidates = [
        root / "envs" / "metaworld_config.json",
        root / "sim" / "integrations" / "metaworld_config.json",
    ]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"LeRobot {lerobot_version()} ships no metaworld_config.json; looked at {[str(p) for p in candidates]}."
    )


@functools.cache
def make_env_uses_sim_settings() -> bool:
    """Whether the installed LeRobot's ``make_env`` builds envs from ``EnvConfig.sim_settings()`` (0.7) rather
    than calling ``EnvConfig.create_envs()`` (0.6.1). On 0.7 it refuses a config that overrides
    ``create_envs``, so the plugin's env types define it only where this is False."""
    from lerobot.envs.configs import EnvConfig

    return hasattr(EnvConfig, "sim_settings")
