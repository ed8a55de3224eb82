"""Replay buffers and mixed batches for your own training loop (openpi-style scripts, custom accelerate loops).

The continual trainer (``lerobot-train --continual.*``) owns the whole loop. If you have your own, this
module gives you its two ingredients and nothing else:

1. **the buffer** of a task boundary, built by any registered strategy (``anchor`` mines Memory Anchors
   through the policy's adapter with the policy *as you pass it*, i.e. pi^{n-1});
2. **the batches**: a ``torch.utils.data.DataLoader`` (or the batch sampler alone) whose batches mix the
   current task's frames with replay frames, as LeRobot's own dataset items (delta-timestamp windows,
   ``*_is_pad`` masks; collated like ``lerobot-train``'s loader, not yet preprocessed).

It runs the trainer's own functions (task splits from :mod:`lerobot_anchors.train.sources`, the training
data from :func:`lerobot_anchors.data.loading.build_training_data`: camera videos decoded once into the
video cache, the same statistics and image transforms; mining from :mod:`lerobot_anchors.train.mining`,
buffers from :mod:`lerobot_anchors.train.buffers`, the :class:`~lerobot_anchors.samplers.ReplayBatchSampler`), so for the same datasets, policy weights, flags and
seed it builds the same manifests and the same batches as the CLI (``tests/test_own_data.py`` checks it
against a ``lerobot-train`` run). Per-task outputs (manifest, mining report, latent PCA) are written in the
CLI's layout under ``output_dir/continual/tasks/<NN>_<slug>/``, so ``lerobot-anchors-buffer
--action=export --manifest=...`` can share them.

Example (see ``examples/own_loop.py`` for a runnable one)::

    from lerobot_anchors.api import ContinualReplay

    replay = ContinualReplay(
        "outputs/pretrained_model",  # a policy trained on the past tasks, or a PreTrainedPolicy
        ["me/kitchen@data/kitchen"],  # LeRobotDatasets or 'repo_id@root'; tasks in any of them
        tasks=["pick the cup", "open the drawer"],  # the training order (default: the dataset's)
        sampler="anchor", budget=0.05, seed=0, output_dir="outputs/own_loop",
    )
    for n, task in enumerate(replay.order):
        manifest = replay.build_buffer(n)  # boundary n: the past is tasks 0..n-1, mined with the policy now
        for batch in replay.dataloader(n, batch_size=64, num_batches=1000):
            loss, _ = replay.policy.forward(replay.preprocess(batch))
            ...  # your backward / optimizer step

Bad arguments raise :class:`~lerobot_anchors.errors.ContinualConfigError` (or ``ValueError``) before any
frame is read; messages name the equivalent ``--continual.*`` flag, since the rules are the CLI's.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from lerobot_anchors.errors import ContinualConfigError

logger = logging.getLogger(__name__)

__all__ = ["ContinualReplay", "continual_config", "load_policy", "option_names"]

DatasetLike = Any  # a LeRobotDataset, or "repo_id" / "repo_id@root"


@dataclasses.dataclass(frozen=True)
class _DatasetSpec:
    """One ``datasets`` entry: where it lives and its metadata (the object itself when one was passed)."""

    repo_id: str
    root: Path | None
    revision: str | None
    meta: Any
    dataset: Any = None


def _with_fields(defaults: Any, values: Mapping[str, Any] | None, what: str) -> Any:
    """A copy of the dataclass ``defaults`` with ``values`` set: what draccus does with
    ``--continual.miner.*`` / ``--continual.<sampler>.*``; the values are checked by the config's own
    ``validate`` afterwards. Unknown names are refused with the known ones."""
    if not values:
        return dataclasses.replace(defaults)
    known = [f.name for f in dataclasses.fields(defaults)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ContinualConfigError(
            f"{what} has no option(s) {unknown}; its options are {sorted(known) or 'none'}."
        )
    return dataclasses.replace(defaults, **dict(values))


# ── the options: ContinualConfig's own fields, by name ───────────────────────────────────────────
#
# ContinualReplay takes every ``--continual.<field>`` of :class:`~lerobot_anchors.config.ContinualConfig`
# as a keyword of the same name (a group such as ``miner`` / ``buffer`` / ``anchor`` as a dict of its
# fields or as its dataclass), with the config's defaults: a new field is an option here without a line in
# this module. The three tables below are everything the API says about the config on its own.

# Keywords that are not field names, kept because the API documented them first: keyword -> the field it
# sets ("<sampler>": the option group of the chosen strategy, --continual.<sampler>.*).
KEYWORD_FIELDS: dict[str, str] = {"budget": "buffer.budget", "unit": "buffer.unit", "options": "<sampler>"}

# Where the API's default is not the CLI's: --continual.sampler defaults to none (sequential fine-tuning,
# nothing to replay), while an object made to build replay buffers builds the paper's.
API_DEFAULTS: dict[str, Any] = {"sampler": "anchor"}

# Fields the API has no use for because your loop owns what they control: refused with what to do instead,
# so nothing passed is silently ignored.
LOOP_FIELDS: dict[str, str] = {
    "steps_per_task": "your loop sets each task's length (dataloader(n, num_batches=...))",
    "epochs_per_task": "your loop sets each task's length (dataloader(n, num_batches=...))",
    "warmup_share": "your loop owns the optimizer and its learning-rate schedule",
    "save_freq": "your loop saves checkpoints (save_checkpoint(path))",
    "eval": "nothing is rolled out in a simulator here; heldout_losses() gives the held-out loss matrix",
}

# Fields that have an argument of their own: field -> the argument (``datasets`` holds --dataset.repo_id
# and --continual.datasets at once).
ARGUMENT_FIELDS: dict[str, str] = {"datasets": "datasets"}


def _field_default(f: dataclasses.Field) -> Any:
    """The dataclass field's default (a fresh one for a ``default_factory``)."""
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return f.default


