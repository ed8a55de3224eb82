"""The one error contract of every ``lerobot-anchors`` console script: a one-line message, a fixed exit code.

A user's mistake (a wrong flag, a missing file, an unwritable output folder, the hub offline) must not end
in a Python traceback. :func:`exit_contract` wraps a command's body so that:

=========  ===================================================================================
exit code  meaning
=========  ===================================================================================
0          done
1          the work itself failed (:class:`~lerobot_anchors.errors.RunError`, a file or the hub
           failed at run time, disk full, an unexpected error); the message says what and what to do
2          usage or configuration (:class:`~lerobot_anchors.errors.UsageError`, a parse error, a
           bad config file, or a type passed as ``usage_errors``): nothing was done; the message
           names the flag or file and the allowed values or the fix
128 + sig  stopped by a signal (:class:`~lerobot_anchors.errors.Interrupted`, Ctrl-C: 130,
           SIGTERM: 143); outputs are left as before (a run: at a safe point, to ``--resume``)
=========  ===================================================================================

The line is ``<prog>: error: ...`` (exit 2), ``<prog>: failed: ...`` (exit 1) or ``<prog>: stopped: ...``.
``--debug`` anywhere on the command line (removed before parsing) or ``LEROBOT_ANCHORS_DEBUG=1`` prints
the traceback too. Hub tokens (``HF_TOKEN`` and anything shaped like ``hf_...``) are masked in every
message.

It lives beside :mod:`lerobot_anchors.errors`, not in ``cli/``, because the trainer's own entry point
(``lerobot-continual-train`` / ``lerobot-train --continual.*``, in ``train/``) uses it too and ``train/``
must not import the CLIs. :func:`lerobot_anchors.cli.errors.cli_main` is the decorator the other console
scripts use; it runs their body under this context manager.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import sys
import traceback
from collections.abc import Iterator, Sequence

from lerobot_anchors.errors import Interrupted, RunError, UsageError

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
DEBUG_FLAG = "--debug"
DEBUG_ENV = "LEROBOT_ANCHORS_DEBUG"

_TOKEN = re.compile(r"\bhf_[A-Za-z0-9]{6,}\b")


def debug_requested(argv: Sequence[str] = ()) -> bool:
    """``--debug`` / ``--debug=true`` in ``argv`` or ``LEROBOT_ANCHORS_DEBUG`` set to a true value."""
    env = os.environ.get(DEBUG_ENV, "").strip().lower()
    if env in {"1", "true", "yes", "on"}:
        return True
    return any(a == DEBUG_FLAG or a.lower() in {f"{DEBUG_FLAG}=true", f"{DEBUG_FLAG}=1"} for a in argv)


def strip_debug(argv: Sequence[str]) -> list[str]:
    """``argv`` without the ``--debug[=...]`` flags (they are this module's, not the config's)."""
    return [a for a in argv if a != DEBUG_FLAG and not a.startswith(f"{DEBUG_FLAG}=")]


def take_debug_flag() -> None:
    """``--debug`` is ours, not a config field: remove it from ``sys.argv`` and show tracebacks instead.

    For entry points whose flags LeRobot's parser reads from ``sys.argv`` itself (the trainer).
    """
    if len(strip_debug(sys.argv)) != len(sys.argv):
        os.environ[DEBUG_ENV] = "1"
        sys.argv[:] = strip_debug(sys.argv)


def redact(text: str) -> str:
    """``text`` with the hub token (``HF_TOKEN`` / ``HUGGING_FACE_HUB_TOKEN``) and ``hf_...`` strings masked."""
    for var in ("HF_TOKEN", "HUGGING_FACE_HUB_TOKEN"):
        token = os.environ.get(var)
        if token and len(token) >= 6:
            text = text.replace(token, "hf_***")
    return _TOKEN.sub("hf_***", text)


def one_line(text: str) -> str:
    """Collapse a message to one line (LeRobot / hub errors are often multi-line)."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def _os_error_message(exc: OSError) -> str:
    import errno

    where = f" {exc.filename}" if exc.filename else ""
    if exc.errno == errno.ENOSPC:
        return f"no space left on the device while writing{where}: free some space or choose another output folder."
    if exc.errno == errno.EROFS:
        return f"cannot write{where}: the file system is read-only; choose a writable output folder."
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"permission denied for{where}: choose a folder you can write to (or fix its permissions)."
    if exc.errno == errno.EDQUOT:
        return f"disk quota exceeded while writing{where}: free some space or choose another output folder."
    if isinstance(exc, FileNotFoundError):
        return f"{exc.filename} does not exist: check the path." if exc.filename else one_line(str(exc))
    return (
        f"{type(exc).__name__}: {one_line(exc.strerror or str(exc))}"
        f"{(' (' + str(exc.filename) + ')') if exc.filename else ''}."
    )


