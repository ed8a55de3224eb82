"""Every stock ``lerobot-train`` field, accounted for in a continual run.

A continual run parses LeRobot's own ``TrainPipelineConfig`` (plus the ``continual`` group), so every stock
flag is accepted by the parser. This module says, for each field of the installed LeRobot's
``TrainPipelineConfig`` and of its nested groups, what the continual trainer does with it:

``honoured``
    used as ``lerobot-train`` uses it;
``mapped``
    its meaning is carried by the continual trainer in another form (the note says which);
``inert``
    accepted and unused, and harmless: it cannot change what is trained or written (e.g. DataLoader
    worker knobs while no workers are used, Hub metadata of a push that is not made);
``refused``
    not implemented for continual runs: set away from its default it stops the run *before any data is
    read*, with a :class:`~lerobot_anchors.errors.ContinualConfigError` (exit code 2) that names the
    continual equivalent.

``tests/test_stock_fields.py`` walks the installed LeRobot's dataclasses and fails on any field this table
does not classify, so a new LeRobot release cannot add a silently ignored flag. The table covers 0.6.1 and
0.7.x: a path that the installed version lacks is simply never looked up.

The classification describes what ``lerobot_anchors.train`` does today; when the trainer implements a
flag, move its rule from ``refused`` to ``honoured`` here (and the test of that flag goes with it).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import types
import typing
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from lerobot_anchors.errors import ContinualConfigError

logger = logging.getLogger(__name__)

HONOURED, MAPPED, INERT, REFUSED = "honoured", "mapped", "inert", "refused"
STATUSES = (HONOURED, MAPPED, INERT, REFUSED)


@dataclasses.dataclass(frozen=True)
class CheckContext:
    """What a rule may look at besides the field's value."""

    cfg: Any
    camera_keys: tuple[str, ...] | None  # None: not known yet (the dataset metadata was not read)


# allowed(value, default, ctx) -> bool: whether a refused field's value is acceptable.
Allowed = Callable[[Any, Any, CheckContext], bool]


@dataclasses.dataclass(frozen=True)
class FieldRule:
    status: str
    # honoured: how it is used; mapped: to what; inert: why it is harmless; refused: what to use instead.
    note: str
    # The rule covers every field below this path (polymorphic groups such as ``policy.*``, ``env.*``,
    # or a refused optional group such as ``peft.*``).
    subtree: bool = False
    # Refused rules: which values pass. Default: the value equals the field's default.
    allowed: Allowed | None = None


def _h(note: str, subtree: bool = False) -> FieldRule:
    return FieldRule(HONOURED, note, subtree)


def _m(note: str, subtree: bool = False) -> FieldRule:
    return FieldRule(MAPPED, note, subtree)


def _i(note: str, subtree: bool = False) -> FieldRule:
    return FieldRule(INERT, note, subtree)


def _r(note: str, subtree: bool = False, allowed: Allowed | None = None) -> FieldRule:
    return FieldRule(REFUSED, note, subtree, allowed)


def _is_none(v, d, ctx) -> bool:
    return v is None


def _falsy(v, d, ctx) -> bool:
    return not v


def _steps_allowed(v, d, ctx) -> bool:
    # On --resume the value comes from the checkpoint, where the trainer itself wrote the total.
    return v == d or bool(getattr(ctx.cfg, "resume", False))


def _job_target_allowed(v, d, ctx) -> bool:
    return v in (None, "local")


_WORKERS = "data/loading.py BatchPrefetcher"
_CONT_EVAL = "the continual evaluation after every task (--continual.eval.*)"

