"""The simulated leader device: a held handle follows the hand, a released one flies to the stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from leader.devices.base import DeviceBase, DeviceState, HapticDevice, safe_force
from leader.devices.sim import (
    HandConfig,
    SimDeviceConfig,
    SimHapticDevice,
    SimOperatorHand,
    constrain_to_workspace,
    still_path,
)

DT_S = 1e-3
HAND = HandConfig()
CFG = SimDeviceConfig()


def _device(path, start_pos_m=None) -> SimHapticDevice:
    return SimHapticDevice(CFG, SimOperatorHand(HAND, path), start_pos_m)


def _sine_path(amplitude_m: float = 0.02, freq_hz: float = 1.0):
    w = 2 * math.pi * freq_hz

    def path(t_s: float):
        s, c = math.sin(w * t_s), math.cos(w * t_s)
        return (
            np.array([amplitude_m * s, 0.0, 0.0]),
            np.array([amplitude_m * w * c, 0.0, 0.0]),
            np.array([-amplitude_m * w * w * s, 0.0, 0.0]),
            True,
        )

    return path


def _push_path(depth_m: float, ramp_s: float):
    """Down along z from 0 to -depth with a smoothstep over ramp_s, then hold."""

    def path(t_s: float):
        x = min(max(t_s / ramp_s, 0.0), 1.0)
        inside = 0.0 < t_s < ramp_s
        s = x * x * (3 - 2 * x)
        ds = 6 * x * (1 - x) / ramp_s if inside else 0.0
        dds = (6 - 12 * x) / ramp_s**2 if inside else 0.0
        return np.array([0.0, 0.0, -depth_m * s]), np.array([0.0, 0.0, -depth_m * ds]), np.array([0.0, 0.0, -depth_m * dds]), True

    return path


def test_free_handle_follows_the_intended_path() -> None:
    path = _sine_path()
    errors = []
    with _device(path) as dev:
        for _ in range(3000):
            dev.command(np.zeros(3))
            dev.step(DT_S)
            if dev.t_s > 1.0:  # settled: the transient of ζ ≈ 0.5 at ≈ 20 rad/s is gone
                errors.append(np.linalg.norm(dev.true_pos_m - path(dev.t_s)[0]))
    # The spring corrects only the handle's mass and drag: ≈ 0.86 mm at 20 mm, 1 Hz.
    assert max(errors) < 1e-3


def test_constant_force_on_a_held_handle_stretches_the_hand() -> None:
    force = np.array([0.0, 3.0, 0.0])
    with _device(still_path(np.zeros(3))) as dev:
        for _ in range(2000):
            dev.command(force)
            dev.step(DT_S)
        assert dev.true_pos_m[1] == pytest.approx(3.0 / HAND.stiffness_n_m, rel=0.10)
        assert abs(dev.true_vel_m_s[1]) < 1e-4


@pytest.mark.parametrize("force", [np.array([3.0, 0.0, 0.0]), np.array([1.0, 0.5, 4.0]), np.array([-2.0, -2.0, -1.0])])
def test_released_handle_accelerates_at_f_over_m_and_stops_at_the_workspace(force: np.ndarray) -> None:
    with _device(still_path(np.zeros(3), holding=False)) as dev:
        assert dev.read().held is False
        dev.command(force)
        for _ in range(5):
            dev.step(DT_S)
        accel = force / CFG.handle_mass_kg  # no hand mass, no hand spring: the bare handle
        np.testing.assert_allclose(dev.true_vel_m_s / dev.t_s, accel, rtol=0.02)  # drag: < 1 % by 5 ms
        # Semi-implicit Euler leads ½at² by one sub-step: (n + 1) / n = 1.1 after ten of them.
        np.testing.assert_allclose(dev.true_pos_m, 0.5 * accel * dev.t_s**2, rtol=0.12)
        half = CFG.workspace_height_m / 2
        for _ in range(1000):
            dev.step(DT_S)
            p = dev.true_pos_m
            assert math.hypot(p[0], p[1]) <= CFG.workspace_radius_m + 1e-12
            assert abs(p[2]) <= half + 1e-12
        p, v = dev.true_pos_m, dev.true_vel_m_s
        r = math.hypot(p[0], p[1])
        on_side = r == pytest.approx(CFG.workspace_radius_m)
        on_cap = abs(p[2]) == pytest.approx(half)
        assert on_side or on_cap
        if on_side:
            assert float(v[:2] @ p[:2]) / r <= 1e-12
        if on_cap:
            assert v[2] * np.sign(p[2]) <= 1e-12
        assert np.linalg.norm(v) < 1e-2  # pinned against the stop; only drag-limited sliding left


def test_workspace_stop_keeps_tangential_velocity() -> None:
    pos, vel = constrain_to_workspace(np.array([0.09, 0.0, 0.06]), np.array([1.0, 2.0, 3.0]), 0.08, 0.11)
    np.testing.assert_allclose(pos, [0.08, 0.0, 0.055])
    np.testing.assert_allclose(vel, [0.0, 2.0, 0.0])
    inward = constrain_to_workspace(np.array([0.09, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), 0.08, 0.11)[1]
    np.testing.assert_allclose(inward, [-1.0, 0.0, 0.0])  # already leaving the wall: untouched


def test_command_is_guarded_and_close_zeroes_the_force() -> None:
    dev = _device(still_path(np.zeros(3)))
    with pytest.raises(RuntimeError, match="before connect"):
        dev.read()
    dev.connect()
    dev.command(np.array([30.0, 40.0, 0.0]))
    np.testing.assert_allclose(dev.commanded_force_n, [7.2, 9.6, 0.0])
    assert np.linalg.norm(dev.commanded_force_n) == pytest.approx(CFG.max_force_n)
    for bad in (np.array([np.nan, 1.0, 0.0]), np.array([0.0, np.inf, 0.0]), np.array([-np.inf, 0.0, 0.0])):
        dev.command(np.array([1.0, 1.0, 1.0]))
        dev.command(bad)
        np.testing.assert_array_equal(dev.commanded_force_n, np.zeros(3))
    dev.command(np.array([0.0, 0.0, 2.0]))
    dev.close()
    np.testing.assert_array_equal(dev.commanded_force_n, np.zeros(3))
    with pytest.raises(RuntimeError, match="after close"):
        dev.read()
    with pytest.raises(RuntimeError, match="after close"):
        dev.command(np.zeros(3))
    with pytest.raises(RuntimeError):
        dev.step(DT_S)


def test_safe_force() -> None:
    np.testing.assert_array_equal(safe_force(np.array([1.0, -2.0, 0.5]), 12.0), [1.0, -2.0, 0.5])
    huge = safe_force(np.array([1e300, 1e300, 0.0]), 12.0)  # finite but |f|² overflows
    np.testing.assert_allclose(huge, [12 / math.sqrt(2), 12 / math.sqrt(2), 0.0])
    np.testing.assert_array_equal(safe_force(np.array([1.0, 2.0, 3.0]), 0.0), np.zeros(3))
    with pytest.raises(ValueError):
        safe_force(np.zeros(3), -1.0)
    with pytest.raises(ValueError):
        safe_force(np.zeros(2), 12.0)


def test_read_positions_are_quantised_to_the_resolution() -> None:
    with _device(_sine_path(0.0123, 1.7)) as dev:
        for _ in range(200):
            state = dev.read()
            ticks = state.pos_m / CFG.resolution_m
            np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
            assert np.all(np.abs(state.pos_m - dev.true_pos_m) <= CFG.resolution_m / 2 + 1e-12)
            dev.step(DT_S)
        assert np.any(dev.true_pos_m != dev.read().pos_m)  # the quantisation is visible


def test_device_state_is_validated_and_frozen() -> None:
    with _device(still_path(np.array([0.01, 0.0, 0.0]))) as dev:
        state = dev.read()
    assert isinstance(state, DeviceState)
    assert state.t_s == 0.0 and state.held is True and state.grip == 0.0
    np.testing.assert_array_equal(state.quat_wxyz, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        state.pos_m[0] = 1.0
    with pytest.raises(ValueError):
        DeviceState(0.0, np.zeros(3), np.zeros(3), np.array([1.0, 1.0, 0.0, 0.0]), 0.0, True)
    with pytest.raises(ValueError):
        DeviceState(0.0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), 1.5, True)
    with pytest.raises(ValueError):
        DeviceState(0.0, np.zeros(2), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, True)


def test_is_a_haptic_device_and_a_context_manager() -> None:
    dev = _device(still_path(np.zeros(3)))
    assert isinstance(dev, HapticDevice)
    assert isinstance(dev, DeviceBase)
    assert dev.max_force_n == CFG.max_force_n
    with dev as entered:
        assert entered is dev and dev.is_connected
        dev.command(np.array([0.0, 0.0, 1.0]))
    assert not dev.is_connected
    np.testing.assert_array_equal(dev.commanded_force_n, np.zeros(3))
    with pytest.raises(KeyError):  # an exception in the block still closes the device
        with dev:
            dev.command(np.array([0.0, 0.0, 1.0]))
            raise KeyError("boom")
    assert not dev.is_connected


def test_start_position_and_clock() -> None:
    start = np.array([0.0, 0.02, -0.01])
    with _device(_sine_path(), start_pos_m=start) as dev:
        np.testing.assert_array_equal(dev.true_pos_m, start)
        np.testing.assert_allclose(dev.true_vel_m_s, [0.02 * 2 * math.pi, 0.0, 0.0])  # the path's
        for _ in range(250):
            dev.step()
        assert dev.t_s == pytest.approx(0.25)
        assert dev.read().t_s == dev.t_s
    with pytest.raises(ValueError, match="outside"):
        _device(still_path(np.array([0.1, 0.0, 0.0]))).connect()


def test_stiff_virtual_wall_is_stable_and_settles_where_the_springs_balance() -> None:
    """A 1000 N/m wall below z = 0, rendered from read() once per 1 ms tick, against a hand
    that means to push 5 mm into it: the springs balance at p = k_h·p_int / (k_h + k_wall)."""
    k_wall, depth = 1000.0, 0.005
    zs = []
    with _device(_push_path(depth, ramp_s=0.3)) as dev:
        for _ in range(3000):
            z = dev.read().pos_m[2]
            dev.command(np.array([0.0, 0.0, -k_wall * z if z < 0 else 0.0]))
            dev.step(DT_S)
            zs.append(dev.true_pos_m[2])
    zs = np.array(zs)
    expected = -HAND.stiffness_n_m * depth / (HAND.stiffness_n_m + k_wall)  # ≈ -1.15 mm
    assert np.all(np.isfinite(zs)) and np.max(np.abs(zs)) < depth
    tail = zs[-500:]
    assert np.ptp(tail) < 1e-4  # no sustained oscillation, let alone growth
    assert np.mean(tail) == pytest.approx(expected, rel=0.15)