def option_names() -> list[str]:
    """Every keyword option of :class:`ContinualReplay` that :func:`continual_config` takes: the
    ``ContinualConfig`` fields and today's other names (:data:`KEYWORD_FIELDS`)."""
    from lerobot_anchors.config import ContinualConfig

    fields = [f.name for f in dataclasses.fields(ContinualConfig) if f.name not in ARGUMENT_FIELDS]
    return sorted({*fields, *KEYWORD_FIELDS})


def _group(name: str, default: Any, value: Any) -> Any:
    """A nested config group from ``None`` (its defaults), its dataclass (copied: resolving defaults later
    must not change the caller's) or a dict of its fields (unknown fields refused)."""
    if value is None:
        return default
    if isinstance(value, type(default)):
        return dataclasses.replace(value)
    if isinstance(value, Mapping):
        return _with_fields(default, value, name)
    raise ContinualConfigError(
        f"{name}= must be a dict of --continual.{name}.* fields or a {type(default).__name__}, got "
        f"{type(value).__name__}."
    )


def continual_config(**options: Any) -> Any:
    """The :class:`~lerobot_anchors.config.ContinualConfig` of :class:`ContinualReplay`'s keyword options.

    Each option is the config field of that name (``--continual.<name>``) and every default is the
    config's, except :data:`API_DEFAULTS`; :data:`KEYWORD_FIELDS` maps today's other names onto fields.
    An unknown name, a field of :data:`LOOP_FIELDS`, or a name given twice (``budget=`` and
    ``buffer={"budget": ...}``) is refused naming it. Evaluation in a simulator is off. Values are checked
    by the config's own ``validate``, which :class:`ContinualReplay` runs once the tasks are known.
    """
    from lerobot_anchors.checks import check_choice
    from lerobot_anchors.config import ContinualConfig, ContinualEvalConfig
    from lerobot_anchors.samplers.registry import strategies

    fields = {f.name: f for f in dataclasses.fields(ContinualConfig)}
    valid = option_names()
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ContinualConfigError(
            f"ContinualReplay has no option(s) {unknown}; its options are ContinualConfig's fields (as "
            f"--continual.<name>) and {sorted(KEYWORD_FIELDS)}: {', '.join(valid)}."
        )
    for name in options:
        if name in LOOP_FIELDS:
            raise ContinualConfigError(
                f"{name}= (--continual.{name}) is not a ContinualReplay option: {LOOP_FIELDS[name]}; drop it."
            )
    values: dict[str, Any] = {**API_DEFAULTS, **{k: v for k, v in options.items() if k in fields}}
    for name, value in list(values.items()):
        default = _field_default(fields[name])
        if dataclasses.is_dataclass(default):
            values[name] = _group(name, default, value)
    if "tasks" in values:
        tasks = values["tasks"]
        if isinstance(tasks, str):
            raise ContinualConfigError(
                f"tasks={tasks!r} is one string; pass a list of task strings, in order."
            )
        values["tasks"] = list(tasks or [])
    if "in_memory" in values:
        values["in_memory"] = bool(values["in_memory"])

    # today's names of nested fields (budget= -> buffer.budget), set on the group's defaults
    nested: dict[str, dict[str, Any]] = {}
    for key, target in KEYWORD_FIELDS.items():
        if key in options and "." in target:
            group, sub = target.split(".", 1)
            nested.setdefault(group, {})[sub] = options[key]
    for group, subs in nested.items():
        if group in options:
            given = sorted(k for k, t in KEYWORD_FIELDS.items() if k in options and t.startswith(f"{group}."))
            raise ContinualConfigError(
                f"{given} and {group}= both set {group}; pass its fields in one of them."
            )
        values[group] = _with_fields(_field_default(fields[group]), subs, group)
    if options.get("options"):  # the strategy's option group, as draccus fills --continual.<sampler>.*
        sampler, given = values["sampler"], options["options"]
        check_choice("continual.sampler", sampler, strategies())
        default = _field_default(fields[sampler]) if sampler in fields else None
        if not dataclasses.is_dataclass(default):
            raise ContinualConfigError(f"sampler {sampler!r} has no options; drop options={given!r}.")
        if sampler in options:
            raise ContinualConfigError(
                f"options= and {sampler}= both set sampler {sampler!r}'s options; pass one."
            )
        values[sampler] = (
            dataclasses.replace(given)
            if isinstance(given, type(default))
            else _with_fields(default, given, f"sampler {sampler!r}")
        )
    return ContinualConfig(**values, eval=ContinualEvalConfig(enable=False))