#: Dotted field path (as on the command line, without ``--``) -> rule. Both LeRobot 0.6.1 and 0.7.x.
RULES: dict[str, FieldRule] = {
    # -- dataset ---------------------------------------------------------------------------------
    "dataset.repo_id": _h("the dataset holding the tasks (the first source with --continual.datasets)"),
    "dataset.repo_type": _r(
        "continual runs read map-style datasets (repo_type=dataset); buckets are streaming-only"
    ),
    "dataset.root": _h("local root of --dataset.repo_id"),
    "dataset.episodes": _h(
        "restricts the episodes of --dataset.repo_id the run uses, combined with --continual.tasks; each "
        "task's held-out episodes are the last of its selected episodes (--continual.datasets are used whole)"
    ),
    "dataset.exclude_episodes": _r(
        "choose tasks with --continual.tasks; --continual.heldout_episodes holds episodes out", allowed=_falsy
    ),
    "dataset.image_transforms": _h(
        "LeRobot's ImageTransforms on the camera frames of training batches (in-memory and streamed), per "
        "sample as LeRobotDataset does; not on mining encodes or held-out losses; per-step replay "
        "selections (MIR) are not augmented",
        subtree=True,
    ),
    "dataset.revision": _h("passed to every LeRobotDataset / metadata load"),
    "dataset.use_imagenet_stats": _h(
        "camera stats replaced by ImageNet's before the normaliser is built, as lerobot-train's make_dataset"
    ),
    "dataset.video_backend": _h("passed to LeRobotDataset (pyav when unset)"),
    "dataset.return_uint8": _i(
        "the continual trainer converts uint8 camera frames itself; the batches are the same either way"
    ),
    "dataset.depth_output_unit": _r("depth datasets are not supported by the continual trainer yet"),
    "dataset.streaming": _r(
        "a continual run indexes frames by task and needs a map-style dataset: drop --dataset.streaming "
        "(download the dataset, or pass --dataset.root)"
    ),
    **{
        f"dataset.streaming_{name}": _i("only read with --dataset.streaming=true, which is refused")
        for name in (
            # 0.6.1 / 0.7
            "buffer_size",
            "shuffle",
            "seed",
            # 0.7
            "episode_pool_size",
            "sampling_strategy",
            "prefetch_episodes",
            "byte_budget_gb",
            "decode_threads",
            "decoded_queue_size",
            "native_http_connections",
            "native_http_subranges",
            "sidecar_lock_timeout_s",
        )
    },
    "dataset.video_decoder_cache_size": _i(
        "a video-decoding cache size: speed only (the continual trainer decodes with LeRobot's default)"
    ),
    "dataset.storage_options": _r(
        "the continual trainer reads local or Hub-downloaded datasets; remote storage options are not "
        "passed on",
        allowed=_falsy,
    ),
    "dataset.subfolder": _r("the continual trainer reads the dataset root itself: pass --dataset.root=<dir>"),
    "dataset.eval_split": _r(
        "use --continual.heldout_episodes (episodes held out per task, scored in the held-out loss matrix)"
    ),
    # -- polymorphic groups ----------------------------------------------------------------------
    "env": _h(
        "the env the continual evaluation rolls out in after every task (built from its own fields)",
        subtree=True,
    ),
    "policy": _h("the policy make_policy builds from these fields (fresh, or --policy.path)", subtree=True),
    "policy.device": _h("the device of the run (cpu forces a CPU accelerator)"),
    "policy.pretrained_path": _h("continual training starts from these weights (--policy.path)"),
    "policy.use_amp": _h(
        "LeRobot 0.6.1: training autocast through the accelerator, as lerobot-train (compat.make_accelerator); "
        "LeRobot 0.7: as in a stock 0.7 run it does not set the training precision "
        "(--accelerator.mixed_precision does)"
    ),
    "policy.use_peft": _h(
        "as in lerobot-train: marks a PEFT policy (LeRobot 0.7 turns --policy.use_peft=true into the default "
        "--peft.* config; a LoRA checkpoint's adapter is loaded on top of its base policy)"
    ),
    "policy.push_to_hub": _h(
        "the final policy (the last task's checkpoint: weights or LoRA adapter, processors, config, model "
        "card) is published to --policy.repo_id when the last task is trained, local paths removed "
        "(train/hub.py)"
    ),
    "policy.repo_id": _h("the model repo of --policy.push_to_hub and --save_checkpoint_to_hub"),
    "policy.private": _h("visibility of the model repo created by a push"),
    "policy.tags": _h("tags of the published policy's model card"),
    "policy.license": _h("license of the published policy's model card"),
    "reward_model": _r(
        "continual runs train a policy (--policy.*), not a reward model", subtree=True, allowed=_is_none
    ),
    "optimizer": _h(
        "a fresh optimizer is built from these fields at the start of every task (the policy preset "
        "unless --use_policy_training_preset=false)",
        subtree=True,
    ),
    "scheduler": _m(
        "the schedule type and its other fields are used per task; num_warmup_steps becomes "
        "ceil(--continual.warmup_share x steps per task) and num_decay_steps the steps per task",
        subtree=True,
    ),
    "sample_weighting": _r("sample weighting (RA-BC) is not supported in continual runs", True, _is_none),
    "ema": _r("EMA weights are not supported by the continual trainer yet", True, _is_none),
    "peft": _h(
        "LoRA/PEFT continual fine-tuning: the policy from --policy.path is wrapped once with "
        "policy.wrap_with_peft(--peft.*), as lerobot-train does; every task trains the same adapter, the base "
        "weights stay frozen, each checkpoint holds the adapter (train/peft.py)",
        subtree=True,
    ),
    # -- run -------------------------------------------------------------------------------------
    "output_dir": _h("run directory: checkpoints/, continual/ (state, matrices, metrics, plots)"),
    "job_name": _h("run name for logs and experiment tracking"),
    "resume": _h("resume from <output_dir>/checkpoints/last, never redoing a finished task or evaluation"),
    "checkpoint_path": _h("set by LeRobot on --resume (the checkpoint resumed from)"),
    "seed": _h("initial weights, per-task RNG reseeding, batch order, buffer sampling"),
    "cudnn_deterministic": _r("the continual trainer does not set cuDNN flags yet"),
    "tf32": _r("the continual trainer leaves PyTorch's TF32 defaults; the flag is not applied yet"),
    "num_workers": _h(
        "DataLoader workers of the streamed path (--continual.in_memory=false), reading the known future "
        "batches ahead; processes decoding video datasets into the in-memory cache"
    ),
    "prefetch_factor": _h(f"passed to the streamed path's DataLoader ({_WORKERS})"),
    "persistent_workers": _h(f"passed to the streamed path's DataLoader ({_WORKERS})"),
    "dataloader_multiprocessing_context": _h(f"passed to the streamed path's DataLoader ({_WORKERS})"),
    "batch_size": _h("per-process batch size (replay and current-task frames together)"),
    "steps": _r(
        "the trainer sets the total to steps per task x number of tasks: use --continual.steps_per_task "
        "(or --continual.epochs_per_task)",
        allowed=_steps_allowed,
    ),
    "env_eval_freq": _r(f"a continual run evaluates every seen task after each task: see {_CONT_EVAL}"),
    "log_freq": _h("training metrics logged every N steps (0 disables)"),
    "eval_steps": _r("use --continual.eval.heldout_loss=true (held-out loss of every task after each task)"),
    "max_eval_samples": _r("the held-out loss uses up to 512 frames per task (--continual.eval.heldout_loss)"),
    "tolerance_s": _h("timestamp tolerance of the LeRobotDataset loads"),
    "save_checkpoint": _r(
        "a continual run always writes a checkpoint at each task end (resume depends on it)",
        allowed=lambda v, d, ctx: bool(v),
    ),
    "save_freq": _m(
        "--continual.save_freq=N: a checkpoint every N steps inside each task (step-exact resume), besides "
        "each task end; giving both with different values is an error"
    ),
    "checkpoint_format": _r("continual checkpoints are safetensors (unsharded runs only)"),
    "use_policy_training_preset": _h("optimizer and scheduler from the policy preset (see scheduler)"),
    "rename_map": _h("passed to make_policy"),
    "save_checkpoint_to_hub": _h(
        "every checkpoint the run writes (task ends and --save_freq ones) goes to checkpoints/<step>/ of "
        "--policy.repo_id with LeRobot's push_checkpoint_to_hub, local paths removed; a failed push is retried "
        "on --resume"
    ),
    # -- stock evaluation ------------------------------------------------------------------------
    "eval.n_episodes": _r("use --continual.eval.n_episodes"),
    "eval.batch_size": _r("use --continual.eval.batch_size"),
    "eval.use_async_envs": _r(f"{_CONT_EVAL} steps its envs in-process"),
    "eval.recording": _r(f"{_CONT_EVAL} does not record rollouts", allowed=_falsy),
    "eval.recording_repo_id": _r(f"{_CONT_EVAL} does not record rollouts", allowed=_is_none),
    "eval.recording_private": _i("only used with --eval.recording=true, which is refused"),
    "eval.max_episode_steps": _r(f"{_CONT_EVAL} runs each env's own episode length"),
    # -- experiment tracking (0.6.1: wandb, 0.7: trackio) -----------------------------------------
    "wandb.enable": _h("train metrics, per-task success and held-out losses go to W&B (LeRobot 0.6.1)"),
    "wandb.project": _h("W&B project"),
    "wandb.entity": _h("W&B entity"),
    "wandb.notes": _h("W&B run notes"),
    "wandb.run_id": _h("W&B run id (resume into a run)"),
    "wandb.mode": _h("W&B mode (online/offline/disabled)"),
    "wandb.add_tags": _h("the config as W&B tags"),
    "wandb.disable_artifact": _i("the continual trainer uploads no checkpoint artifacts"),
    "trackio.enable": _h("train metrics, per-task success and held-out losses go to Trackio (LeRobot 0.7)"),
    "trackio.project": _h("Trackio project"),
    "trackio.space_id": _h("Trackio Space to sync to"),
    "trackio.push_to_hub": _h("sync the Trackio run to a Space (false: local database only)"),
    "trackio.private": _h("privacy of a newly created Trackio Space"),
    "trackio.run_name": _h("Trackio run name (persisted, so --resume reattaches)"),
    "trackio.resume": _h("Trackio resume mode"),
    "trackio.capture_console": _h("console output stored with the Trackio run"),
    "trackio.disable_artifact": _i("the continual trainer uploads no checkpoint artifacts"),
    # -- HF Jobs ---------------------------------------------------------------------------------
    "job.target": _r("continual runs run locally; HF Jobs submission is not supported", False, _job_target_allowed),
    "job.image": _i("only used for an HF Jobs submission, which is refused"),
    "job.timeout": _i("only used for an HF Jobs submission, which is refused"),
    "job.detach": _i("only used for an HF Jobs submission, which is refused"),
    "job.tags": _i("only used for an HF Jobs submission, which is refused"),
    # -- LeRobot 0.7 distributed runtime ---------------------------------------------------------
    "parallelism.dp_replicate": _h("data-parallel replicas: one per torchrun process (DDP)"),
    "parallelism.dp_shard": _r("sharded (FSDP) continual runs are not supported; use DDP (torchrun)"),
    "parallelism.context_parallel": _r("context parallelism is not supported in continual runs", subtree=True),
    "parallelism.cfg_parallel": _r("classifier-free-guidance parallelism is not supported in continual runs"),
    # The trainer builds its accelerator with compat.make_accelerator, i.e. LeRobot 0.7's make_accelerator.
    "accelerator.mixed_precision": _h("training autocast (no/fp16/bf16) through the accelerator, as lerobot-train"),
    "accelerator.grad_scaler": _h("fp16 loss scaler settings (only read with mixed_precision=fp16)", True),
    "accelerator.ddp": _h("DDP settings of torchrun runs", subtree=True),
    "accelerator.init_process_group": _h("process-group settings of torchrun runs", subtree=True),
    "accelerator.gradient_accumulation": _r(
        "gradient accumulation is not supported by the continual trainer yet (its per-task schedule and "
        "--continual.steps_per_task count optimizer updates); use a larger --batch_size or more processes",
        subtree=True,
    ),
    "accelerator.fsdp": _i("only read by sharded (FSDP) runs, which are refused (--parallelism.dp_shard)", True),
    "accelerator.compile": _r("torch.compile is not applied by the continual trainer", subtree=True),
    "accelerator.activation_checkpointing": _r(
        "activation checkpointing is not applied by the continual trainer", subtree=True
    ),
}


