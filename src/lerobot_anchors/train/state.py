"""Run progress and resume: what has been finished, and where an interrupted run picks up.

Progress lives in ``<output_dir>/continual/state.json`` (atomic writes) and in each checkpoint's
``training_state/continual_state.json``. Finished tasks and finished evaluations are never redone; a
task interrupted mid-way restarts from its last checkpoint with the same buffer (read back from its
manifest), the same batch sequence (a pure function of (seed, task, batch)) and the RNG state LeRobot
saved with the checkpoint.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from pathlib import Path

import numpy as np

from lerobot_anchors.errors import ContinualConfigError, Interrupted, RunStateError
from lerobot_anchors.utils import atomic_write_json, read_json

logger = logging.getLogger(__name__)

STATE_FILE = "state.json"
CKPT_STATE_FILE = "continual_state.json"
# Fault-injection hooks for the tests. ``LEROBOT_ANCHORS_CRASH_AT=<point>`` kills the process (os._exit,
# no cleanup, like a power cut) at that point; ``LEROBOT_ANCHORS_SIGNAL_AT=<point>`` sends the process a
# real SIGTERM there. Points: ``step:<global step>`` (after that step's checkpoint, if any),
# ``mining:<n>`` (boundary n mined, manifest not yet written), ``push:<n>`` (boundary n's buffer exported,
# not yet uploaded), ``task_end:<n>`` (task n's checkpoint
# written, not yet evaluated), ``eval:<n>`` (rollouts done, results not yet written), ``eval_end:<n>``.
CRASH_ENV = "LEROBOT_ANCHORS_CRASH_AT"
SIGNAL_ENV = "LEROBOT_ANCHORS_SIGNAL_AT"


def maybe_crash(kind: str, value: int) -> None:
    point = f"{kind}:{value}"
    if os.environ.get(CRASH_ENV, "") == point:
        logger.warning("%s=%s: simulating a crash", CRASH_ENV, point)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(17)
    if os.environ.get(SIGNAL_ENV, "") == point:
        import signal

        logger.warning("%s=%s: sending SIGTERM to this process", SIGNAL_ENV, point)
        os.kill(os.getpid(), signal.SIGTERM)


@dataclasses.dataclass
class RunState:
    """What has been finished. Written atomically after every finished piece of work."""

    tasks: list[str]
    trained: list[bool]
    evaluated: list[bool]
    success: list[list[float | None]]
    loss: list[list[float | None]]
    global_step: int = 0

    @classmethod
    def fresh(cls, tasks: list[str]) -> RunState:
        n = len(tasks)
        return cls(
            tasks=list(tasks),
            trained=[False] * n,
            evaluated=[False] * n,
            success=[[None] * n for _ in range(n)],
            loss=[[None] * n for _ in range(n)],
        )

    def save(self, path: Path) -> None:
        atomic_write_json(path, dataclasses.asdict(self))

    @classmethod
    def load(cls, path: Path) -> RunState:
        data = read_run_json(path, "the run's progress state")
        try:
            return cls(**data)
        except TypeError as e:
            raise RunStateError(
                f"{path} is not a continual run state ({e}); restore it from a backup or start the run again "
                "in a new --output_dir."
            ) from None

    def matrix(self, which: str) -> np.ndarray:
        rows = {"success": self.success, "loss": self.loss}[which]
        return np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=float)


@dataclasses.dataclass(frozen=True)
class ResumePoint:
    """The checkpoint a resumed run loads, the task it belongs to and the step within that task."""

    checkpoint: Path | None = None
    task: int | None = None
    step_in_task: int = 0
    replay_counts: dict[int, int] = dataclasses.field(default_factory=dict)


def read_run_json(path: Path, what: str):
    """A JSON file of the run, or a one-line :class:`RunStateError` naming it and what to do."""
    try:
        return read_json(path)
    except FileNotFoundError:
        raise RunStateError(f"{what} {path} is missing; the run cannot be resumed from it.") from None
    except (OSError, ValueError) as e:
        raise RunStateError(
            f"{what} {path} is unreadable or corrupted ({type(e).__name__}: {e}); restore it, or delete the "
            "newest checkpoint folder it belongs to so the run resumes from the one before."
        ) from None


def _complete_checkpoint(ckpt: Path) -> dict | None:
    """The continual state of a checkpoint folder, or None when it is incomplete (killed mid-write)."""
    pretrained = ckpt / "pretrained_model"
    # Full weights, or the adapter of a --peft.* run (LeRobot writes one or the other).
    has_weights = (pretrained / "model.safetensors").is_file() or (pretrained / "adapter_model.safetensors").is_file()
    if not has_weights or not (ckpt / "training_state" / CKPT_STATE_FILE).is_file():
        return None
    try:
        info = read_json(ckpt / "training_state" / CKPT_STATE_FILE)
        int(info["task_index"]), int(info["step_in_task"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return info


def complete_checkpoints(out: Path) -> list[Path]:
    """Every complete step checkpoint folder under ``out/checkpoints``, oldest (lowest step) first."""
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    found = [
        d
        for d in root.iterdir()
        if d.name.isdigit() and not d.is_symlink() and d.is_dir() and _complete_checkpoint(d) is not None
    ]
    return sorted(found, key=lambda d: int(d.name))


def newest_checkpoint(out: Path) -> Path | None:
    """The newest complete step checkpoint under ``out/checkpoints`` (by global step)."""
    found = complete_checkpoints(out)
    return found[-1] if found else None


def relink_last(ckpt: Path, name: str = "last") -> None:
    """Point ``checkpoints/<name>`` (``last``) at ``ckpt`` atomically (a new link renamed over the old one)."""
    last = ckpt.parent / name
    tmp = ckpt.parent / f".{name}.{os.getpid()}.tmp"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(ckpt.name)
    os.replace(tmp, last)


def recover_last_checkpoint(out: Path) -> Path | None:
    """Make sure ``checkpoints/last`` points at a complete checkpoint before a resume.

    A missing or broken ``last`` (deleted, dangling, or pointing at a checkpoint killed mid-write) falls
    back to the newest complete checkpoint. Returns the checkpoint ``last`` now points at, or None when
    the run has none. Never lets a run whose state says a task is trained restart from fresh weights.
    """
    upgrade_task_checkpoint_links(out)
    last = out / "checkpoints" / "last"
    if last.exists() and _complete_checkpoint(last) is not None:
        return last.resolve()
    newest = newest_checkpoint(out)
    state_file = out / "continual" / STATE_FILE
    if newest is None:
        if state_file.exists() and any(RunState.load(state_file).trained):
            raise RunStateError(
                f"--resume: {state_file} says tasks were trained, but {out / 'checkpoints'} holds no complete "
                "checkpoint to resume their weights from; restore the checkpoints or start again in a new "
                "--output_dir."
            )
        return None
    logger.warning(
        "checkpoints/last is %s; resuming from the newest complete checkpoint %s",
        "broken" if last.is_symlink() or last.exists() else "missing",
        newest.name,
    )
    relink_last(newest)
    return newest


def find_resume_point(out: Path, resume: bool) -> ResumePoint:
    last = out / "checkpoints" / "last"
    if not resume or not last.exists():
        return ResumePoint()
    info = read_run_json(last / "training_state" / CKPT_STATE_FILE, "the checkpoint's continual state")
    counts = {int(k): int(v) for k, v in info.get("replay_counts", [])}
    return ResumePoint(last.resolve(), int(info["task_index"]), int(info["step_in_task"]), counts)


# ----------------------------------------------------------------------------------------------------
# What a resume may change
# ----------------------------------------------------------------------------------------------------

#: Config fields a resumed run may change: they do not change what is trained or measured. Everything
#: else must equal the run's stored config (docs/reliability.md lists both).
RESUME_SAFE_FIELDS: tuple[str, ...] = (
    "resume",
    "config_path",
    "checkpoint_path",
    "output_dir",
    "policy.pretrained_path",
    "policy.input_features",  # filled in from the dataset's features (compared through the dataset fields)
    "policy.output_features",
    # Set by the LoRA wrap (train/peft.py) from --peft.*, which is compared; a resume that passes the
    # base --policy.path again reads it back as false before the wrap.
    "policy.use_peft",
    "policy.push_to_hub",  # Hub pushes (train/hub.py) publish what was trained; they do not change it
    "policy.repo_id",
    "policy.private",
    "policy.tags",
    "policy.license",
    "save_checkpoint_to_hub",
    "log_freq",
    "save_freq",
    "save_checkpoint",
    "num_workers",
    "job_name",
    "wandb",
    "trackio",
    "steps",  # derived from continual.steps_per_task x tasks
    "continual.save_freq",
    "continual.eval.batch_size",
    "continual.miner.batch_size",  # encoding is seeded per frame: batch size does not change latents
    "continual.buffer.push_to_hub",
    "continual.buffer.push_repo_prefix",
)


def _flatten(d, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                out.update(_flatten(v, key))
            else:
                out[key] = v
    return out


def _is_safe(field: str) -> bool:
    return any(field == s or field.startswith(s + ".") for s in RESUME_SAFE_FIELDS)


def config_differences(
    saved: dict, current: dict, defaults: dict | None = None
) -> list[tuple[str, object, object]]:
    """(field, stored value, new value) for every result-affecting field that differs.

    ``defaults`` (flattened or nested, e.g. the default ``continual`` group) forgives a field the stored
    config does not have when its new value is that default: a field added by a newer plugin release,
    left at its default, behaves as the run did before it existed, so upgrading between a kill and its
    resume is allowed; setting the new field to anything else is still a difference.
    """
    a, b = _flatten(saved), _flatten(current)
    d = _flatten(defaults or {})
    diffs = []
    for key in sorted(set(a) | set(b)):
        if _is_safe(key):
            continue
        old, new = a.get(key, "<absent>"), b.get(key, "<absent>")
        if old == "<absent>" and key in d and new == d[key]:
            continue
        if old != new:
            diffs.append((key, old, new))
    return diffs


def _continual_defaults() -> dict:
    """The default ``continual`` group as the stored config writes it (``{"continual": {...}}``)."""
    import draccus

    from lerobot_anchors.config import ContinualConfig
    from lerobot_anchors.utils import to_jsonable

    return {"continual": to_jsonable(draccus.encode(ContinualConfig()))}


def check_resume_config(out: Path, current: dict) -> None:
    """Refuse a resume whose config differs from the stored one in any field that changes results."""
    from lerobot_anchors.utils import to_jsonable

    stored_path = out / "continual" / "config.json"
    if not stored_path.exists():
        if not (out / "continual").is_dir() and not (out / "checkpoints").exists():
            raise ContinualConfigError(
                f"--resume=true, but --output_dir={out} holds no continual run to resume; drop --resume to "
                "start one, or point --output_dir at the run's directory."
            )
        return  # killed before its config was written: nothing to compare against
    stored = read_run_json(stored_path, "the run's stored config")
    diffs = config_differences(stored, to_jsonable(current), defaults=_continual_defaults())
    if diffs:
        lines = "; ".join(f"{k}: {old!r} -> {new!r}" for k, old, new in diffs[:20])
        more = f" (and {len(diffs) - 20} more)" if len(diffs) > 20 else ""
        raise ContinualConfigError(
            f"--resume: this command changes {len(diffs)} setting(s) of the run in {out} that change its "
            f"results: {lines}{more}. Resume with the original flags, or start a new run in another "
            "--output_dir."
        )


def checkpoint_state(n: int, task: str, step_in_task: int, steps_per_task: int, global_step: int, counts) -> dict:
    """What each checkpoint records of the continual run (``training_state/continual_state.json``)."""
    return {
        "task_index": n,
        "task": task,
        "step_in_task": step_in_task,
        "replay_counts": sorted(counts.items()),
        "steps_per_task": steps_per_task,
        "global_step": global_step,
    }


# ----------------------------------------------------------------------------------------------------
# Stopping at a safe point
# ----------------------------------------------------------------------------------------------------


class StopRequested(Interrupted):
    """SIGTERM / SIGINT reached a safe point: a checkpoint was written; ``--resume=true`` continues."""

    def __init__(self, signum: int, where: str) -> None:
        super().__init__(where)
        self.signum = signum
        self.where = where

    def exit_message(self) -> str:
        return f"stopped at a safe point ({self.where}); continue with the same command and --resume=true."


class SafeStop:
    """Turn the first SIGTERM / SIGINT into a request that the step loop honours after the current step
    (saving a step-exact checkpoint first); a second signal interrupts at once.

    Only the main thread can install handlers; elsewhere (e.g. tests calling the trainer from a worker)
    this is a no-op and the default behaviour stays.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def __enter__(self) -> SafeStop:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for sig, handler in self._old.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame) -> None:
        import signal

        if self.signum is not None:  # second signal: stop now
            raise KeyboardInterrupt
        self.signum = signum
        logger.warning(
            "%s received: stopping after the current step with a checkpoint (send it again to stop now)",
            signal.Signals(signum).name,
        )

    def requested(self, accelerator=None) -> bool:
        """Whether any rank was asked to stop (all ranks agree, so they stop at the same step)."""
        flag = self.signum is not None
        if accelerator is not None and accelerator.num_processes > 1:
            import torch

            t = torch.tensor([1.0 if flag else 0.0], device=accelerator.device)
            flag = bool(accelerator.reduce(t, reduction="sum").item() > 0)
        return flag


