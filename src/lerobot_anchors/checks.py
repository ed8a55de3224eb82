"""The value checks every config group shares; each error names the flag and what is allowed."""

from __future__ import annotations

import math
from collections.abc import Iterable

from lerobot_anchors.errors import ContinualConfigError


def check_share(flag: str, value: float, *, allow_zero: bool = False, allow_one: bool = True) -> None:
    """``value`` is a finite share in (0, 1] (or [0, 1] / [0, 1) as asked)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok:
        raise ContinualConfigError(f"--{flag}={value!r} is not a number; pass a share such as 0.1.")
    if not ((value >= 0 if allow_zero else value > 0) and (value <= 1 if allow_one else value < 1)):
        interval = f"{'[0' if allow_zero else '(0'}, {'1]' if allow_one else '1)'}"
        raise ContinualConfigError(f"--{flag}={value!r} is outside {interval}; pass a share such as 0.1.")


def check_int(flag: str, value: int, lo: int = 1) -> None:
    """``value`` is an integer >= ``lo``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ContinualConfigError(f"--{flag}={value!r} must be an integer >= {lo}.")


def check_choice(flag: str, value: str, allowed: Iterable[str]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ContinualConfigError(f"--{flag}={value!r} is not a known value; allowed: {', '.join(allowed)}.")
