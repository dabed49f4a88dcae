"""Bounds on what the arm is told to do: pure functions, applied to every target.

A target outside the workspace box is moved to its nearest point inside; a target farther from
the previous one than the speed bound allows in the elapsed time is approached along the
straight line at that speed. A jump in the commands (a glitch, a replayed message that slipped
through, a restarted leader whose handle sits elsewhere) is thus followed slowly, never
executed, whatever the arm's own controller would do with a step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class TipLimits:
    low_m: tuple[float, float, float] = (-0.06, -0.06, -0.025)
    """Lower corner of the tip's workspace box, relative to the home tip (the leader's
    workspace centre). The simulated home is 10 mm above the tissue surface: 15 mm is the
    deepest indentation allowed there (about 11 N in the simulated tissue)."""
    high_m: tuple[float, float, float] = (0.06, 0.06, 0.07)
    max_speed_m_s: float = 0.1
    """Fastest the target may move. Surgical tool motion is mostly below 50 mm/s; the
    peg transfer peaks at a few tens of mm/s."""

    def __post_init__(self) -> None:
        low, high = np.asarray(self.low_m, dtype=float), np.asarray(self.high_m, dtype=float)
        if low.shape != (3,) or high.shape != (3,) or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(f"low_m and high_m must be 3 finite numbers each, got {self.low_m}, {self.high_m}")
        if np.any(low >= high):
            raise ValueError(f"low_m must be below high_m on every axis, got {self.low_m}, {self.high_m}")
        if not (math.isfinite(self.max_speed_m_s) and self.max_speed_m_s > 0):
            raise ValueError(f"max_speed_m_s must be finite and > 0, got {self.max_speed_m_s}")

    @cached_property
    def low(self) -> np.ndarray:
        return np.asarray(self.low_m, dtype=float)

    @cached_property
    def high(self) -> np.ndarray:
        return np.asarray(self.high_m, dtype=float)


def bounded_target(previous_m: np.ndarray, requested_m: np.ndarray, dt_s: float,
                   limits: TipLimits) -> tuple[np.ndarray, bool]:
    """The next target: ``requested_m`` clipped to the box, then at most ``max_speed · dt``
    from ``previous_m`` (itself pulled into the box first). Returns it and whether it differs
    from the request. A non-finite request holds the previous target."""
    # Per sample at 2 kHz, so in plain floats: the same operations per component as numpy's
    # minimum/maximum and elementwise arithmetic on 3-vectors, without their call overhead.
    low, high = limits.low.tolist(), limits.high.tolist()
    previous = [min(max(p, lo), hi) for p, lo, hi in zip(np.asarray(previous_m, dtype=float).tolist(), low, high)]
    requested = np.asarray(requested_m, dtype=float).tolist()
    if not math.isfinite(requested[0] + requested[1] + requested[2]):
        return np.array(previous), True
    goal = [min(max(r, lo), hi) for r, lo, hi in zip(requested, low, high)]
    step = [g - p for g, p in zip(goal, previous)]
    distance = math.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
    reach = limits.max_speed_m_s * max(float(dt_s), 0.0)
    target = goal if distance <= reach else [p + d * (reach / distance) for p, d in zip(previous, step)]
    return np.array(target), target != requested