# ----------------------------------------------------------------------------------------------------
# Walking the installed LeRobot's dataclasses
# ----------------------------------------------------------------------------------------------------


def _dataclass_of(tp) -> type | None:
    """The dataclass behind an annotation (``X``, ``X | None``), or None for leaves (incl. ``dict[str, X]``)."""
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return tp
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        found = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a) and isinstance(a, type)]
        if len(found) == 1:
            return found[0]
    return None


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - an unresolvable annotation: fall back to the raw one
        return {f.name: f.type for f in dataclasses.fields(cls)}


def iter_stock_fields(cls: type | None = None, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field, bool]]:
    """(dotted path, field, is_group) for every field of ``TrainPipelineConfig`` and its nested groups.

    Groups typed by a polymorphic base (``PreTrainedConfig``, ``EnvConfig``, ``OptimizerConfig`` ...) are
    walked through the base's own fields; their subclasses' fields are the policy's/env's own (covered by
    the group's subtree rule).
    """
    if cls is None:
        from lerobot.configs.train import TrainPipelineConfig

        cls = TrainPipelineConfig
    for f in dataclasses.fields(cls):
        path = prefix + f.name
        sub = _dataclass_of(_hints(cls).get(f.name, f.type))
        yield path, f, sub is not None
        if sub is not None:
            yield from iter_stock_fields(sub, path + ".")