def describe(exc: BaseException, usage_errors: tuple[type[BaseException], ...] = ()) -> tuple[int, str]:
    """(exit code, one-line message) for an exception raised by a command's body: the one mapping.

    ``usage_errors`` are extra types that mean "the user's input is wrong" (exit 2) for this command,
    e.g. a module's own config error that is not a :class:`~lerobot_anchors.errors.UsageError`.
    """
    if isinstance(exc, Interrupted):  # a run's safe-point stop, SIGTERM while an output is written
        return 128 + int(exc.signum), exc.exit_message()
    if isinstance(exc, KeyboardInterrupt):
        return 128 + signal.SIGINT, "interrupted (Ctrl-C); nothing was left half-written."
    if isinstance(exc, (UsageError, *usage_errors)) or getattr(exc, "exit_code", None) == EXIT_USAGE:
        return EXIT_USAGE, one_line(str(exc))
    if isinstance(exc, RunError):
        return EXIT_FAILURE, one_line(str(exc))
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled

    if isinstance(exc, OfflineModeIsEnabled):
        return EXIT_FAILURE, (
            f"the Hugging Face hub is needed but offline (HF_HUB_OFFLINE=1): {one_line(str(exc))}. Use local "
            "folders, or unset HF_HUB_OFFLINE."
        )
    if isinstance(exc, HfHubHTTPError):
        from lerobot_anchors.data.export.common import http_error_text

        return EXIT_FAILURE, f"the Hugging Face hub refused: {one_line(http_error_text(exc))}."
    if isinstance(exc, json.JSONDecodeError):
        return EXIT_FAILURE, f"a JSON file is corrupt: {exc}; restore or regenerate it."
    if isinstance(exc, OSError):
        return EXIT_FAILURE, _os_error_message(exc)
    if isinstance(exc, MemoryError):
        return EXIT_FAILURE, "out of memory; use fewer/smaller inputs or a machine with more RAM."
    return EXIT_FAILURE, (
        f"{type(exc).__name__}: {one_line(str(exc))} (unexpected; rerun with {DEBUG_FLAG} for the traceback "
        "and report it)."
    )


def report(
    prog: str,
    exc: BaseException,
    *,
    debug: bool = False,
    usage_errors: tuple[type[BaseException], ...] = (),
) -> int:
    """Print ``exc`` as the contract's one line on stderr (after its traceback when ``debug``); its exit code."""
    code, message = describe(exc, usage_errors)
    if debug:
        traceback.print_exception(exc, file=sys.stderr)
    elif code == EXIT_FAILURE and not isinstance(exc, RuntimeError):  # unexpected: kept for a debug log
        logging.getLogger(prog).debug("".join(traceback.format_exception(exc)))
    kind = "error" if code == EXIT_USAGE else "failed" if code == EXIT_FAILURE else "stopped"
    hint = "" if debug or code != EXIT_FAILURE else f"  [{DEBUG_FLAG} shows the traceback]"
    print(f"{prog}: {kind}: {redact(message)}{hint}", file=sys.stderr)
    logging.getLogger(prog).debug("exit %d", code)
    return code


@contextlib.contextmanager
def exit_contract(
    prog: str,
    argv: Sequence[str] = (),
    *,
    usage_errors: tuple[type[BaseException], ...] = (),
) -> Iterator[None]:
    """Run the ``with`` body under the contract: any exception becomes one line and ``SystemExit(code)``.

    ``SystemExit`` itself (``--help``, a body that exits) passes through. ``argv`` is only looked at for
    ``--debug`` (the environment variable counts too). Every console script of the package runs its body
    in here, the trainer's entry point directly, the others through ``cli.errors.cli_main``.
    """
    debug = debug_requested(argv)
    try:
        yield
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - the point of this contract
        raise SystemExit(report(prog, exc, debug=debug, usage_errors=usage_errors)) from None