def _field_help(cls: type, name: str) -> str:
    """The help text ``lerobot-train --help`` shows for a field (draccus reads the comment above it)."""
    owner = next((c for c in cls.__mro__ if name in c.__dict__.get("__annotations__", {})), None)
    try:
        from draccus.wrappers.docstring import get_attribute_docstring

        doc = get_attribute_docstring(owner, name)
        text = doc.comment_above or doc.comment_inline or doc.docstring_below or ""
    except Exception:  # noqa: BLE001 - no source (a frozen install, a made-up class): the name alone
        text = ""
    return " ".join(text.split())


def _options_doc() -> str:
    """The "Options" section of :class:`ContinualReplay`'s docstring, from the config's fields at import."""
    import textwrap

    from lerobot_anchors.config import ContinualConfig

    def item(head: str, text: str) -> str:
        return textwrap.fill(f"{head}: {text}", width=104, initial_indent=" " * 8, subsequent_indent=" " * 12)

    lines = [
        "",
        "    Options (keyword, the ``ContinualConfig`` field of the same name, ``--continual.<name>``; a group",
        "    as a dict of its fields or as its dataclass; defaults are the config's):",
        "",
    ]
    for f in dataclasses.fields(ContinualConfig):
        name = f.name
        if name in ARGUMENT_FIELDS:
            lines.append(item(name, f"the ``{ARGUMENT_FIELDS[name]}`` argument."))
            continue
        if name in LOOP_FIELDS:
            lines.append(item(name, f"refused: {LOOP_FIELDS[name]}."))
            continue
        default = API_DEFAULTS.get(name, _field_default(f))
        if dataclasses.is_dataclass(default):
            doc = (type(default).__doc__ or "").strip().split("\n\n")[0]
            sub = ", ".join(f"{s.name}={getattr(default, s.name)!r}" for s in dataclasses.fields(default))
            note = (
                " (``source``, replaying an exported buffer, is lerobot-train's: refused.)"
                if name == "buffer"
                else ""
            )
            lines.append(
                item(f"{name} (``--continual.{name}.*``)", f"{' '.join(doc.split())} Fields: {sub}.{note}")
            )
        else:
            shown = f"{name}={default!r}" + (
                " (the CLI's default is not the API's)" if name in API_DEFAULTS else ""
            )
            lines.append(item(shown, _field_help(ContinualConfig, name) or f"``--continual.{name}``."))
    for key, target in KEYWORD_FIELDS.items():
        what = "the chosen sampler's option group" if target == "<sampler>" else f"``{target}``"
        lines.append(
            item(key, f"sets {what} (``--continual.{target.replace('<sampler>', '<sampler>.*')}``).")
        )
    return "\n".join(lines) + "\n"


def _policy_config_file(path: Path) -> Path:
    """``path/config.json``, or an error saying what ``path`` must be."""
    config_file = Path(path) / "config.json"
    if not config_file.is_file():
        raise ValueError(
            f"policy path {path} has no config.json; pass a pretrained_model folder (e.g. "
            "<run>/checkpoints/task_00_<slug>/pretrained_model) or a PreTrainedPolicy."
        )
    return config_file


