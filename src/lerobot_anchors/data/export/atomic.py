"""Atomic output folders: write into a hidden sibling, rename at the end, clean up on failure or SIGTERM.

A dataset folder that exists must be complete: LeRobot, the trainer (``buffer_dataset/meta/info.json``)
and a rerun all treat "the folder exists" as "the work is done". So every writer of a dataset folder
(buffer export, dataset generation) writes into ``<parent>/.<name>.partial-<pid>`` and renames it to
``<name>`` only once everything, metadata and reports included, is on disk. The rename is atomic on one
file system.

What is left behind when the process dies:

* an exception, Ctrl-C (``KeyboardInterrupt``) or ``SIGTERM`` / ``SIGHUP`` (turned into
  :class:`Terminated` while the folder is being written, unless the program installed its own handler):
  the partial folder is removed;
* ``SIGKILL`` or a power cut: the partial folder stays, and the next writer of the same ``<name>``
  removes it (its pid is not alive any more), so a rerun after a kill just works.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from lerobot_anchors.errors import Interrupted

logger = logging.getLogger(__name__)

PARTIAL_MARK = ".partial-"


class Terminated(Interrupted):
    """The process received SIGTERM / SIGHUP while an output folder was being written.

    A ``KeyboardInterrupt`` subclass so that ``except Exception`` blocks do not swallow it; the CLIs turn it
    into a one-line message and exit code ``128 + signum``.
    """

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(f"received {signal.Signals(self.signum).name}")


def partial_path(final: Path, pid: int | None = None) -> Path:
    """The hidden sibling ``final`` is written to: ``<parent>/.<name>.partial-<pid>``."""
    return final.parent / f".{final.name}{PARTIAL_MARK}{os.getpid() if pid is None else pid}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by someone else
        return True
    return True


def remove_stale_partials(final: Path) -> list[Path]:
    """Remove partial folders of ``final`` left by writers that are no longer running (e.g. SIGKILLed)."""
    removed = []
    if not final.parent.is_dir():
        return removed
    for p in final.parent.glob(f".{final.name}{PARTIAL_MARK}*"):
        pid_text = p.name.rsplit(PARTIAL_MARK, 1)[-1]
        if not pid_text.isdigit():
            continue
        pid = int(pid_text)
        if pid == os.getpid() or not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            logger.info("Removed %s, left by an interrupted writer (pid %d).", p.name, pid)
    return removed


@contextlib.contextmanager
def terminate_raises() -> Iterator[None]:
    """While active, SIGTERM / SIGHUP with the *default* handler raise :class:`Terminated` instead.

    A handler the program installed itself (e.g. a trainer that stops at a safe point) is left alone: the
    write then simply completes. Only possible in the main thread; elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, object] = {}

    def _raise(signum, frame):  # noqa: ARG001
        raise Terminated(signum)

    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is None:
            continue
        current = signal.getsignal(sig)
        if current in (signal.SIG_DFL, None):
            previous[sig] = current
            signal.signal(sig, _raise)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


@contextlib.contextmanager
def atomic_output_dir(final: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh (not yet existing) partial path; on success rename it to ``final``.

    The caller creates the folder (LeRobot's writers refuse an existing one). On any exception,
    ``KeyboardInterrupt`` or SIGTERM the partial folder is removed and the exception propagates.

    Raises:
        FileExistsError: ``final`` exists before the write, or appeared while writing.
    """
    final = Path(final)
    if final.exists():
        raise FileExistsError(f"{final} already exists")
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(final)
    tmp = partial_path(final)
    if tmp.exists():
        shutil.rmtree(tmp)
    with terminate_raises():
        try:
            yield tmp
            if not tmp.exists():
                raise FileNotFoundError(f"the writer of {final} produced nothing at {tmp}")
            if final.exists():
                raise FileExistsError(f"{final} appeared while it was being written; the new copy is dropped")
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
