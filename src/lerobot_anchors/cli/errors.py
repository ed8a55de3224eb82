"""One error contract for every ``lerobot-anchors`` console script: a one-line message, a fixed exit code.

A user's mistake (a wrong flag, a missing file, an unwritable output folder, the hub offline) must not end
in a Python traceback. :func:`cli_main` wraps a CLI body so that:

=========  ===================================================================================
exit code  meaning
=========  ===================================================================================
0          done
1          the work itself failed (:class:`CLIRuntimeError`, a file or the hub failed at run time,
           disk full, an unexpected error); the message says what and what to do
2          usage or configuration (:class:`CLIUsageError`, ``ContinualConfigError``, a parse error,
           a bad config file, or a type passed as ``usage_errors``):
           nothing was done; the message names the flag or file and the allowed values or the fix
130, 143   interrupted by SIGINT (Ctrl-C) / SIGTERM (``128 + signal``); outputs are left as before
=========  ===================================================================================

``--debug`` anywhere on the command line (removed before parsing) or ``LEROBOT_ANCHORS_DEBUG=1`` prints
the traceback too. Hub tokens (``HF_TOKEN`` and anything shaped like ``hf_...``) are masked in every
message.

Use::

    from lerobot_anchors.cli.errors import CLIUsageError, cli_main, parse_config

    @cli_main("lerobot-foo")
    def main(argv: list[str]) -> int:
        cfg = parse_config(FooConfig, argv)   # parse errors -> exit 2, one line
        validate(cfg)                         # raise CLIUsageError("--x=... must be ...") -> exit 2
        ...                                   # anything raised here -> exit 1 (or 2 for usage errors)
        return 0

The wrapped ``main(argv=None)`` reads ``sys.argv[1:]`` when ``argv`` is None and returns the exit code
(console scripts ``sys.exit`` it); ``--help`` still prints draccus' help and exits 0.
"""

from __future__ import annotations

import argparse
import errno
import functools
import json
import logging
import os
import re
import signal
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
DEBUG_FLAG = "--debug"
DEBUG_ENV = "LEROBOT_ANCHORS_DEBUG"

_TOKEN = re.compile(r"\bhf_[A-Za-z0-9]{6,}\b")


class CLIUsageError(ValueError):
    """A flag or config value is wrong (exit 2). The message names it and the allowed values or the fix."""


class CLIRuntimeError(RuntimeError):
    """The work failed for a reason the user can act on (exit 1); the message says what to do."""


def debug_requested(argv: Sequence[str]) -> bool:
    """``--debug`` / ``--debug=true`` in ``argv`` or ``LEROBOT_ANCHORS_DEBUG`` set to a true value."""
    env = os.environ.get(DEBUG_ENV, "").strip().lower()
    if env in {"1", "true", "yes", "on"}:
        return True
    return any(a == DEBUG_FLAG or a.lower() in {f"{DEBUG_FLAG}=true", f"{DEBUG_FLAG}=1"} for a in argv)


def strip_debug(argv: Sequence[str]) -> list[str]:
    """``argv`` without the ``--debug[=...]`` flags (they are this module's, not the config's)."""
    return [a for a in argv if a != DEBUG_FLAG and not a.startswith(f"{DEBUG_FLAG}=")]


def take_debug_flag() -> None:
    """``--debug`` is ours, not a config field: remove it from ``sys.argv`` and show tracebacks instead."""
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


def parse_config[T](config_class: type[T], argv: Sequence[str], *, prog: str | None = None) -> T:
    """``draccus.parse`` that raises :class:`CLIUsageError` (naming the flag) instead of exiting.

    ``--help`` still prints the help and raises ``SystemExit(0)``.
    """
    import draccus
    from draccus.utils import DecodingError, DraccusException

    try:
        return draccus.parse(config_class=config_class, args=list(argv), prog=prog, exit_on_error=False)
    except DecodingError as exc:
        flag = "--" + ".".join(exc.key_path) if exc.key_path else "a flag"
        raise CLIUsageError(f"{flag}: {one_line(exc.message)}") from exc
    except argparse.ArgumentError as exc:
        raise CLIUsageError(f"{one_line(str(exc))}; see --help for the flags.") from exc
    except DraccusException as exc:
        text = one_line(str(exc))
        if text.startswith("unrecognized arguments"):
            text += "; see --help for the flags (fields are --name=value, nested ones --group.name=value)."
        raise CLIUsageError(text) from exc
    except FileNotFoundError as exc:  # --config_path or an `include` that does not exist
        raise CLIUsageError(
            f"--config_path: {exc.filename or one_line(str(exc))} does not exist; pass an existing YAML/JSON file."
        ) from exc
    except (TypeError, ValueError, KeyError) as exc:  # draccus decoding of a malformed value or config file
        raise CLIUsageError(
            f"could not read the flags/config: {type(exc).__name__}: {one_line(str(exc))}"
        ) from exc


