"""The time grid every part of tlprob shares: step, history and horizons.

One frozen dataclass so that Δt = 0.2 s, τ = 2 s and the 5 s / 15 s horizons of the paper are
written down once (DESIGN.md: "configurable, never hard-coded in several places").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TimeGrid:
    """Discretisation of histories and forecasts.

    Attributes:
        dt: model step Δt, s (the paper's 0.2 s).
        history_steps: number of history samples n_τ, ending at the forecast origin t0 inclusive
            (10 samples at 0.2 s = the paper's τ = 2 s).
        horizon_steps: forecast steps N for the 5 s scenarios (25 at 0.2 s).
        long_horizon_steps: forecast steps for scenario GYR (75 at 0.2 s = 15 s).
        max_horizon_steps: the longest forecast :meth:`steps_for` accepts (300 at 0.2 s = 60 s: a
            full signal cycle and more; four times the longest horizon the policies are scored on).
    """

    dt: float = 0.2
    history_steps: int = 10
    horizon_steps: int = 25
    long_horizon_steps: int = 75
    max_horizon_steps: int = 300

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"The 'dt' parameter of TimeGrid must be > 0. Got {self.dt!r} instead.")
        for name in ("history_steps", "horizon_steps", "long_horizon_steps", "max_horizon_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"The {name!r} parameter of TimeGrid must be an int >= 1. Got {value!r} instead.")

    @property
    def history_s(self) -> float:
        """Span covered by the history samples, s (t0 - (n_τ - 1)·Δt .. t0)."""
        return (self.history_steps - 1) * self.dt

    @property
    def horizon_s(self) -> float:
        """Short forecast horizon T, s."""
        return self.horizon_steps * self.dt

    @property
    def long_horizon_s(self) -> float:
        """Long (GYR) forecast horizon, s."""
        return self.long_horizon_steps * self.dt

    @property
    def max_horizon_s(self) -> float:
        """Longest forecast horizon, s."""
        return self.max_horizon_steps * self.dt

    def steps_for(self, horizon_s: float) -> int:
        """Number of Δt steps in ``horizon_s`` seconds.

        Raises:
            ValueError: the horizon is not a finite, positive multiple of Δt of at most
                :attr:`max_horizon_s`.
        """
        real = isinstance(horizon_s, (int, float, np.number)) and not isinstance(horizon_s, bool)
        ratio = float(horizon_s) / self.dt if real else float("nan")
        steps = round(ratio) if np.isfinite(ratio) else 0
        if not 1 <= steps <= self.max_horizon_steps or abs(steps * self.dt - float(horizon_s)) > 1e-6:
            raise ValueError(
                f"The 'horizon' must be a multiple of dt={self.dt} s in [{self.dt}, {self.max_horizon_s:g}] s. "
                f"Got {horizon_s!r} instead."
            )
        return steps


DEFAULT_GRID = TimeGrid()
