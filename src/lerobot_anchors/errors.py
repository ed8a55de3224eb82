"""The package's one error hierarchy (kept import-free so every module, ``train/`` included, can raise it).

Every console script turns an exception into an exit code by *which branch it is on*
(:func:`lerobot_anchors.exits.describe`), so a module says what kind of failure it has by the base it
raises, never by which CLI runs it:

=====================  =========  =========================================================================
base                   exit code  meaning
=====================  =========  =========================================================================
:class:`UsageError`    2          the user's input is wrong (a flag, a config value, an input file or
                                  dataset named by a flag); nothing was done. The message names the flag.
:class:`RunError`      1          the command was right but the work failed (a run's own files, a hub
                                  push, non-finite numbers); the message says what and what to do.
:class:`Interrupted`   128 + sig  a signal stopped the work where nothing is half-written.
=====================  =========  =========================================================================

``UsageError`` is a ``ValueError`` and ``RunError`` a ``RuntimeError``, so code that catches the builtin
types keeps working. Each base carries its ``exit_code``; the one error that must stay another builtin type
(``envs.extras.MissingExtraError`` is an ``ImportError``: draccus turns a ``ValueError`` raised while it
builds ``--env.*`` into a bare "Couldn't instantiate class") declares ``exit_code = 2`` itself, so the
mapping still reads one attribute, not a per-command list. ``CLIUsageError`` / ``CLIRuntimeError`` (:mod:`lerobot_anchors.cli.errors`) are these
two classes under their older names.
"""

from __future__ import annotations


class UsageError(ValueError):
    """The user's input is wrong (exit code 2): a flag, a config value, or a file or dataset a flag names.

    The message names the flag and the allowed values or the fix, because the user's fix is always
    "change this flag"; nothing was done when it is raised.
    """

    exit_code: int = 2


class RunError(RuntimeError):
    """The work failed for a reason the user can act on (exit code 1); the message says what to do.

    The command itself was right: rerunning it (``--resume=true`` for a run) once the cause is fixed works.
    """

    exit_code: int = 1


class Interrupted(KeyboardInterrupt):
    """A signal stopped the work at a point where nothing is half-written (exit code ``128 + signum``).

    A ``KeyboardInterrupt`` so that ``except Exception`` blocks do not swallow it. Subclasses set
    ``signum`` and override :meth:`exit_message` to say what was kept and how to go on.
    """

    signum: int = 2  # SIGINT

    def exit_message(self) -> str:
        """The one line the CLIs print for this stop."""
        import signal

        try:
            name = signal.Signals(self.signum).name
        except ValueError:
            name = f"signal {self.signum}"
        return f"interrupted by {name}; nothing was left half-written."


class ContinualConfigError(UsageError):
    """A ``--continual.*`` value (or its combination with the data or the other flags) is invalid (exit 2)."""


class DataError(ContinualConfigError):
    """A dataset cannot be trained on as it is (e.g. NaN in a feature); refused before any training, exit 2.
    The message names the dataset, the feature and the first bad episode and frame."""


class RunStateError(RunError):
    """A run's own files (state, manifest, checkpoint) are missing, corrupted or inconsistent.

    The message names the file and what to do (exit code 1: the command was right, the run's files are not).
    """


class NonFiniteError(RunError):
    """Non-finite numbers where training needs finite ones (a dataset feature, a loss); the message says
    where (feature, episode and frame; or task, step and batch)."""
