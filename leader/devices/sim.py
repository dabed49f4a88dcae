"""A simulated Omega.7-class handle held by a simulated operator's hand.

The drop-in for the real device in tests and hardware-free runs (ros2_control's mock hardware,
lerobot's fake buses): the same ``HapticDevice`` protocol, chosen by config. The handle is a
point mass with viscous drag inside the device's cylindrical workspace; the hand is a
mass-spring-damper pulling it along an intended path. This is enough to show what matters to
force rendering: a held handle is stiff and heavy (a rendered force displaces it by about
F/k_hand), a released one is light and flies off under the same force (F/m_handle) until it
hits the workspace stop.

Nothing here is random: the same path and commands give the same trajectory, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from leader.devices.base import DeviceBase, DeviceState, safe_force

IntendedMotion = tuple[np.ndarray, np.ndarray, np.ndarray, bool]
Path = Callable[[float], IntendedMotion]
"""``path(t_s) -> (pos_m (3,), vel_m_s (3,), acc_m_s2 (3,), holding)``: where the operator
means the handle to be at t, and whether the hand is on it."""

_IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def _check_positive(obj: object, names: tuple[str, ...], allow_zero: tuple[str, ...] = ()) -> None:
    for name in names:
        value = getattr(obj, name)
        ok = value >= 0 if name in allow_zero else value > 0
        if not (ok and math.isfinite(value)):
            raise ValueError(f"{name} must be {'>= 0' if name in allow_zero else '> 0'} and finite, got {value}")


@dataclass(frozen=True)
class SimDeviceConfig:
    """The handle's mechanics. Values marked *data sheet* are from the Force Dimension omega.7
    product data sheet (translation workspace, forces, resolution); the rest are estimates."""

    workspace_radius_m: float = 0.08
    """Data sheet: translation workspace ∅ 160 mm × 110 mm, modelled as a cylinder about z."""
    workspace_height_m: float = 0.11
    """Data sheet: the 110 mm of the workspace, centred on the origin (z in ±55 mm)."""
    max_force_n: float = 12.0
    """Data sheet: continuous translational force 12.0 N. ``command`` clamps to it."""
    resolution_m: float = 1e-5
    """Data sheet: translation resolution 0.01 mm. ``read`` quantises positions to it."""
    handle_mass_kg: float = 0.3
    """Not on the data sheet: an estimate of the apparent moving mass at the handle of a
    delta-type device (a few hundred grams; the same figure as ``ReleaseConfig``)."""
    drag_n_s_m: float = 0.5
    """Estimate: viscous friction of the linkage, small against the hand's damping."""
    rate_hz: float = 1000.0
    """Nominal haptic rate: ``step()`` without an argument advances 1 / rate_hz."""
    max_substep_s: float = 5e-4
    """Longest integration step. Semi-implicit Euler is stable for ω·h < 2; at 0.5 ms this
    holds up to ω = 4000 rad/s, far above the hand (≈ 20 rad/s) and stiff virtual walls
    rendered at 1 kHz (1000 N/m on 0.3 kg: ≈ 58 rad/s)."""

    def __post_init__(self) -> None:
        _check_positive(
            self,
            ("workspace_radius_m", "workspace_height_m", "max_force_n", "resolution_m",
             "handle_mass_kg", "drag_n_s_m", "rate_hz", "max_substep_s"),
            allow_zero=("drag_n_s_m",),
        )


@dataclass(frozen=True)
class HandConfig:
    """The operator's hand and arm holding a stylus, as a mass-spring-damper about the intended
    path. Order-of-magnitude values, of the size reported for the human arm and wrist holding a
    handle (Hogan 1985, "The mechanics of multi-joint posture and movement control"; Kuchenbecker,
    Park and Niemeyer 2003, "Characterizing the human wrist for improved haptic interaction"):
    a relaxed grip is a few hundred N/m and a few tens of N·s/m, with the effective mass of the
    hand and forearm at the handle below a kilogram. Real operators vary by several times."""

    mass_kg: float = 0.5
    """Effective mass the hand adds to the handle while holding it."""
    stiffness_n_m: float = 300.0
    """Grip-and-arm stiffness about the intended position."""
    damping_n_s_m: float = 15.0
    """Grip-and-arm damping about the intended velocity (with 0.8 kg in all, ζ ≈ 0.5)."""

    def __post_init__(self) -> None:
        _check_positive(self, ("mass_kg", "stiffness_n_m", "damping_n_s_m"), allow_zero=("damping_n_s_m",))


def still_path(pos_m: np.ndarray, holding: bool = True) -> Path:
    """An intended motion that stays at ``pos_m``: the hand resting on (or away from) the handle."""
    pos = np.array(pos_m, dtype=float)
    zero = np.zeros(3)

    def path(t_s: float) -> IntendedMotion:
        return pos, zero, zero, holding

    return path


