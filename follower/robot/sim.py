"""A position-controlled arm that tracks tool-tip commands with a realistic lag.

The tip follows its target through a critically damped second-order response (bandwidth
``bandwidth_hz``, 8 Hz by default: about 40 ms of lag, typical of a cartesian velocity loop on a
collaborative arm such as the Kinova Gen3), with its speed limited to ``max_speed_m_s``. The
arm is stiff: contact forces do not deflect it. Without a fresh target it holds where it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.small import norm


@dataclass(frozen=True)
class SimRobotConfig:
    bandwidth_hz: float = 8.0
    max_speed_m_s: float = 0.25


@dataclass(frozen=True)
class RobotState:
    t_s: float
    tip_pos_m: np.ndarray
    tip_vel_m_s: np.ndarray
    quat_wxyz: np.ndarray
    """Orientation of the sensor frame in the world (z axis along the shaft, outward)."""


class SimRobot:
    def __init__(self, config: SimRobotConfig, start_tip_m: np.ndarray) -> None:
        self.config = config
        self.tip_pos_m = np.array(start_tip_m, dtype=float)
        self.tip_vel_m_s = np.zeros(3)
        self._target: np.ndarray | None = None

    def command(self, target_tip_m: np.ndarray | None) -> None:
        """New target (world frame); None holds the current position."""
        self._target = None if target_tip_m is None else np.array(target_tip_m, dtype=float)

    def step(self, dt_s: float) -> None:
        # In plain floats, component by component: the same operations as on 3-vectors, at 2 kHz
        # without numpy's call overhead; the speed is numpy's own norm of the new velocity.
        omega = 2.0 * math.pi * self.config.bandwidth_hz
        pos, vel0 = self.tip_pos_m.tolist(), self.tip_vel_m_s.tolist()
        damping = 2.0 * omega
        if self._target is None:
            acc = [-damping * v for v in vel0]  # brake to a hold
        else:
            stiffness = omega * omega
            acc = [stiffness * (g - x) - damping * v for g, x, v in zip(self._target.tolist(), pos, vel0)]
        vel = np.array([v + a * dt_s for v, a in zip(vel0, acc)])
        speed = norm(vel)
        if speed > self.config.max_speed_m_s:
            vel *= self.config.max_speed_m_s / speed
        self.tip_vel_m_s = vel
        self.tip_pos_m = np.array([x + v * dt_s for x, v in zip(pos, vel.tolist())])
