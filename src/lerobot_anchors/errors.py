"""Exceptions shared across the package (kept import-free so every module can raise them)."""

from __future__ import annotations


class ContinualConfigError(ValueError):
    """A ``--continual.*`` value (or its combination with the data) is invalid.

    The message names the flag and what is allowed, because the user's fix is always "change this flag".
    CLIs turn it into a one-line message and exit code 2.
    """


class RunStateError(RuntimeError):
    """A run's own files (state, manifest, checkpoint) are missing, corrupted or inconsistent.

    The message names the file and what to do (exit code 1: the command was right, the run's files are not).
    """


class NonFiniteError(RuntimeError):
    """Non-finite numbers where training needs finite ones (a dataset feature, a loss); the message says
    where (feature, episode and frame; or task, step and batch)."""


class DataError(ContinualConfigError):
    """A dataset cannot be trained on as it is (e.g. NaN in a feature); refused before any training, exit 2.
    The message names the dataset, the feature and the first bad episode and frame."""
