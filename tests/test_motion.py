"""The motion variable: derivatives, the two definitions, batch vs streaming equality."""

from __future__ import annotations

import numpy as np
import pytest

from shared.motion import (
    Differentiator,
    KinematicsHistory,
    MotionConfig,
    MotionDefinition,
    MotionTracker,
    anchored_basis,
    increment_basis,
    kinematics,
)


def _trajectory(n: int = 4000, rate_hz: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / rate_hz
    pos = np.stack([0.01 * np.sin(2 * np.pi * 0.5 * t), 0.005 * t, -0.002 * np.cos(2 * np.pi * 1.1 * t)], axis=1)
    return t, pos


def test_differentiator_tracks_a_constant_velocity() -> None:
    diff = Differentiator(cutoff_hz=30.0)
    for k in range(2000):
        v, a = diff.update(k * 1e-3, np.array([0.01 * k * 1e-3, 0.0, -0.02 * k * 1e-3]))
    assert v == pytest.approx([0.01, 0.0, -0.02], rel=1e-6, abs=1e-9)
    assert np.all(np.abs(a) < 1e-6)


def test_differentiator_ignores_repeated_stamps() -> None:
    diff = Differentiator(cutoff_hz=30.0)
    diff.update(0.0, np.zeros(3))
    v1, _ = diff.update(0.001, np.array([1e-5, 0, 0]))
    v2, _ = diff.update(0.001, np.array([5.0, 0, 0]))  # duplicate time: no information
    assert v1 == pytest.approx(v2)


def test_batch_kinematics_equal_streaming() -> None:
    t, pos = _trajectory()
    batch = kinematics(t, pos, 30.0)
    tracker = MotionTracker(MotionConfig(definition=MotionDefinition.INCREMENT, increment_s=0.3))
    inc_batch = increment_basis(t, batch, 0.3)
    for k in range(len(t)):
        kin = tracker.update(t[k], pos[k])
        assert kin == pytest.approx(batch[k], rel=1e-12, abs=1e-15)
        if k % 97 == 0:
            assert tracker.increment() == pytest.approx(inc_batch[k], rel=1e-9, abs=1e-12)
            assert tracker.unanchored_basis() == pytest.approx(inc_batch[k], rel=1e-9, abs=1e-12)


def test_increment_is_the_change_over_the_lag() -> None:
    t, pos = _trajectory()
    kin = kinematics(t, pos, 30.0)
    inc = increment_basis(t, kin, 0.3)
    k = 2000
    assert inc[k, 0] == pytest.approx(pos[k] - pos[k - 300], abs=1e-12)
    # Before a full lag has passed the reference is the first sample.
    assert inc[100, 0] == pytest.approx(pos[100] - pos[0], abs=1e-12)


def test_increment_returns_to_zero_once_the_hand_is_still() -> None:
    t = np.arange(3000) / 1000.0
    pos = np.zeros((3000, 3))
    pos[:1000, 2] = -0.004 * t[:1000]  # press 4 mm in 1 s, then hold
    pos[1000:, 2] = pos[999, 2]
    inc = increment_basis(t, kinematics(t, pos, 30.0), 0.3)
    assert abs(inc[1100, 0, 2]) > 1e-4
    assert np.all(np.abs(inc[1400:, 0, 2]) < 1e-12)


def test_anchored_basis_subtracts_the_reference_from_position_only() -> None:
    kin = np.arange(9.0).reshape(3, 3)
    out = anchored_basis(kin, np.array([1.0, 1.0, 1.0]))
    assert out[0].tolist() == [-1.0, 0.0, 1.0]
    assert out[1:].tolist() == kin[1:].tolist()
    assert anchored_basis(kin, None).tolist() == kin.tolist()


def test_history_interpolates_and_clamps() -> None:
    hist = KinematicsHistory(horizon_s=0.01)
    for k in range(30):
        hist.push(k * 1e-3, np.full((3, 3), float(k)))
    assert hist.at(0.0255)[0, 0] == pytest.approx(25.5)
    assert hist.at(-1.0)[0, 0] == hist.at(0.0)[0, 0]  # clamped to the oldest held
    with pytest.raises(LookupError):
        KinematicsHistory(0.1).at(0.0)


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        MotionConfig(definition="sideways")
    with pytest.raises(ValueError):
        MotionConfig(increment_s=0)
