"""The console scripts' side of the error contract: parsing, the ``cli_main`` decorator, output checks.

The contract itself (exit codes, the one-line message, ``--debug``, token masking) is
:mod:`lerobot_anchors.exits`, shared with the trainer's entry point; the exceptions are
:mod:`lerobot_anchors.errors`. Both are re-exported here, with the older names ``CLIUsageError`` (=
:class:`~lerobot_anchors.errors.UsageError`, exit 2) and ``CLIRuntimeError`` (=
:class:`~lerobot_anchors.errors.RunError`, exit 1).

Use::

    from lerobot_anchors.cli.errors import cli_main, parse_config
    from lerobot_anchors.errors import UsageError

    @cli_main("lerobot-foo")
    def main(argv: list[str]) -> int:
        cfg = parse_config(FooConfig, argv)   # parse errors -> exit 2, one line
        validate(cfg)                         # raise UsageError("--x=... must be ...") -> exit 2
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
import sys
from collections.abc import Callable, Sequence
from typing import Any

from lerobot_anchors.errors import RunError, UsageError
from lerobot_anchors.exits import (
    DEBUG_ENV,
    DEBUG_FLAG,
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_USAGE,
    debug_requested,
    describe,
    exit_contract,
    one_line,
    redact,
    strip_debug,
    take_debug_flag,
)

CLIUsageError = UsageError  # the older name: a flag or config value is wrong (exit 2)
CLIRuntimeError = RunError  # the older name: the work failed for a reason the user can act on (exit 1)

__all__ = [
    "DEBUG_ENV",
    "DEBUG_FLAG",
    "EXIT_FAILURE",
    "EXIT_OK",
    "EXIT_USAGE",
    "CLIRuntimeError",
    "CLIUsageError",
    "RunError",
    "UsageError",
    "check_output_dir",
    "cli_main",
    "configure_logging",
    "debug_requested",
    "describe",
    "dump",
    "exit_contract",
    "one_line",
    "parse_config",
    "redact",
    "run_cli",
    "strip_debug",
    "take_debug_flag",
]


def parse_config[T](config_class: type[T], argv: Sequence[str], *, prog: str | None = None) -> T:
    """``draccus.parse`` that raises :class:`~lerobot_anchors.errors.UsageError` (naming the flag) instead of exiting.

    ``--help`` still prints the help and raises ``SystemExit(0)``.
    """
    import draccus
    from draccus.utils import DecodingError, DraccusException

    try:
        return draccus.parse(config_class=config_class, args=list(argv), prog=prog, exit_on_error=False)
    except DecodingError as exc:
        flag = "--" + ".".join(exc.key_path) if exc.key_path else "a flag"
        raise UsageError(f"{flag}: {one_line(exc.message)}") from exc
    except argparse.ArgumentError as exc:
        raise UsageError(f"{one_line(str(exc))}; see --help for the flags.") from exc
    except DraccusException as exc:
        text = one_line(str(exc))
        if text.startswith("unrecognized arguments"):
            text += "; see --help for the flags (fields are --name=value, nested ones --group.name=value)."
        raise UsageError(text) from exc
    except FileNotFoundError as exc:  # --config_path or an `include` that does not exist
        raise UsageError(
            f"--config_path: {exc.filename or one_line(str(exc))} does not exist; pass an existing YAML/JSON file."
        ) from exc
    except (TypeError, ValueError, KeyError) as exc:  # draccus decoding of a malformed value or config file
        raise UsageError(
            f"could not read the flags/config: {type(exc).__name__}: {one_line(str(exc))}"
        ) from exc


def run_cli(
    prog: str,
    body: Callable[[list[str]], int | None],
    argv: Sequence[str] | None = None,
    *,
    usage_errors: tuple[type[BaseException], ...] = (),
) -> int:
    """Run ``body(argv)`` under :func:`lerobot_anchors.exits.exit_contract` and return its exit code."""
    from lerobot_anchors.data.export.atomic import terminate_raises

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        # SIGTERM (with the default handler) unwinds like Ctrl-C: outputs are cleaned up, one line, 143.
        with exit_contract(prog, argv, usage_errors=usage_errors), terminate_raises():
            code = body(strip_debug(argv))
        return EXIT_OK if code is None else int(code)
    except SystemExit as exc:  # the contract's exit code, --help (0), or a body that exits itself
        code = exc.code
        return code if isinstance(code, int) else (EXIT_OK if code is None else EXIT_FAILURE)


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
        UsageError: naming ``flag`` and the fix.
    """
    import tempfile
    from pathlib import Path

    if path is None:
        return
    p = Path(path)
    if must_not_exist and (p.exists() or p.is_symlink()):
        raise UsageError(f"{flag}={path} already exists; pick a new folder (or delete the old one).")
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag}={path}: {parent} is a file, not a folder; pick a path under a folder.")
    try:
        probe = tempfile.mkdtemp(prefix=".lerobot-anchors-probe-", dir=parent)
    except OSError as exc:
        reason = {
            errno.EROFS: "is on a read-only file system",
            errno.ENOSPC: "is on a full disk",
            errno.EDQUOT: "is over its disk quota",
        }.get(exc.errno, "is not writable")
        raise UsageError(f"{flag}={path}: {parent} {reason}; pick a writable output folder.") from exc
    os.rmdir(probe)


def configure_logging(level: int = logging.INFO) -> None:
    """The CLIs' log format (idempotent)."""
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def dump(obj: Any) -> str:
    """JSON for the CLIs' stdout (indent 2, NaN as null)."""
    from lerobot_anchors.utils import to_jsonable

    return json.dumps(to_jsonable(obj), indent=2)