#: Longest slug of a task-named checkpoint link (``task_<NN>_<slug>``).
TASK_SLUG_LEN = 40
#: Hex digits of the task string's hash that end a shortened slug.
TASK_HASH_LEN = 6


#: Words a shortened slug leaves out first (they rarely tell two instructions apart).
_FILLER_WORDS = frozenset(
    "a an the and then to of on in into onto it its at with from for by as".split()
)


def task_slug(task: str, max_len: int = TASK_SLUG_LEN) -> str:
    """A file-name slug of ``task`` that tells long tasks apart, a function of the task string alone.

    Up to ``max_len`` characters the slug is the task's words joined by ``_`` (the names every run so far
    wrote). A longer task loses its filler words ("the", "and", "on", ...), and if still too long keeps its
    first and its last words around ``__``; it always ends with a short hash of the whole string:
    ``pick_up_block__high_left_shelf_78a15b``. Why not cut at ``max_len`` (as before): instructions of one
    family share a long prefix ("pick up the block and hold it high on the ..."), so two cut slugs differed
    only by the task index. The last words are usually what differs, and the hash keeps two tasks that
    differ elsewhere distinct. Only the task string goes in, so the name is the same on every rank and
    after a resume.
    """
    import hashlib
    import re

    slug = re.sub(r"[^a-zA-Z0-9]+", "_", task).strip("_").lower() or "task"
    if len(slug) <= max_len:
        return slug
    digest = hashlib.sha1(task.encode("utf-8")).hexdigest()[:TASK_HASH_LEN]
    budget = max_len - TASK_HASH_LEN - 1  # "<words>_<hash>"
    words = [w for w in slug.split("_") if w not in _FILLER_WORDS] or slug.split("_")
    if len("_".join(words)) <= budget:
        return f"{'_'.join(words)}_{digest}"
    head: list[str] = []
    for w in words:  # about half of the budget for the leading words ...
        if len("_".join([*head, w])) > budget // 2:
            break
        head.append(w)
    if not head:  # one huge first word: its first characters
        return f"{'_'.join(words)[:budget].rstrip('_')}_{digest}"
    rest = budget - len("_".join(head)) - 2  # "__" between head and tail
    tail: list[str] = []
    for w in reversed(words[len(head) :]):  # ... the rest for the words at the end
        if len("_".join([w, *tail])) > rest:
            break
        tail.insert(0, w)
    words_part = "_".join(head) + ("__" + "_".join(tail) if tail else "")
    return f"{words_part}_{digest}"


