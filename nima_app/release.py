"""What each gate does when the surgeon lets go of the handle in contact: kick-back, measured.

A released handle is a free mass (plus the device's own viscous drag) pushed by whatever force
the leader still renders. Starting from the hand's state at the moment of release, the leader
loop is run at 1 kHz against the model identified up to that moment, with

* ``presence`` and a deadman input: the gate closes at the release itself;
* ``presence`` with release inferred by ``ReleaseDetector`` (no deadman switch);
* ``velocity``: the thesis' gate, open while the handle moves faster than 1 mm/s.

The figures are the peak force after release, how far the handle travels in the next 0.5 s,
and how long until the force stays below 0.05 N (the whole 0.5 s, and ``settled`` False, when it
is still above at the end: a lower bound).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.motion import MotionConfig, MotionTracker
from shared.nima import ForceRenderer, Gate, ImpedanceModel, ReleaseConfig, ReleaseDetector, RenderConfig, leader_basis

RATE_HZ = 1000.0
DEVICE_DAMPING_N_S_M = 0.5
"""Viscous drag of the free handle (order of magnitude for a delta-type haptic device)."""


@dataclass(frozen=True)
class ReleaseOutcome:
    peak_force_n: float
    travel_m: float
    time_to_below_0_05_n_s: float
    settled: bool
    """False when the force was still above 0.05 N at the end of the simulated interval."""


def simulate_release(model: ImpedanceModel, pos_m: np.ndarray, vel_m_s: np.ndarray, mode: str,
                     duration_s: float = 0.5, motion: MotionConfig | None = None,
                     release: ReleaseConfig | None = None) -> ReleaseOutcome:
    """Run the leader on a freed handle; ``mode`` is 'deadman', 'inferred' or 'velocity'."""
    if mode not in ("deadman", "inferred", "velocity"):
        raise ValueError(f"unknown release mode {mode!r}")
    release = release or ReleaseConfig()
    renderer = ForceRenderer(RenderConfig(gate=Gate.VELOCITY if mode == "velocity" else Gate.PRESENCE))
    tracker = MotionTracker(motion or MotionConfig(definition=model.motion_def, increment_s=model.increment_s), keep_history=True)
    detector = ReleaseDetector(release)
    dt = 1.0 / RATE_HZ
    p, v = np.array(pos_m, dtype=float), np.array(vel_m_s, dtype=float)
    # Let the tracker see the hand's recent motion so derivatives start where the hand left them.
    for k in range(300, 0, -1):
        tracker.update(-k * dt, p - v * k * dt)
    accel = np.zeros(3)
    force = np.zeros(3)
    for k in range(20):  # the hand still holds: the force the surgeon felt before letting go
        force = renderer.step(-(20 - k) * dt, model, 0.0, leader_basis(model, tracker.kinematics, tracker.increment()),
                              float(np.linalg.norm(v)), True)
    start = p.copy()
    peak, travel, last_above, magnitude = 0.0, 0.0, -1.0, 0.0
    steps = int(duration_s * RATE_HZ)
    for k in range(steps):
        t = k * dt
        kin = tracker.update(t, p)
        speed = float(np.linalg.norm(kin[1]))
        if mode == "deadman":
            held = False
        elif mode == "inferred":
            held = detector.update(t, force, accel, speed)
        else:
            held = True
        force = renderer.step(t, model, 0.0, leader_basis(model, kin, tracker.increment()), speed, held)
        accel = (force - DEVICE_DAMPING_N_S_M * v) / release.handle_mass_kg
        v = v + accel * dt
        p = p + v * dt
        magnitude = float(np.linalg.norm(force))
        peak = max(peak, magnitude)
        travel = max(travel, float(np.linalg.norm(p - start)))
        if magnitude >= 0.05:
            last_above = t
    return ReleaseOutcome(peak, travel, last_above + dt if last_above >= 0 else 0.0, magnitude < 0.05)