def load_policy(
    path: str | Path, dataset_meta: Any = None, *, device: str | None = None
) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)`` from a ``pretrained_model`` folder, as ``lerobot-eval`` loads it.

    ``path`` is what ``lerobot-eval --policy.path=`` accepts, e.g. a continual run's
    ``checkpoints/task_00_<slug>/pretrained_model``. The processors carry the normalisation statistics
    the policy was trained with.
    """
    import lerobot.policies  # noqa: F401 - registers the policy types
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import make_policy, make_pre_post_processors

    path = Path(path)
    _policy_config_file(path)
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    if device is not None:
        cfg.device = device
    policy = make_policy(cfg, ds_meta=dataset_meta)
    overrides = {"device_processor": {"device": str(cfg.device)}} if device is not None else {}
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides=overrides)
    return policy, pre, post


class _OneProcess:
    """The few ``accelerate.Accelerator`` members the trainer's functions read, for one process.

    Why not an ``Accelerator``: your loop may not use accelerate, and creating one configures global
    state (device placement, mixed precision). Nothing here is distributed: every "rank" is this one.
    """

    num_processes = 1
    process_index = 0

    def __init__(self, device: Any) -> None:
        self.device = device
        self.is_main_process = True

    def wait_for_everyone(self) -> None:
        """Nothing to wait for in one process."""

    def unwrap_model(self, model: Any) -> Any:
        return model


class ContinualReplay:
    """The continual trainer's task splits, replay buffers and mixed batch streams, for your own loop.

    Args:
        policy: a LeRobot ``PreTrainedPolicy`` (trained in place by your loop: each :meth:`build_buffer`
            uses its weights as they are then), or the path of a ``pretrained_model`` folder.
        datasets: the past and new tasks' data: one or several ``LeRobotDataset`` objects (full datasets,
            opened with the policy's delta timestamps, see :meth:`open_dataset`) or ``"repo_id@root"``
            strings. Several datasets are concatenated like ``--dataset.repo_id`` + ``--continual.datasets``.
            Only their metadata and location are used: the frames are read as the CLI reads them
            (:func:`lerobot_anchors.data.loading.build_training_data`).
        output_dir: where per-task manifests and mining reports go (the CLI's ``<output_dir>/continual/``
            layout, the memory-mapped video cache too); default a temporary folder removed by :meth:`close`.
        resume: read back the manifests an earlier run left in ``output_dir`` instead of refusing them.
        num_workers: processes decoding the video cache, and the default DataLoader workers of the
            streamed path (``--num_workers``).
        image_transforms: a LeRobot ``ImageTransformsConfig`` (``--dataset.image_transforms.*``): applied
            to the camera frames of the :meth:`dataloader`'s training batches only, as the CLI does.
        use_imagenet_stats: camera statistics of a new preprocessor are ImageNet's
            (``--dataset.use_imagenet_stats``, LeRobot's default).
        video_backend: LeRobot's video decoder (``--dataset.video_backend``); default: the first dataset
            object's, else ``pyav``.
        progress: show progress bars while decoding, encoding and mining.
        **continual: the ``--continual.*`` options, by the config's field names (listed below, with
            :data:`KEYWORD_FIELDS`' older names ``budget``, ``unit`` and ``options``); e.g.
            ``tasks=[...]`` (the training order; default every task of the data, in order of first
            appearance, as ``lerobot-anchors-tasks`` lists them), ``sampler="anchor"``, ``budget=0.05``,
            ``miner={"k": 3}``, ``options={"anchor_share": 0.2}`` (or ``anchor={...}``),
            ``in_memory=False`` (every item read through ``LeRobotDataset.__getitem__``: use
            ``dataloader(num_workers=...)``). Unknown names are refused, listing the valid ones.
    """

    def __init__(
        self,
        policy: Any,
        datasets: DatasetLike | Sequence[DatasetLike],
        *,
        preprocessor: Any = None,
        postprocessor: Any = None,
        seed: int = 0,
        output_dir: str | Path | None = None,
        resume: bool = False,
        num_workers: int = 0,
        image_transforms: Any = None,
        use_imagenet_stats: bool = True,
        video_backend: str | None = None,
        progress: bool = False,
        **continual: Any,
    ) -> None:
        from lerobot_anchors.checks import check_int
        from lerobot_anchors.train.entry import check_policy_for_strategy
        from lerobot_anchors.train.preflight import check_flags_apply

        entries = list(datasets) if isinstance(datasets, (list, tuple)) else [datasets]
        check_int("seed", seed, lo=0)
        check_int("num_workers", num_workers, lo=0)
        if not entries:
            raise ValueError(
                "datasets is empty: pass the LeRobotDataset(s) (or 'repo_id@root') of the tasks."
            )
        if image_transforms is not None:
            from lerobot.transforms import ImageTransformsConfig

            if not isinstance(image_transforms, ImageTransformsConfig):
                raise TypeError(
                    f"image_transforms must be a lerobot ImageTransformsConfig (what --dataset.image_transforms.* "
                    f"fills, e.g. ImageTransformsConfig(enable=True)), got {type(image_transforms).__name__}."
                )
        # The continual config, validated by the CLI's own rules (before any frame or weight is read).
        cc = continual_config(**continual)
        if cc.buffer.source is not None:
            raise ContinualConfigError(
                f"buffer.source={cc.buffer.source!r} (--continual.buffer.source): replaying an exported buffer "
                "is lerobot-train's; ContinualReplay builds each boundary's buffer itself (build_buffer). Drop it."
            )
        self._tmp = None if output_dir is not None else tempfile.TemporaryDirectory(prefix="lerobot-anchors-")
        out = Path(output_dir) if output_dir is not None else Path(self._tmp.name)

        # Metadata first: a wrong task fails before any frame or weight is read.
        specs = [self._spec(e) for e in entries]
        if not cc.tasks:  # every task of the data, in order of first appearance (as the CLI resolves them)
            cc.tasks = list(dict.fromkeys(str(t) for s in specs for t in s.meta.tasks.index))
        policy_path = Path(policy) if isinstance(policy, (str, Path)) else None
        if policy_path is not None:  # the type from config.json: validation before any weight is loaded
            import json

            policy_type = json.loads(_policy_config_file(policy_path).read_text()).get("type")
        else:
            policy_type = policy.config.type
        cc.validate()
        # The CLI's checks in the CLI's order: the policy's adapter for mining strategies (and the miner's
        # step-2 rule left to the policy type), then flags that would have no effect.
        check_policy_for_strategy(SimpleNamespace(continual=cc, policy=SimpleNamespace(type=policy_type)))
        check_flags_apply(cc)
        if not resume:
            existing = sorted(out.glob("continual/tasks/*/buffer_manifest.json"))
            if existing:
                raise ContinualConfigError(
                    f"output_dir={out} already holds buffer manifests ({existing[0]}, ...); pass a new "
                    "output_dir, or resume=True to read them back."
                )
        if policy_path is not None:
            policy, pre, post = load_policy(policy_path, specs[0].meta)
            preprocessor = preprocessor if preprocessor is not None else pre
            postprocessor = postprocessor if postprocessor is not None else post
        self.policy = policy
        policy_cfg = policy.config
        for spec in specs:
            if spec.dataset is not None:
                self._check_dataset(spec.dataset, policy_cfg)

        # The stock flags the trainer's functions read (``--seed``, ``--output_dir``, ``--dataset.*``,
        # ``--num_workers``), as the CLI's resolved config holds them.
        first = next((s.dataset for s in specs if s.dataset is not None), None)
        run_cfg = SimpleNamespace(
            continual=cc,
            policy=policy_cfg,
            env=None,  # no simulator: forgetting is measured by held-out losses (heldout_losses)
            batch_size=cc.miner.batch_size,
            seed=int(seed),
            output_dir=out,
            num_workers=int(num_workers),
            tolerance_s=float(getattr(first, "tolerance_s", None) or 1e-4),
            dataset=SimpleNamespace(
                revision=specs[0].revision,
                video_backend=video_backend or getattr(first, "video_backend", None) or "pyav",
                use_imagenet_stats=bool(use_imagenet_stats),
                image_transforms=image_transforms,
                episodes=None,
            ),
        )
        # The trainer's own two stages (train.context): the RunContext with every boundary's budget
        # checked (preflight), then the data as the CLI reads it; here in one process, with your policy.
        import torch

        from lerobot_anchors.train.context import check_mining_memory, load_data, new_context
        from lerobot_anchors.train.sources import resolve_tasks

        sources, frames = self._sources(specs)
        order, where = resolve_tasks(run_cfg, sources)
        device = torch.device(str(getattr(policy_cfg, "device", None) or "cpu"))
        ctx = new_context(run_cfg, sources, frames, order, where, _OneProcess(device), show_progress=progress)
        ctx.policy = policy
        stats = load_data(ctx)
        if preprocessor is None:
            from lerobot.policies import make_pre_post_processors

            preprocessor, made_post = make_pre_post_processors(policy_cfg=policy_cfg, dataset_stats=stats)
            postprocessor = postprocessor if postprocessor is not None else made_post
        ctx.preprocessor, ctx.postprocessor = preprocessor, postprocessor
        check_mining_memory(ctx)  # --continual.miner.memory_limit_gb, every boundary, as the CLI checks
        self._ctx = ctx
        self.policy_path = policy_path
        self.manifests: dict[int, Any] = {}

    # ── construction helpers ──────────────────────────────────────────────────────────────────────

    @staticmethod
    def _spec(entry: DatasetLike) -> _DatasetSpec:
        """Where a dataset entry lives and its metadata (no frame is read)."""
        if not isinstance(entry, str):
            if not hasattr(entry, "meta") or not hasattr(entry, "repo_id"):
                raise TypeError(
                    f"datasets entries must be LeRobotDataset objects or 'repo_id@root', got {type(entry).__name__}."
                )
            root = getattr(entry, "root", None)
            return _DatasetSpec(
                entry.repo_id,
                Path(root) if root else None,
                getattr(entry, "revision", None),
                entry.meta,
                entry,
            )
        from lerobot.datasets import LeRobotDatasetMetadata

        from lerobot_anchors.train.sources import parse_repo_at_root

        repo_id, root = parse_repo_at_root(entry, flag="datasets")
        try:
            meta = LeRobotDatasetMetadata(repo_id, root=root)
        except Exception as e:  # noqa: BLE001 - re-raised naming the entry
            raise ContinualConfigError(f"could not read dataset {entry!r}: {type(e).__name__}: {e}") from e
        return _DatasetSpec(repo_id, root, None, meta, None)

    @staticmethod
    def _sources(specs: list[_DatasetSpec]) -> tuple[list[Any], Any]:
        """The trainer's :class:`~lerobot_anchors.train.sources.Source` list and global index space of the
        dataset entries (what :func:`~lerobot_anchors.train.sources.load_sources` makes from the flags)."""
        from lerobot_anchors.data.tasks import GlobalFrames, check_same_features
        from lerobot_anchors.train.sources import Source

        if len(specs) > 1:
            try:
                check_same_features({s.repo_id: s.meta for s in specs})
            except ValueError as e:
                raise ContinualConfigError(f"datasets: {e}") from None
        frames = GlobalFrames.from_metas([s.meta for s in specs])
        sources = [
            Source(
                s.repo_id,
                s.root,
                s.revision,
                s.meta,
                int(frames.frame_offsets[p]),
                int(frames.episode_offsets[p]),
            )
            for p, s in enumerate(specs)
        ]
        return sources, frames

    @staticmethod
    def open_dataset(entry: str, policy_config: Any, **kwargs: Any) -> Any:
        """``LeRobotDataset`` of ``"repo_id"`` / ``"repo_id@root"`` with the policy's delta timestamps."""
        from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
        from lerobot.datasets.factory import resolve_delta_timestamps

        from lerobot_anchors.train.sources import parse_repo_at_root

        repo_id, root = parse_repo_at_root(entry, flag="open_dataset")
        meta = LeRobotDatasetMetadata(repo_id, root=root)
        return LeRobotDataset(
            repo_id,
            root=root,
            delta_timestamps=resolve_delta_timestamps(policy_config, meta),
            video_backend=kwargs.pop("video_backend", "pyav"),
            **kwargs,
        )

    @staticmethod
    def _check_dataset(ds: Any, policy_config: Any) -> None:
        from lerobot.datasets.factory import resolve_delta_timestamps

        name = getattr(ds, "repo_id", "?")
        if not hasattr(ds, "meta") or not hasattr(ds, "hf_dataset"):
            raise TypeError(
                f"datasets entries must be LeRobotDataset objects or 'repo_id@root', got {type(ds).__name__}."
            )
        if getattr(ds, "episodes", None) is not None:
            raise ValueError(
                f"dataset {name!r} was opened with episodes={ds.episodes}; pass the whole dataset: tasks and "
                "held-out episodes are chosen from its metadata (tasks=..., heldout_episodes=...)."
            )
        if getattr(ds, "image_transforms", None) is not None:
            raise ValueError(
                f"dataset {name!r} was opened with image_transforms; pass image_transforms=<ImageTransformsConfig> "
                "to ContinualReplay instead: they are applied to training batches only, never to mining encodes "
                "or held-out losses (as --dataset.image_transforms.* in the CLI)."
            )
        want = resolve_delta_timestamps(policy_config, ds.meta)
        if (ds.delta_timestamps or None) != (want or None):
            raise ValueError(
                f"dataset {name!r} has delta_timestamps {ds.delta_timestamps}, but the policy needs {want}: open it "
                "with ContinualReplay.open_dataset('repo_id@root', policy.config) or "
                "LeRobotDataset(..., delta_timestamps=resolve_delta_timestamps(policy.config, meta))."
            )

    # ── what the run is made of ───────────────────────────────────────────────────────────────────

    @property
    def config(self) -> Any:
        """The run's validated :class:`~lerobot_anchors.config.ContinualConfig` (``--continual.*``), the
        miner's step-2 rule resolved from the policy type; read every option from here."""
        return self._ctx.cc

    @property
    def seed(self) -> int:
        return self._ctx.seed

    @property
    def order(self) -> list[str]:
        """The task strings in training order."""
        return list(self._ctx.order)

    @property
    def preprocessor(self) -> Any:
        return self._ctx.preprocessor

    @property
    def postprocessor(self) -> Any:
        return self._ctx.postprocessor

    def save_checkpoint(self, path: str | Path) -> Path:
        """Save :attr:`policy` and its processors to ``path`` (a ``pretrained_model`` folder that
        ``lerobot-eval --policy.path=`` and :func:`load_policy` load)."""
        path = Path(path)
        self.policy.save_pretrained(path)
        for proc in (self._ctx.preprocessor, self._ctx.postprocessor):
            if proc is not None:
                proc.save_pretrained(path)
        return path

    @property
    def strategy(self) -> Any:
        """The :class:`~lerobot_anchors.samplers.strategies.base.ReplayStrategy` building the buffers."""
        return self._ctx.strategy

    @property
    def data(self) -> Any:
        """The dataset the batches are read from, indexed by global frame index."""
        return self._ctx.data

    @property
    def output_dir(self) -> Path:
        return self._ctx.out

    def task_index(self, task: int | str) -> int:
        """Position of ``task`` (a task string or an index) in the training order."""
        if isinstance(task, str):
            if task not in self._ctx.order:
                raise KeyError(f"task {task!r} is not in the training order {self._ctx.order}.")
            return self._ctx.order.index(task)
        n = int(task)
        if not 0 <= n < self._ctx.n_tasks:
            raise IndexError(
                f"task index {n} is outside [0, {self._ctx.n_tasks}) (tasks: {self._ctx.order})."
            )
        return n

    def frames(self, task: int | str) -> Any:
        """The task's :class:`~lerobot_anchors.train.sources.TaskFrames` (global training / held-out indices)."""
        return self._ctx.frames[self._ctx.order[self.task_index(task)]]

    def past(self, task: int | str) -> Any:
        """:class:`~lerobot_anchors.samplers.PastData` at boundary ``task``: the training frames of every
        earlier task (held-out episodes excluded), what the strategies draw the buffer from."""
        return self._ctx.past_data(self.task_index(task))

    def task_dir(self, task: int | str) -> Path:
        """``<output_dir>/continual/tasks/<NN>_<slug>``: the task's manifest and mining report."""
        return self._ctx.task_dir(self.task_index(task))

    # ── hook 1: the buffer ────────────────────────────────────────────────────────────────────────

    def build_buffer(self, task: int | str) -> Any:
        """The replay :class:`~lerobot_anchors.samplers.BufferManifest` for training ``task``.

        Boundary ``n`` replays tasks ``0 .. n-1``; mining strategies encode and probe them with
        :attr:`policy` as it is *now* (call this before training task ``n``, after training ``n-1``).
        The strategy's previous manifest (FixedER and GSS extend it) is the one this object built for
        ``n - 1``. The manifest is saved to :meth:`task_dir` (with the mining report for mining
        strategies); one already there (``resume=True``) is read back, not rebuilt.
        """
        from lerobot_anchors.train.buffers import build_buffer, load_manifest

        n = self.task_index(task)
        previous = self.manifests.get(n - 1)
        if previous is None and n > 0:
            previous = load_manifest(self._ctx, n - 1)
        manifest, _ = build_buffer(self._ctx, n, previous)
        self.manifests[n] = manifest
        return manifest

    # ── hook 2: the batches ───────────────────────────────────────────────────────────────────────

    def batch_sampler(
        self,
        task: int | str,
        *,
        batch_size: int,
        num_batches: int,
        manifest: Any = None,
        start_batch: int = 0,
        optimizer: Any = None,
    ) -> Iterator[list[int]]:
        """Global frame indices of each mixed batch of ``task`` (current-task frames first, then replay).

        Batch ``b`` is a pure function of (seed, task, b, manifest): what the CLI's batch ``b`` of this task
        holds for the same flags (one process; with N processes the CLI's rank r trains batches
        ``b % N == r``). ``start_batch`` resumes mid-task. For strategies that pick the replay frames per
        step from the policy (``mir``), pass the ``optimizer`` (its learning rate enters the selection) and
        read the batches in step with training (no prefetching workers).
        """
        from lerobot_anchors.samplers import ReplayBatchSampler

        n = self.task_index(task)
        manifest = manifest if manifest is not None else self.manifests.get(n)
        if manifest is None:
            raise ValueError(f"no buffer for task {n} yet: call build_buffer({n}) first (or pass manifest=).")
        replay = np.asarray(manifest.indices, dtype=np.int64)
        plan = self.strategy.replay_plan(batch_size, self._ctx.cc.replay_share, len(replay))
        sampler = ReplayBatchSampler(
            self.frames(n).train,
            replay,
            plan.batch_size,
            plan.replay_share,
            seed=self.seed,
            task_index=n,
            num_batches=num_batches,
            start_batch=start_batch,
        )
        if not plan.selects:
            return sampler
        if optimizer is None:
            raise ValueError(
                f"sampler {self.strategy.name!r} selects each step's replay frames with the policy and the "
                "learning rate: pass optimizer=<your torch optimizer> to batch_sampler/dataloader."
            )
        return _SelectingSampler(sampler, plan, self, n, optimizer)

    def dataloader(
        self,
        task: int | str,
        *,
        batch_size: int,
        num_batches: int,
        manifest: Any = None,
        start_batch: int = 0,
        num_workers: int | None = None,
        optimizer: Any = None,
        pin_memory: bool = False,
    ) -> Any:
        """A ``DataLoader`` over LeRobot's dataset items in the mixed batches of :meth:`batch_sampler`.

        Batches are collated LeRobot items (windows, ``*_is_pad``, ``task`` strings, global ``index``;
        cameras as LeRobot's float images in [0, 1], from the decoded video cache in memory), with the
        ``image_transforms`` applied as the CLI applies them to training batches, not yet preprocessed:
        pass them through :meth:`preprocess` (the policy's normaliser) as ``lerobot-train`` does. In memory, a batch is one vectorised gather in this process (``num_workers`` is ignored);
        streamed (``in_memory=False``), ``num_workers`` (default: the constructor's) decode in parallel like
        stock ``lerobot-train``. The loader draws nothing from the global torch RNG (its workers are seeded
        from the run seed and the task, like the CLI's prefetcher), so a seeded loop stays in step with
        the CLI's.
        """
        import torch

        n = self.task_index(task)
        sampler = self.batch_sampler(
            n,
            batch_size=batch_size,
            num_batches=num_batches,
            manifest=manifest,
            start_batch=start_batch,
            optimizer=optimizer,
        )
        from lerobot_anchors.data.loading import TrainCollate
        from lerobot_anchors.data.windows import make_batch_loader

        ctx = self._ctx
        collate = TrainCollate(ctx.image_transforms, ctx.camera_keys)
        generator = torch.Generator().manual_seed(self.seed * 1000 + n)  # the CLI prefetcher's seed
        data = ctx.data
        if hasattr(data, "get_batch"):  # in-memory windows (video cache included)
            return make_batch_loader(
                data, sampler, pin_memory=pin_memory, collate_fn=collate, generator=generator
            )
        workers = ctx.cfg.num_workers if num_workers is None else int(num_workers)
        if isinstance(sampler, _SelectingSampler) and workers:
            raise ValueError(
                "per-step replay selection reads batches in step with training: use num_workers=0."
            )
        return torch.utils.data.DataLoader(
            data,
            batch_sampler=sampler,
            num_workers=workers,
            collate_fn=collate,
            pin_memory=pin_memory,
            persistent_workers=workers > 0,
            generator=generator,
        )

    def preprocess(self, batch: dict) -> dict:
        """The policy's preprocessor applied to a raw batch (uint8 cameras become float first)."""
        from lerobot_anchors.adapters.encode import uint8_images_to_float

        return self._ctx.preprocessor(uint8_images_to_float(batch))

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict:
        """The preprocessed batch of these global frames, exactly as a CLI training step sees it."""
        return self._ctx.batch_from_indices(list(np.asarray(indices, dtype=np.int64)))

    def train_seed(self, task: int | str) -> int:
        """The torch seed the CLI sets before training ``task`` (``torch.manual_seed`` it to match)."""
        from lerobot_anchors.utils import RngPurpose, task_seed

        return task_seed(self.seed, self.task_index(task), RngPurpose.TRAIN_TORCH)

    # ── forgetting without a simulator ────────────────────────────────────────────────────────────

    def heldout_losses(
        self, tasks: Sequence[int | str] | None = None, *, batch_size: int = 64
    ) -> dict[str, float]:
        """The policy's behaviour-cloning loss on each task's held-out episodes (a column of the CLI's
        ``loss_matrix.json``; seeded, so repeated calls agree)."""
        from lerobot_anchors.train.results import heldout_losses

        names = [
            self._ctx.order[self.task_index(t)] for t in (tasks if tasks is not None else self._ctx.order)
        ]
        self._ctx.cfg.batch_size = int(batch_size)
        return heldout_losses(self._ctx, names)

    def close(self) -> None:
        """Remove the temporary output folder (when no ``output_dir`` was given)."""
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> ContinualReplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _SelectingSampler:
    """Batches whose replay part a strategy picks per step (MIR): candidates drawn by the sampler, then
    ``strategy.select_replay`` with the policy as it is at that step, as the CLI's step loop does."""

    def __init__(self, sampler: Any, plan: Any, replay: ContinualReplay, n: int, optimizer: Any) -> None:
        self.sampler, self.plan, self.replay, self.n, self.optimizer = sampler, plan, replay, n, optimizer

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self) -> Iterator[list[int]]:
        from lerobot_anchors.samplers.strategies.base import StepReplay

        ctx = self.replay._ctx
        tools = ctx.policy_tools()
        for b, indices in zip(range(self.sampler.start_batch, self.sampler.num_batches), self.sampler):
            arr = np.asarray(indices, dtype=np.int64)
            current, candidates = arr[: self.plan.n_current], arr[self.plan.n_current :]
            chosen = ctx.strategy.select_replay(
                StepReplay(
                    task_index=self.n,
                    batch_index=b,
                    seed=ctx.seed,
                    current=current,
                    candidates=candidates,
                    n_select=self.plan.n_replay,
                    lr=float(self.optimizer.param_groups[0]["lr"]),
                    tools=tools,
                )
            )
            yield [*current.tolist(), *np.asarray(chosen, dtype=np.int64).tolist()]


# The options, listed in the class docstring from the config's own fields and help text (what
# ``lerobot-train --help`` shows), so a new --continual.* field is documented here without an edit.
ContinualReplay.__doc__ = (ContinualReplay.__doc__ or "") + _options_doc()
