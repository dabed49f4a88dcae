"""What every leader device offers: connect, read, command, close, and a force guard.

``DeviceBase`` (``shared/device.py``) makes a device a context manager that closes (zero force)
however the block ends.

The shape follows lerobot's teleoperators and CHAI3D's device layer: the device reports its
state and applies a force, nothing more. What force to render is the renderer's business
(``shared.nima.ForceRenderer``); this module only makes sure that whatever reaches the motors
is finite and within the device's rating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from shared.device import DeviceBase, frozen_array  # noqa: F401 - DeviceBase: the leader's devices take it from here
from shared.small import all_finite, norm

QUAT_NORM_TOLERANCE = 1e-6
"""How far |q| may be from 1: SDK quaternions come from rotation matrices in float64."""


@dataclass(frozen=True)
class DeviceState:
    """One reading of the handle, in the device's base frame (SI units)."""

    t_s: float
    """Device clock at the reading."""
    pos_m: np.ndarray
    """Handle position (3,)."""
    vel_m_s: np.ndarray
    """Handle linear velocity (3,)."""
    quat_wxyz: np.ndarray
    """Handle orientation as a unit quaternion (4,), scalar first."""
    grip: float
    """Gripper closure, 0 (open) to 1 (closed)."""
    held: bool
    """The operator's hand is on the handle (deadman / presence sensor). The renderer's
    presence gate renders nothing when this is False."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.t_s):
            raise ValueError(f"t_s must be finite, got {self.t_s}")
        object.__setattr__(self, "pos_m", frozen_array(self.pos_m, (3,), "pos_m"))
        object.__setattr__(self, "vel_m_s", frozen_array(self.vel_m_s, (3,), "vel_m_s"))
        quat = frozen_array(self.quat_wxyz, (4,), "quat_wxyz")
        if abs(norm(quat) - 1.0) > QUAT_NORM_TOLERANCE:
            raise ValueError(f"quat_wxyz must be a unit quaternion, got |q| = {np.linalg.norm(quat)}")
        object.__setattr__(self, "quat_wxyz", quat)
        if not 0.0 <= self.grip <= 1.0:
            raise ValueError(f"grip must be in [0, 1], got {self.grip}")
        object.__setattr__(self, "held", bool(self.held))


@runtime_checkable
class HapticDevice(Protocol):
    """A handle the leader reads and pushes on, once per haptic tick.

    ``command`` holds the force until the next call (zero-order hold); ``close`` leaves the
    device applying no force. ``isinstance`` checks only that the members exist.
    """

    max_force_n: float
    """Largest force [N] the device applies; ``command`` clamps to it."""

    def connect(self) -> None: ...

    def read(self) -> DeviceState: ...

    def command(self, force_n: np.ndarray) -> None: ...

    def close(self) -> None: ...


def safe_force(force_n: np.ndarray, max_force_n: float) -> np.ndarray:
    """The force a device may apply: |f| ≤ ``max_force_n`` with the direction kept; zero if
    any component is not finite.

    The renderer limits its output too; this is the last guard before the motors, so that a
    bug upstream (a NaN from a bad model, a sign slip) cannot exceed the device's rating.
    """
    if not (max_force_n >= 0.0 and math.isfinite(max_force_n)):
        raise ValueError(f"max_force_n must be finite and >= 0, got {max_force_n}")
    force = np.array(force_n, dtype=float)
    if force.shape != (3,):
        raise ValueError(f"force_n must have shape (3,), got {force.shape}")
    if not all_finite(force):
        return np.zeros(3)
    norm = math.hypot(*force.tolist())  # no overflow for huge finite components, unlike sqrt(f·f)
    return force * (max_force_n / norm) if norm > max_force_n else force