class SimOperatorHand:
    """The force the operator's hand puts on the handle as it follows the intended path."""

    def __init__(self, config: HandConfig, path: Path) -> None:
        self.config = config
        self.path = path
        self._last: tuple[float, IntendedMotion] | None = None
        """The newest time asked about and the path there: a sub-step asks twice."""

    def intended(self, t_s: float) -> IntendedMotion:
        if self._last is not None and self._last[0] == t_s:
            return self._last[1]
        pos, vel, acc, holding = self.path(t_s)
        motion = np.asarray(pos, dtype=float), np.asarray(vel, dtype=float), np.asarray(acc, dtype=float), bool(holding)
        self._last = (t_s, motion)
        return motion

    def holding(self, t_s: float) -> bool:
        return self.intended(t_s)[3]

    def mass_kg(self, t_s: float) -> float:
        """Mass the hand adds to the handle at t: its own while holding, none once let go.

        A method, not a property: the answer depends on the time."""
        return self.config.mass_kg if self.holding(t_s) else 0.0

    def force_on_handle(self, t_s: float, pos_m: np.ndarray, vel_m_s: np.ndarray) -> np.ndarray:
        """k (p_int − p) + b (v_int − v) + m_hand a_int while holding, else zero.

        The feed-forward m_hand·a_int is the force that accelerates the hand's own mass along the
        path: with no rendered force the spring and damper then only have to correct for the
        handle's mass and drag, and the handle follows the path to within about a millimetre at
        hand-like speeds. What the spring stretches beyond that is the rendered force the
        operator feels and resists."""
        return np.array(self.push_n(t_s, pos_m, vel_m_s))

    def push_n(self, t_s: float, pos_m, vel_m_s) -> list[float]:
        """``force_on_handle`` as three floats, computed component by component in the same order
        (the handle's physics runs it every sub-step)."""
        pos_int, vel_int, acc_int, holding = self.intended(t_s)
        if not holding:
            return [0.0, 0.0, 0.0]
        cfg = self.config
        k, b, m = cfg.stiffness_n_m, cfg.damping_n_s_m, cfg.mass_kg
        pos = pos_m.tolist() if isinstance(pos_m, np.ndarray) else [float(x) for x in pos_m]
        vel = vel_m_s.tolist() if isinstance(vel_m_s, np.ndarray) else [float(v) for v in vel_m_s]
        return [k * (pi - p) + b * (vi - v) + m * ai
                for pi, p, vi, v, ai in zip(pos_int.tolist(), pos, vel_int.tolist(), vel, acc_int.tolist())]


def in_workspace(pos_m: np.ndarray, radius_m: float, height_m: float, tol_m: float = 0.0) -> bool:
    """Whether the point is inside the cylinder (axis z, centred at the origin)."""
    x, y, z = (float(c) for c in pos_m)
    return math.hypot(x, y) <= radius_m + tol_m and abs(z) <= height_m / 2 + tol_m


