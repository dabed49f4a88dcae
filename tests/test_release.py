"""Letting go of the handle in contact: what each gate renders on a free handle."""

from __future__ import annotations

import numpy as np
import pytest

from nima_app.release import simulate_release
from shared.motion import MotionDefinition
from shared.nima import AxisModel, ImpedanceModel


def _spring_model() -> ImpedanceModel:
    """z: 600 N/m of indentation (u = p - anchor, pressing down is u < 0 → force up)."""
    free = AxisModel(1, np.zeros(3), np.array([-0.01, -0.1, -1.0]), np.array([0.01, 0.1, 1.0]), 0.0, 0.0, 0.0)
    z = AxisModel(1, np.array([-0.6, 0.0, 0.0]), np.array([-0.006, -0.1, -1.0]), np.array([0.0, 0.1, 1.0]), 0.0, 4.0, 0.0)
    return ImpedanceModel(axes=(free, free, z), motion_def=MotionDefinition.CONTACT_ONSET, reference_pos_m=np.zeros(3))


def test_deadman_release_renders_nothing() -> None:
    out = simulate_release(_spring_model(), np.array([0, 0, -0.005]), np.zeros(3), "deadman")
    assert out.peak_force_n == 0.0
    assert out.travel_m == 0.0


def test_inferred_release_cuts_the_force_within_milliseconds() -> None:
    out = simulate_release(_spring_model(), np.array([0, 0, -0.005]), np.zeros(3), "inferred")
    assert out.peak_force_n == pytest.approx(3.0, rel=0.05)
    assert out.time_to_below_0_05_n_s <= 0.01
    velocity = simulate_release(_spring_model(), np.array([0, 0, -0.005]), np.zeros(3), "velocity")
    assert velocity.peak_force_n == 0.0  # still hand: the velocity gate was already closed
    ungated = simulate_release(_spring_model(), np.array([0, 0, -0.005]), np.array([0, 0, 0.01]), "velocity")
    assert out.travel_m < ungated.travel_m / 3  # 4 ms of force against the spring's whole stroke


def test_velocity_gate_keeps_pushing_a_handle_released_in_motion() -> None:
    """The hazard the presence gate exists for: the freed handle moves, so the gate stays open."""
    start, v0 = np.array([0, 0, -0.005]), np.array([0, 0, -0.01])
    out = simulate_release(_spring_model(), start, v0, "velocity")
    coast = simulate_release(_spring_model(), start, v0, "deadman")
    assert coast.peak_force_n == 0.0
    assert out.time_to_below_0_05_n_s > 0.02  # until the spring has thrown the handle clear
    assert out.travel_m > 5 * coast.travel_m


def test_unknown_mode_is_rejected() -> None:
    with pytest.raises(ValueError):
        simulate_release(_spring_model(), np.zeros(3), np.zeros(3), "telepathy")
