"""Replay budgets: how many past frames a buffer may hold at a task boundary.

A budget is a number plus a unit, exactly as given on the command line
(``--continual.buffer.budget`` / ``--continual.buffer.unit``). Turning it into a frame count needs the
size of the past data, which only exists at a boundary, so the conversion lives here and is shared by all
samplers. A budget larger than the past data is an error, never a silent truncation: a run that asked for
"1000 memories" and trained with 400 would be reported as something it was not.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

BUDGET_UNITS: tuple[str, ...] = ("frames", "episodes", "fraction")


def ceil_count(x: float) -> int:
    """``ceil`` that ignores float noise: ``ceil(0.07 * 100)`` is 7, not 8."""
    return max(0, math.ceil(x - 1e-9 * max(1.0, abs(x))))


@dataclass(frozen=True)
class Budget:
    """A replay budget: ``value`` frames, episodes, or a fraction of all past (training) frames."""

    value: float
    unit: str = "fraction"

    def __post_init__(self) -> None:
        if self.unit not in BUDGET_UNITS:
            raise ValueError(
                f"budget unit {self.unit!r} is unknown; --continual.buffer.unit must be one of {BUDGET_UNITS}."
            )
        if not isinstance(self.value, numbers.Real) or not math.isfinite(self.value) or self.value < 0:
            raise ValueError(
                f"budget {self.value!r} must be a finite number >= 0; fix --continual.buffer.budget."
            )
        if self.unit == "fraction" and self.value > 1:
            raise ValueError(
                f"budget {self.value!r} is a fraction of past data and must be in [0, 1]; "
                "use --continual.buffer.unit=frames for an absolute size."
            )
        if self.unit in ("frames", "episodes") and self.value != int(self.value):
            raise ValueError(
                f"budget {self.value!r} must be a whole number of {self.unit}; fix --continual.buffer.budget."
            )

    def resolve_frames(self, n_past_frames: int, n_past_episodes: int) -> int:
        """Frame count of this budget over the given past data.

        ``episodes`` converts through the mean past episode length (for samplers that draw transitions,
        not episodes), ``fraction`` multiplies the past frame count; both round up so a non-zero budget
        never resolves to an empty buffer.

        Raises:
            ValueError: the budget asks for more frames than the past holds.
        """
        if n_past_frames < 0 or n_past_episodes < 0:
            raise ValueError(f"negative past size ({n_past_frames} frames, {n_past_episodes} episodes).")
        if self.unit == "frames":
            frames = int(self.value)
        elif self.unit == "episodes":
            if self.value == 0:
                frames = 0
            elif n_past_episodes == 0:
                raise ValueError(
                    f"budget {self.describe()} but the past data has no episodes; lower --continual.buffer.budget."
                )
            else:
                frames = ceil_count(self.value * n_past_frames / n_past_episodes)
        else:
            frames = ceil_count(self.value * n_past_frames)
        if frames > n_past_frames:
            raise ValueError(
                f"budget {frames} frames > {n_past_frames} past frames ({self.describe()}); "
                "lower --continual.buffer.budget."
            )
        return frames

    def describe(self) -> str:
        return f"{self.value:g} {self.unit}"

    def to_dict(self) -> dict[str, Any]:
        return {"value": float(self.value), "unit": self.unit}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Budget:
        value = float(data["value"])
        if data["unit"] in ("frames", "episodes"):
            value = int(value)
        return cls(value=value, unit=str(data["unit"]))