def task_checkpoint_name(n: int, task: str) -> str:
    """``task_01_push_the_block_to_the_right``: the link to task n's final checkpoint (for lerobot-eval)."""
    return f"task_{n:02d}_{task_slug(task)}"


def legacy_task_checkpoint_name(n: int, task: str) -> str:
    """The link name runs before :func:`task_slug` wrote: the slug cut at 40 characters."""
    from lerobot_anchors.utils import slugify

    return f"task_{n:02d}_{slugify(task)}"


def upgrade_task_checkpoint_links(out: Path) -> list[str]:
    """Add today's name next to each task-named link an older run wrote under the cut slug.

    A run directory written before :func:`task_slug` has ``checkpoints/task_<NN>_<first 40 chars>``; a resume
    looks the finished tasks up by :func:`task_checkpoint_name` (e.g. the final-policy push), so the new name
    is linked to the same checkpoint (read from the checkpoint's own continual state). The old link stays:
    scripts of the user may name it. Returns the names added.
    """
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    added = []
    for link in sorted(root.glob("task_[0-9][0-9]_*")):
        if not link.is_symlink():
            continue
        info = _complete_checkpoint(link)
        if info is None or not isinstance(info.get("task"), str):
            continue
        name = task_checkpoint_name(int(info["task_index"]), info["task"])
        if name != link.name and not (root / name).exists():
            relink_last(link.resolve(), name=name)
            added.append(name)
    if added:
        logger.info("checkpoints: linked %s (the names of this version) next to the older links", ", ".join(added))
    return added