def constrain_to_workspace(
    pos_m: np.ndarray, vel_m_s: np.ndarray, radius_m: float, height_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """A hard stop at the workspace boundary: a point outside the cylinder is projected back
    onto it and the velocity loses its outward component (the linkage hits its mechanical
    limit; no bounce, the tangential motion carries on)."""
    pos = np.array(pos_m, dtype=float)
    vel = np.array(vel_m_s, dtype=float)
    r = math.hypot(pos[0], pos[1])
    if r > radius_m:
        normal = pos[:2] / r
        pos[:2] = normal * radius_m
        outward = float(vel[:2] @ normal)
        if outward > 0.0:
            vel[:2] -= outward * normal
    half = height_m / 2
    if pos[2] > half or pos[2] < -half:
        side = 1.0 if pos[2] > 0 else -1.0
        pos[2] = side * half
        if vel[2] * side > 0.0:
            vel[2] = 0.0
    return pos, vel


def quantise(pos_m: np.ndarray, resolution_m: float) -> np.ndarray:
    """The reading an encoder chain of this resolution gives: the nearest multiple of it."""
    return np.round(np.asarray(pos_m, dtype=float) / resolution_m) * resolution_m


class SimHapticDevice(DeviceBase):
    """``HapticDevice`` for a simulated handle held by a ``SimOperatorHand``.

    The loop calls ``read``, computes a force, ``command``s it and then ``step``s the physics by
    the tick (on hardware the world does that part). The commanded force is held constant over
    the step, as a real device's DAC holds it until the next command.
    """

    def __init__(self, config: SimDeviceConfig | None, hand: SimOperatorHand, start_pos_m: np.ndarray | None = None) -> None:
        self.config = config or SimDeviceConfig()
        self.hand = hand
        self._start_pos_m = None if start_pos_m is None else np.array(start_pos_m, dtype=float)
        if self._start_pos_m is not None and self._start_pos_m.shape != (3,):
            raise ValueError(f"start_pos_m must have shape (3,), got {self._start_pos_m.shape}")
        self._connected = False
        self._ever_connected = False
        self._t_s = 0.0
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._force = np.zeros(3)

    # ------------------------------------------------------------------ protocol

    @property
    def max_force_n(self) -> float:
        return self.config.max_force_n

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Start the clock at the path's t = 0 with the handle where the hand means it to be.

        The handle starts with the path's velocity if the hand holds it (no start-up jerk),
        at rest otherwise. Connecting again restarts the simulation."""
        pos_int, vel_int, _, holding = self.hand.intended(0.0)
        pos = pos_int if self._start_pos_m is None else self._start_pos_m
        cfg = self.config
        if not in_workspace(pos, cfg.workspace_radius_m, cfg.workspace_height_m):
            raise ValueError(f"start position {pos} is outside the device workspace")
        self._t_s = 0.0
        self._pos = np.array(pos, dtype=float)
        self._vel = np.array(vel_int, dtype=float) if holding else np.zeros(3)
        self._force = np.zeros(3)
        self._connected = True
        self._ever_connected = True

    def read(self) -> DeviceState:
        """The handle now: position quantised to the resolution, the velocity as an ideal
        estimator would give it (the simulation's own), identity orientation, open grip."""
        self._require_connected("read")
        return DeviceState(
            t_s=self._t_s,
            pos_m=quantise(self._pos, self.config.resolution_m),
            vel_m_s=self._vel,
            quat_wxyz=_IDENTITY_QUAT,
            grip=0.0,
            held=self.hand.holding(self._t_s),
        )

    def command(self, force_n: np.ndarray) -> None:
        """Apply this force from now until the next command, limited by ``safe_force``."""
        self._require_connected("command")
        self._force = safe_force(force_n, self.config.max_force_n)

    def close(self) -> None:
        """Zero the force and disconnect. Safe to call more than once."""
        self._force = np.zeros(3)
        self._connected = False

    # ------------------------------------------------------------------ simulation

    @property
    def t_s(self) -> float:
        """The device clock: 0 at connect, advanced by ``step``."""
        return self._t_s

    @property
    def true_pos_m(self) -> np.ndarray:
        """Unquantised handle position, for evaluation only (a real device has no such thing)."""
        return self._pos.copy()

    @property
    def true_vel_m_s(self) -> np.ndarray:
        return self._vel.copy()

    @property
    def commanded_force_n(self) -> np.ndarray:
        """The force being applied, after the ``safe_force`` guard."""
        return self._force.copy()

    def step(self, dt_s: float | None = None) -> None:
        """Advance the physics by ``dt_s`` (default one tick, 1 / rate_hz).

        Semi-implicit (symplectic) Euler in sub-steps of at most ``max_substep_s``: velocity
        first from the force at the start of the sub-step, then position from the new velocity;
        then the workspace stop. Total mass is the handle's plus the hand's while it holds."""
        self._require_connected("step")
        cfg = self.config
        dt = 1.0 / cfg.rate_hz if dt_s is None else float(dt_s)
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        if dt == 0.0:
            return
        n = max(1, math.ceil(dt / cfg.max_substep_s - 1e-9))  # 1 ms / 0.5 ms is 2, not 3
        h = dt / n
        # In plain floats, component by component: the same operations as on 3-vectors (the
        # simulated hand runs every tick, and numpy on 3-vectors costs more in calls than in
        # arithmetic); only a sub-step that reaches the workspace's edge goes through numpy.
        pos, vel, start = self._pos.tolist(), self._vel.tolist(), self._t_s
        applied, drag = self._force.tolist(), cfg.drag_n_s_m
        hand = self.hand
        for k in range(n):
            t = start + k * h
            mass = cfg.handle_mass_kg + hand.mass_kg(t)
            pushed = hand.push_n(t, pos, vel)
            force = [a + b - drag * v for a, b, v in zip(applied, pushed, vel)]
            vel = [v + (h / mass) * f for v, f in zip(vel, force)]
            pos = [x + h * v for x, v in zip(pos, vel)]
            if math.hypot(pos[0], pos[1]) > cfg.workspace_radius_m or abs(pos[2]) > cfg.workspace_height_m / 2:
                pos, vel = (a.tolist() for a in constrain_to_workspace(np.array(pos), np.array(vel), cfg.workspace_radius_m,
                                                                      cfg.workspace_height_m))
        pos, vel = np.array(pos), np.array(vel)
        # Rounded to the nanosecond: a running sum of 1 ms steps must not drift behind the
        # clock of whoever drives the device (a release at 8.0 s happens at the 8000th step).
        self._pos, self._vel, self._t_s = pos, vel, round(start + dt, 9)

    def _require_connected(self, action: str) -> None:
        if not self._connected:
            state = "after close()" if self._ever_connected else "before connect()"
            raise RuntimeError(f"SimHapticDevice: cannot {action} {state}; call connect() first")