def rule_for(path: str) -> tuple[str, FieldRule] | None:
    """The rule that classifies ``path``: its own, else the nearest ancestor's subtree rule."""
    if path in RULES:
        return path, RULES[path]
    parts = path.split(".")
    for i in range(len(parts) - 1, 0, -1):
        anc = ".".join(parts[:i])
        rule = RULES.get(anc)
        if rule is not None and rule.subtree:
            return anc, rule
    return None


def unclassified_fields() -> list[str]:
    """Leaf fields of the installed ``TrainPipelineConfig`` that no rule classifies (should be empty)."""
    out = []
    for path, _f, is_group in iter_stock_fields():
        if rule_for(path) is None and not is_group:
            out.append(path)
    return out


def classification_table() -> list[tuple[str, str, str]]:
    """(path, status, note) for every field of the installed LeRobot, for docs and ``--help`` texts."""
    rows = []
    for path, _f, _is_group in iter_stock_fields():
        found = rule_for(path)
        if found is None:
            continue
        where, rule = found
        if where == path or not any(r[0] == where for r in rows):
            rows.append((where, rule.status, rule.note))
    return rows


# ----------------------------------------------------------------------------------------------------
# The check
# ----------------------------------------------------------------------------------------------------

_MISSING = object()


def _default_instance(obj) -> Any:
    """A default-constructed instance of ``obj``'s dataclass (required fields copied from ``obj``).

    Defaults are read from an instance, not from ``Field.default``, because ``__post_init__`` may derive
    them (``EvalConfig.batch_size=0`` becomes an automatic size).
    """
    cls = type(obj)
    required = {
        f.name: getattr(obj, f.name)
        for f in dataclasses.fields(cls)
        if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    try:
        return cls(**required)
    except Exception:  # noqa: BLE001 - a class that cannot be default-built: fall back to field defaults
        return None


def _field_default(parent, f: dataclasses.Field, default_parent) -> Any:
    if default_parent is not None:
        return getattr(default_parent, f.name, _MISSING)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return _MISSING


def _cli_paths(argv: Sequence[str]) -> set[str]:
    """Dotted paths given on the command line (``--a.b=1`` / ``--a.b 1``), for --resume."""
    out = set()
    for tok in argv:
        if tok.startswith("--") and len(tok) > 2:
            out.add(tok[2:].split("=", 1)[0])
    return out


def _explicit(path: str, given: set[str]) -> bool:
    return any(g == path or g.startswith(path + ".") or path.startswith(g + ".") for g in given)


def _walk_values(obj, prefix: str = "") -> Iterator[tuple[str, Any, Any]]:
    """(path, value, default) for the fields of a config instance, recursing into nested config groups."""
    default_obj = _default_instance(obj)
    for f in dataclasses.fields(obj):
        path = prefix + f.name
        value = getattr(obj, f.name, _MISSING)
        default = _field_default(obj, f, default_obj)
        yield path, value, default
        if value is not None and dataclasses.is_dataclass(value) and not isinstance(value, type):
            found = rule_for(path)
            if found is not None and found[1].subtree and found[1].status != REFUSED:
                # honoured/mapped polymorphic groups: only their explicitly listed children matter
                listed = {c.rpartition(".")[2] for c in RULES if c.rpartition(".")[0] == path}
                default_value = _default_instance(value)
                for cf in dataclasses.fields(value):
                    if cf.name in listed:
                        yield f"{path}.{cf.name}", getattr(value, cf.name), _field_default(value, cf, default_value)
                continue
            yield from _walk_values(value, path + ".")


def check_stock_fields(
    cfg,
    *,
    camera_keys: Iterable[str] | None = None,
    argv: Sequence[str] | None = None,
) -> None:
    """Raise :class:`ContinualConfigError` when ``cfg`` sets a stock field a continual run does not honour.

    Call it after ``cfg.validate()`` (which resolves ``--policy.path`` / ``--config_path``) and before any
    dataset is read. Rules that depend on the dataset (``--dataset.use_imagenet_stats`` with cameras) are
    checked only when ``camera_keys`` (the dataset metadata's ``camera_keys``) is given.

    A refused field passes when it holds its default. On ``--resume`` the config comes from the checkpoint
    (where the trainer itself wrote some fields, e.g. ``steps``, and LeRobot 0.7 the resolved topology), so
    only the flags given on the command line (``argv``, default ``sys.argv``) are checked. ``mapped``
    fields set away from their default log what replaces them. All problems are reported at once.
    """
    import sys

    ctx = CheckContext(cfg, tuple(camera_keys) if camera_keys is not None else None)
    given = _cli_paths(sys.argv[1:] if argv is None else argv) if getattr(cfg, "resume", False) else None
    problems: list[str] = []
    reported: set[str] = set()
    for path, value, default in _walk_values(cfg):
        if path == "continual" or path.startswith("continual."):
            continue
        found = rule_for(path)
        if found is None:
            continue
        where, rule = found
        if rule.status not in (REFUSED, MAPPED):
            continue
        if given is not None and not _explicit(path, given):
            continue
        if rule.subtree and where != path:
            continue  # a subtree rule is judged once, on the group's own value
        if rule.status == MAPPED:
            if default is not _MISSING and value != default and not rule.subtree:
                logger.warning("--%s=%r is mapped in a continual run: %s", path, value, rule.note)
            continue
        ok = rule.allowed(value, default, ctx) if rule.allowed else (default is _MISSING or value == default)
        if not ok and where not in reported:
            reported.add(where)
            flag = f"--{path}.*" if dataclasses.is_dataclass(value) else f"--{path}={value!r}"
            problems.append(f"{flag} is not supported by a continual run: {rule.note}.")
    if problems:
        raise ContinualConfigError(
            "\n".join(problems) + "\n(What a continual run does with each stock flag: docs/install.md.)"
        )