def _os_error_message(exc: OSError) -> str:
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
    return f"{type(exc).__name__}: {one_line(exc.strerror or str(exc))}{(' (' + str(exc.filename) + ')') if exc.filename else ''}."


def describe(exc: BaseException, usage_errors: tuple[type[BaseException], ...] = ()) -> tuple[int, str]:
    """(exit code, one-line message) for an exception raised by a CLI body."""
    from lerobot_anchors.data.export.atomic import Terminated

    if isinstance(exc, Terminated):
        return (
            128 + exc.signum,
            f"interrupted by {signal.Signals(exc.signum).name}; nothing was left half-written.",
        )
    if isinstance(exc, KeyboardInterrupt):
        return 128 + signal.SIGINT, "interrupted (Ctrl-C); nothing was left half-written."
    from lerobot_anchors.errors import ContinualConfigError

    if isinstance(exc, (CLIUsageError, ContinualConfigError, *usage_errors)):
        return EXIT_USAGE, one_line(str(exc))
    if isinstance(exc, CLIRuntimeError):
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


def run_cli(
    prog: str,
    body: Callable[[list[str]], int | None],
    argv: Sequence[str] | None = None,
    *,
    usage_errors: tuple[type[BaseException], ...] = (),
) -> int:
    """Run ``body(argv)`` under the error contract and return its exit code (see the module docstring)."""
    from lerobot_anchors.data.export.atomic import terminate_raises

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(argv)
    try:
        # SIGTERM (with the default handler) unwinds like Ctrl-C: outputs are cleaned up, one line, 143.
        with terminate_raises():
            code = body(strip_debug(argv))
        return EXIT_OK if code is None else int(code)
    except SystemExit as exc:  # --help (0), or a body that exits itself
        code = exc.code
        return code if isinstance(code, int) else (EXIT_OK if code is None else EXIT_FAILURE)
    except BaseException as exc:  # noqa: BLE001 - the point of this wrapper
        code, message = describe(exc, usage_errors)
        if debug:
            traceback.print_exception(exc, file=sys.stderr)
        kind = "error" if code == EXIT_USAGE else "failed" if code == EXIT_FAILURE else "stopped"
        hint = "" if debug or code != EXIT_FAILURE else f"  [{DEBUG_FLAG} shows the traceback]"
        print(f"{prog}: {kind}: {redact(message)}{hint}", file=sys.stderr)
        logging.getLogger(prog).debug("exit %d", code)
        return code


def cli_main(
    prog: str, *, usage_errors: tuple[type[BaseException], ...] = ()
) -> Callable[[Callable[[list[str]], int | None]], Callable[..., int]]:
    """Decorator: ``main(argv: list[str]) -> int`` becomes ``main(argv=None) -> int`` under :func:`run_cli`.

    ``usage_errors`` are extra exception types that mean "the user's flags are wrong" (exit 2), e.g. a
    module's own config error class.
    """

    def wrap(body: Callable[[list[str]], int | None]) -> Callable[..., int]:
        @functools.wraps(body)
        def main(argv: Sequence[str] | None = None) -> int:
            return run_cli(prog, body, argv, usage_errors=usage_errors)

        main.__wrapped_body__ = body  # type: ignore[attr-defined]
        return main

    return wrap


def check_output_dir(flag: str, path: str | os.PathLike[str] | None, *, must_not_exist: bool = True) -> None:
    """Refuse an output folder that exists, sits under a file, or cannot be written, before any work.

    Probes the nearest existing parent by creating and removing a temporary folder in it, so read-only
    file systems, missing permissions and (usually) a full disk are caught with the flag's name.

    Raises:
        CLIUsageError: naming ``flag`` and the fix.
    """
    import tempfile
    from pathlib import Path

    if path is None:
        return
    p = Path(path)
    if must_not_exist and (p.exists() or p.is_symlink()):
        raise CLIUsageError(f"{flag}={path} already exists; pick a new folder (or delete the old one).")
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise CLIUsageError(f"{flag}={path}: {parent} is a file, not a folder; pick a path under a folder.")
    try:
        probe = tempfile.mkdtemp(prefix=".lerobot-anchors-probe-", dir=parent)
    except OSError as exc:
        reason = {
            errno.EROFS: "is on a read-only file system",
            errno.ENOSPC: "is on a full disk",
            errno.EDQUOT: "is over its disk quota",
        }.get(exc.errno, "is not writable")
        raise CLIUsageError(f"{flag}={path}: {parent} {reason}; pick a writable output folder.") from exc
    os.rmdir(probe)


def configure_logging(level: int = logging.INFO) -> None:
    """The CLIs' log format (idempotent)."""
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def dump(obj: Any) -> str:
    """JSON for the CLIs' stdout (indent 2, NaN as null)."""
    from lerobot_anchors.utils import to_jsonable

    return json.dumps(to_jsonable(obj), indent=2)
