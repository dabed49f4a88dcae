"""When a motion command is worth sending: a perceptual deadband with a keep-alive.

The leader's handle is sampled at 1 kHz, and most consecutive samples differ by less than
anything the follower's arm could show. A command goes out when (Hinterseer, Steinbach et al.,
perceptual deadband coding of haptic data, IEEE TSP 2008; the IEEE 1918.1.1 family):

* the position has moved more than ``position_m`` from the last one sent, or
* the velocity differs from the last one sent by more than ``velocity_fraction`` of it (Weber's
  law on velocity), or ``velocity_floor_m_s`` near rest, or
* the orientation has turned more than ``angle_rad``, or the grip moved more than ``grip``, or
* the clutch or the hand's hold changed (always at once: they make the arm hold), or
* ``keepalive_s`` has passed without a command (below the follower's 0.1 s staleness limit,
  so a still hand never makes the arm hold).

The follower holds the last command between messages. ``position_m = 0`` turns the deadband
off: every sample is sent. By default (``when="law"``) it applies only while the model the
leader renders carries a long-memory law: that is the configuration the lab measures its cost
for as −1.2 … +5.2 % of contact error (below 5 % in 11 of 12 seed and round-trip cases),
whereas the thesis' window alone, identified against these commands, loses 8–10 % at zero delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.small import norm


@dataclass(frozen=True)
class DeadbandConfig:
    position_m: float = 1e-4
    """0: off, send every tick."""
    when: str = "law"
    """``law``: only while the model in use carries a long-memory law (and never for DFR, which
    has no model); ``always``: whatever the leader renders."""
    velocity_fraction: float = 0.1
    velocity_floor_m_s: float = 0.002
    angle_rad: float = math.radians(0.5)
    grip: float = 0.01
    keepalive_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("position_m", "velocity_fraction", "velocity_floor_m_s", "angle_rad", "grip"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"motion deadband: {name} must be >= 0, got {value}")
        if self.when not in ("law", "always"):
            raise ValueError(f"motion deadband: when must be law or always, got {self.when!r}")
        if not (0 < self.keepalive_s < 0.1):
            raise ValueError(f"motion deadband: keepalive_s must be in (0, 0.1) s, below the follower's "
                             f"staleness limit, got {self.keepalive_s}")

    @property
    def enabled(self) -> bool:
        return self.position_m > 0


class MotionDeadband:
    def __init__(self, config: DeadbandConfig) -> None:
        self.config = config
        self._sent: tuple | None = None
        self.suppressed = 0
        """Samples not sent, since start."""

    def should_send(self, t_s: float, pos_m: np.ndarray, vel_m_s: np.ndarray, quat_wxyz: np.ndarray, grip: float,
                    clutch: bool, held: bool, law: bool = True) -> bool:
        """Whether this sample goes out; when it does, it becomes the reference of the next.
        ``law``: the model the leader renders carries a long-memory law."""
        if not self.config.enabled or (self.config.when == "law" and not law):  # off: every sample
            self._sent = None
            return True
        sample = (t_s, np.array(pos_m, dtype=float), np.array(vel_m_s, dtype=float), np.array(quat_wxyz, dtype=float),
                  float(grip), bool(clutch), bool(held))
        if self._sent is None or self._felt(sample):
            self._sent = sample
            return True
        self.suppressed += 1
        return False

    def _felt(self, sample: tuple) -> bool:
        cfg = self.config
        t, pos, vel, quat, grip, clutch, held = sample
        t0, pos0, vel0, quat0, grip0, clutch0, held0 = self._sent
        if clutch != clutch0 or held != held0 or t - t0 >= cfg.keepalive_s - 1e-9:
            return True
        if norm(pos - pos0) > cfg.position_m or abs(grip - grip0) > cfg.grip:
            return True
        if norm(vel - vel0) > max(cfg.velocity_fraction * norm(vel0), cfg.velocity_floor_m_s):
            return True
        cos_half = min(abs(float(np.dot(quat, quat0))), 1.0)  # the angle between two unit quaternions
        return 2.0 * math.acos(cos_half) > cfg.angle_rad
