"""What every real arm offers: connect, read, command a pose (or a twist), hold, close.

The shape follows lerobot's robots and ros2_control's hardware interfaces: the arm reports its
tool pose and velocity and takes a setpoint, nothing more; the loop around it is the service's.
The safety math is pure and lives here, outside any driver (lerobot's
``ensure_safe_goal_position``): ``limit_pose_step`` bounds how far a setpoint may move in one
tick and keeps it inside a workspace box, ``twist_toward`` turns a pose error into a velocity
command within the same bounds, and ``limit_twist`` bounds a velocity command given directly.

Poses are in the arm's base frame, SI units, quaternions scalar first (w, x, y, z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from shared.device import DeviceBase, frozen_array
from shared.geometry import quat_from_rotation_vector, quat_multiply, rotation_vector
from shared.nima import limit_norm

QUAT_NORM_TOLERANCE = 1e-6
"""How far |q| may be from 1: quaternions from SDK Euler angles or matrices in float64."""


class ArmError(RuntimeError):
    """The arm refused a request or the link to it failed; the message says which step."""


class StaleFeedbackError(ArmError):
    """A motion command refused because the arm's last reading is older than the adapter
    allows: the arm has been stopped, and a command after a fresh ``read`` goes through."""


@dataclass(frozen=True)
class ArmPose:
    """Tool pose in the arm's base frame."""

    pos_m: np.ndarray
    """Tool position (3,)."""
    quat_wxyz: np.ndarray
    """Tool orientation, unit quaternion (4,), scalar first."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_m", frozen_array(self.pos_m, (3,), "pos_m"))
        quat = frozen_array(self.quat_wxyz, (4,), "quat_wxyz")
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise ValueError(f"quat_wxyz must be a unit quaternion, got |q| = {norm}")
        object.__setattr__(self, "quat_wxyz", quat)


@dataclass(frozen=True)
class ArmFeedback:
    """One reading of the arm."""

    t_s: float
    """Host monotonic clock at the reading."""
    pose: ArmPose
    lin_vel_m_s: np.ndarray
    """Tool linear velocity (3,), base frame."""
    ang_vel_rad_s: np.ndarray
    """Tool angular velocity (3,)."""
    joint_pos_rad: np.ndarray | None = None
    """Joint positions (n,), when the arm reports them."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.t_s):
            raise ValueError(f"t_s must be finite, got {self.t_s}")
        object.__setattr__(self, "lin_vel_m_s", frozen_array(self.lin_vel_m_s, (3,), "lin_vel_m_s"))
        object.__setattr__(self, "ang_vel_rad_s", frozen_array(self.ang_vel_rad_s, (3,), "ang_vel_rad_s"))
        if self.joint_pos_rad is not None:
            joints = np.asarray(self.joint_pos_rad, dtype=float)
            object.__setattr__(self, "joint_pos_rad", frozen_array(joints, (joints.size,), "joint_pos_rad"))


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the arm's base frame that the tool must not leave."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo = np.asarray(self.min_m, dtype=float)
        hi = np.asarray(self.max_m, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(f"workspace box corners must have 3 components, got {self.min_m} and {self.max_m}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"workspace box needs finite min_m <= max_m, got {self.min_m} and {self.max_m}")

    def clamp(self, pos_m: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(pos_m, dtype=float), self.min_m, self.max_m)

    def contains(self, pos_m: np.ndarray, tol_m: float = 0.0) -> bool:
        pos = np.asarray(pos_m, dtype=float)
        return bool(np.all(pos >= np.asarray(self.min_m) - tol_m) and np.all(pos <= np.asarray(self.max_m) + tol_m))


@runtime_checkable
class Arm(Protocol):
    """A tool-tip-controlled arm, read and commanded once per control tick.

    ``command_pose`` moves toward the pose within the arm's speed limits and workspace;
    ``hold`` stops where the arm is; ``close`` stops and releases the connection.
    """

    def connect(self) -> None: ...

    def read(self) -> ArmFeedback: ...

    def command_pose(self, target: ArmPose) -> None: ...

    def command_twist(self, lin_vel_m_s: np.ndarray, ang_vel_rad_s: np.ndarray) -> None: ...

    def hold(self) -> None: ...

    def close(self) -> None: ...


class ArmBase(DeviceBase):
    """Makes an arm a context manager: ``with Arm(cfg) as arm:`` connects, and closes (stop,
    session released) however the block ends."""


# --------------------------------------------------------------------------- safety math


def _check_limit(value: float, name: str) -> None:
    if not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be finite and > 0, got {value}")


def limit_pose_step(
    current: ArmPose,
    target: ArmPose,
    max_speed_m_s: float,
    max_angular_speed_rad_s: float,
    dt_s: float,
    workspace_box: WorkspaceBox,
) -> ArmPose:
    """The setpoint for the next ``dt_s``: toward ``target`` with its position clamped into
    ``workspace_box``, moved at most ``max_speed_m_s·dt_s`` and turned at most
    ``max_angular_speed_rad_s·dt_s`` from ``current``.

    The step runs along the straight segment from the current position to the clamped target,
    so from a position inside the (convex) box every setpoint stays inside. A current position
    outside the box (an arm switched on out of bounds) is brought back at the speed limit, not
    by a jump. Orientation turns along the shortest great-circle path.
    """
    _check_limit(max_speed_m_s, "max_speed_m_s")
    _check_limit(max_angular_speed_rad_s, "max_angular_speed_rad_s")
    _check_limit(dt_s, "dt_s")
    goal = workspace_box.clamp(target.pos_m)
    delta = goal - current.pos_m
    distance = math.hypot(*delta.tolist())
    max_step = max_speed_m_s * dt_s
    pos = goal if distance <= max_step else current.pos_m + delta * (max_step / distance)

    rotvec = rotation_vector(current.quat_wxyz, target.quat_wxyz)
    angle = math.sqrt(float(rotvec @ rotvec))
    max_turn = max_angular_speed_rad_s * dt_s
    if angle <= max_turn:
        quat = np.array(target.quat_wxyz)
    else:
        quat = quat_multiply(quat_from_rotation_vector(rotvec * (max_turn / angle)), current.quat_wxyz)
    return ArmPose(pos_m=pos, quat_wxyz=quat / np.linalg.norm(quat))


def twist_toward(
    current: ArmPose,
    target: ArmPose,
    lin_gain_1_s: float,
    ang_gain_1_s: float,
    max_speed_m_s: float,
    max_angular_speed_rad_s: float,
    workspace_box: WorkspaceBox,
) -> tuple[np.ndarray, np.ndarray]:
    """Proportional velocity command toward the target, saturated: (v [m/s], ω [rad/s]).

    v = K_lin·(clamp(p_target) − p) and ω = K_ang·r(q → q_target), each capped at its limit
    with the direction kept. This is ``limit_pose_step`` over a horizon of 1/K divided by that
    horizon, so the velocity command obeys exactly the same speed and workspace bounds as a
    stepped setpoint: far from the target the arm moves at the limit, near it the error decays
    with time constant 1/K.
    """
    _check_limit(lin_gain_1_s, "lin_gain_1_s")
    _check_limit(ang_gain_1_s, "ang_gain_1_s")
    lin = limit_pose_step(current, target, max_speed_m_s, max_angular_speed_rad_s, 1.0 / lin_gain_1_s, workspace_box)
    ang = limit_pose_step(current, target, max_speed_m_s, max_angular_speed_rad_s, 1.0 / ang_gain_1_s, workspace_box)
    lin_vel = (lin.pos_m - current.pos_m) * lin_gain_1_s
    ang_vel = rotation_vector(current.quat_wxyz, ang.quat_wxyz) * ang_gain_1_s
    return limit_norm(lin_vel, max_speed_m_s), limit_norm(ang_vel, max_angular_speed_rad_s)


def limit_twist(
    pos_m: np.ndarray,
    lin_vel_m_s: np.ndarray,
    ang_vel_rad_s: np.ndarray,
    max_speed_m_s: float,
    max_angular_speed_rad_s: float,
    dt_s: float,
    workspace_box: WorkspaceBox,
) -> tuple[np.ndarray, np.ndarray]:
    """A velocity command made safe: speeds capped, and no motion that would carry the tool
    out of the box within ``dt_s`` (the component toward a wall shrinks to what reaches it).

    Not finite → zero: a NaN twist from upstream stops the arm instead of reaching the wire.
    """
    _check_limit(max_speed_m_s, "max_speed_m_s")
    _check_limit(max_angular_speed_rad_s, "max_angular_speed_rad_s")
    _check_limit(dt_s, "dt_s")
    lin = np.array(lin_vel_m_s, dtype=float)
    ang = np.array(ang_vel_rad_s, dtype=float)
    if lin.shape != (3,) or ang.shape != (3,):
        raise ValueError(f"twist components must have shape (3,), got {lin.shape} and {ang.shape}")
    if not (np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))):
        return np.zeros(3), np.zeros(3)
    pos = np.asarray(pos_m, dtype=float)
    lin = limit_norm(lin, max_speed_m_s)
    lin = (workspace_box.clamp(pos + lin * dt_s) - pos) / dt_s
    return limit_norm(lin, max_speed_m_s), limit_norm(ang, max_angular_speed_rad_s)
