"""Zeroing on the fly: the offset followed while the tool is free, a contact never zeroed."""

from __future__ import annotations

import numpy as np
import pytest

from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from follower.zeroing import OffsetZeroing, ZeroingConfig, with_zeroing

DT_S = 1.0 / 2000.0
Q = np.array([1.0, 0.0, 0.0, 0.0])


class _Constant:
    """An extractor that reads a fixed force plus whatever offset error is left."""

    tared = True

    def __init__(self, force_n, offset_n=(0.0, 0.0, 0.0)) -> None:
        self.force_n = np.asarray(force_n, dtype=float)
        self.offset_n = np.asarray(offset_n, dtype=float)

    def extract(self, raw_n, quat_wxyz, tip_vel_m_s, tip_pos_m=None):
        return self.force_n + raw_n - self.offset_n  # raw is (offset − correction) in these tests


def _run(zeroing: OffsetZeroing, seconds: float, offset_n, speed_m_s: float = 0.0) -> list[np.ndarray]:
    v = np.array([speed_m_s, 0.0, 0.0])
    out = []
    for _ in range(int(seconds / DT_S)):
        out.append(zeroing.extract(np.asarray(offset_n, dtype=float), Q, v))
    return out


def test_a_contact_above_the_threshold_never_moves_the_correction() -> None:
    z = OffsetZeroing(_Constant([0.0, 0.0, 0.26]), ZeroingConfig(), DT_S)
    _run(z, 5.0, [0.0, 0.0, 0.0])
    assert z.updates == 0 and np.all(z.correction_n == 0.0)


def test_a_fast_tool_is_not_free() -> None:
    z = OffsetZeroing(_Constant([0.0, 0.0, 0.0]), ZeroingConfig(), DT_S)
    _run(z, 3.0, [0.1, 0.0, 0.0], speed_m_s=0.02)
    assert z.updates == 0


def test_the_correction_waits_for_the_dwell_then_moves_at_a_bounded_rate() -> None:
    cfg = ZeroingConfig()
    z = OffsetZeroing(_Constant([0.0, 0.0, 0.0]), cfg, DT_S)
    _run(z, cfg.dwell_s - 0.01, [0.1, -0.1, 0.05])
    assert z.updates == 0
    _run(z, 1.0, [0.1, -0.1, 0.05])
    assert z.updates > 0
    assert np.all(np.abs(z.correction_n) <= cfg.max_rate_n_s * (1.0 + DT_S) + 1e-12)  # at most 0.02 N in 1 s
    _run(z, 60.0, [0.1, -0.1, 0.05])
    np.testing.assert_allclose(z.correction_n, [0.1, -0.1, 0.05], atol=1e-3)  # and then it gets there
    z.inner.offset_n = np.zeros(3)
    big = OffsetZeroing(_Constant([0.0, 0.0, 0.0]), cfg, DT_S)
    _run(big, 200.0, [0.0, 0.0, 0.2])  # a drift within the threshold, but not within the bound's time
    assert big.correction_n[2] <= cfg.max_correction_n


def test_a_break_restarts_the_dwell() -> None:
    cfg = ZeroingConfig()
    inner = _Constant([0.0, 0.0, 0.0])
    z = OffsetZeroing(inner, cfg, DT_S)
    _run(z, 0.2, [0.05, 0.0, 0.0])
    inner.force_n = np.array([0.0, 0.0, 1.0])  # a touch
    _run(z, 0.01, [0.05, 0.0, 0.0])
    inner.force_n = np.zeros(3)
    _run(z, 0.2, [0.05, 0.0, 0.0])
    assert z.updates == 0


def test_disabled_zeroing_is_the_extractor_itself() -> None:
    inner = _Constant([0.0, 0.0, 0.0])
    assert with_zeroing(inner, ZeroingConfig(enabled=False), DT_S) is inner
    assert isinstance(with_zeroing(inner, ZeroingConfig(), DT_S), OffsetZeroing)
    with pytest.raises(ValueError, match="zeroing.dwell_s"):
        ZeroingConfig(dwell_s=0.0)


def _session(zeroing: bool):
    """A session of 40 s on a rig whose offset drifts by up to 0.4 N (τ 15 s): free sweeps above
    the tissue, slow, and presses into it held still for 3 s, in turn."""
    cfg = WorldConfig(offset_drift_n=0.4, offset_drift_time_s=15.0, trocar_law="coulomb-viscous", spread=0.0)
    world = SurgicalWorld(cfg, seed=11)
    nominal = NominalCompensation(cfg.tool_mass_kg, cfg.trocar)
    extractor = with_zeroing(nominal, ZeroingConfig(enabled=zeroing), DT_S)
    for _ in range(400):  # tare at rest, out of contact
        world.step()
        raw, state = world.read_sensor()
        extractor.add_tare_sample(raw, state.quat_wxyz)
    extractor.finish_tare()
    free_err, contact = [], []
    corrections_in_contact = []
    tip = np.array(cfg.home_tip_m)
    for cycle in range(4):
        # 5 s of slow free motion (4 mm/s sweeps, 10 mm above the surface) ...
        for k in range(int(5.0 / DT_S)):
            phase = 2 * np.pi * k * DT_S / 5.0
            world.command_tip(tip + np.array([0.003 * np.sin(phase), 0.003 * (1 - np.cos(phase)), 0.0]))
            world.step()
            raw, s = world.read_sensor()
            f = extractor.extract(raw, s.quat_wxyz, s.tip_vel_m_s, s.tip_pos_m)
            if k * DT_S > 4.0:
                free_err.append(f - world.tip_force_n)
        # ... then down 13 mm (3 mm into the tissue) and held still.
        press = np.array([cfg.home_tip_m[0], cfg.home_tip_m[1], -0.003])
        for k in range(int(4.0 / DT_S)):
            world.command_tip(tip + (press - tip) * min(1.0, k * DT_S / 0.8))
            world.step()
            raw, s = world.read_sensor()
            f = extractor.extract(raw, s.quat_wxyz, s.tip_vel_m_s, s.tip_pos_m)
            if k * DT_S > 1.0:
                contact.append((f, world.tip_force_n.copy()))
                if zeroing:
                    corrections_in_contact.append(extractor.correction_n.copy())
        for k in range(int(1.0 / DT_S)):  # and back up
            world.command_tip(press + (tip - press) * min(1.0, k * DT_S / 0.8))
            world.step()
            raw, s = world.read_sensor()
            extractor.extract(raw, s.quat_wxyz, s.tip_vel_m_s, s.tip_pos_m)
    return np.array(free_err), contact, corrections_in_contact, world, extractor


def test_an_offset_drifting_during_a_session_is_followed_and_contact_is_never_zeroed() -> None:
    free_off, contact_off, _, world, _ = _session(zeroing=False)
    free_on, contact_on, corrections, _, zeroed = _session(zeroing=True)
    drift = np.abs(world.sensor.bias_n - world._offset0_n)
    assert drift.max() > 0.2  # the rig did drift
    last = slice(-int(0.9 / DT_S), None)  # the last free sweep
    err_off = np.abs(free_off[last]).mean(axis=0)
    err_on = np.abs(free_on[last]).mean(axis=0)
    assert err_off.max() > 0.15
    assert err_on.max() < 0.05 and np.all(err_on < 0.5 * err_off + 0.03)
    # In contact (about 1 N, held still) the correction does not move ...
    forces = np.array([true for _, true in contact_on])
    assert np.linalg.norm(forces, axis=1).min() > 0.8
    corrections = np.array(corrections)
    hold = int(3.0 / DT_S) - 1
    for c in range(4):
        block = corrections[c * hold:(c + 1) * hold]
        assert np.all(block == block[0])
    # ... and the contact force is kept, with the offset's error now the smaller one.
    err_contact_on = np.abs(np.array([f - t for f, t in contact_on[-hold:]])).mean(axis=0)
    err_contact_off = np.abs(np.array([f - t for f, t in contact_off[-hold:]])).mean(axis=0)
    assert err_contact_on.max() < 0.06 and err_contact_on.max() < err_contact_off.max()
    assert zeroed.updates > 0


# --- the tool's weight, learnt while free (the rig-independent TFE's) ----------------------------

from follower.zeroing import G_N_KG, WeightTracking, WeightTrackingConfig  # noqa: E402
from shared.geometry import matrix_from_quat  # noqa: E402


def _tilt(angle_rad: float, axis: int) -> np.ndarray:
    q = np.zeros(4)
    q[0], q[1 + axis] = np.cos(angle_rad / 2), np.sin(angle_rad / 2)
    return q


def _weight_run(tracker: WeightTracking, mass_error_kg: float, quats, tip_force_n=(0.0, 0.0, 0.0), seed: int = 0):
    """What a tared TFE reads with the tool ``mass_error_kg`` off its nominal weight: the weight
    error away from the tare pose (upright), less the tracker's correction, plus noise."""
    rng = np.random.default_rng(seed)
    g0 = np.array([0.0, 0.0, -1.0])
    for q in quats:
        rot = matrix_from_quat(q)
        g = rot.T @ np.array([0.0, 0.0, -1.0])
        applied = np.array(tracker.correction_n(tuple(g)))
        excess_s = mass_error_kg * G_N_KG * (g - g0) - applied + rng.normal(0.0, 0.01, 3)
        force_world = rot @ excess_s + np.asarray(tip_force_n)
        tracker.observe(force_world.tolist(), tuple(rot.reshape(-1).tolist()), tuple(g), tuple(applied))


def test_the_weight_is_learnt_from_free_motion_through_several_poses() -> None:
    tracker = WeightTracking(0.8, WeightTrackingConfig(), DT_S)
    tracker.set_tare_pose((0.0, 0.0, -1.0))
    angles = 0.2 * np.sin(np.linspace(0.0, 6 * np.pi, 8000))  # ±11° about x and y, 4 s
    quats = [_tilt(a, 0) if i % 2 else _tilt(a, 1) for i, a in enumerate(angles)]
    _weight_run(tracker, 0.06, quats)
    assert tracker.mass_error_kg == pytest.approx(0.06, abs=0.01)
    # The correction then cancels what the weight's error reads across the shaft when tilted.
    g = tuple(matrix_from_quat(_tilt(0.2, 0)).T @ np.array([0.0, 0.0, -1.0]))
    expected = 0.06 * G_N_KG * (np.array(g) - np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(tracker.correction_n(g), expected, atol=0.02)


def test_at_one_pose_or_in_contact_the_weight_stays_nominal() -> None:
    still = WeightTracking(0.8, WeightTrackingConfig(), DT_S)
    still.set_tare_pose((0.0, 0.0, -1.0))
    _weight_run(still, 0.06, [_tilt(0.0, 0)] * 8000)  # upright throughout: nothing tells weight from offset
    assert abs(still.mass_error_kg) < 1e-3
    pressed = WeightTracking(0.8, WeightTrackingConfig(), DT_S)
    pressed.set_tare_pose((0.0, 0.0, -1.0))
    angles = 0.2 * np.sin(np.linspace(0.0, 6 * np.pi, 8000))
    _weight_run(pressed, 0.06, [_tilt(a, 0) for a in angles], tip_force_n=(0.0, 0.0, 0.3))  # in contact: never free
    assert pressed.samples == 0 and pressed.mass_error_kg == 0.0
    # However wrong what it is shown, it stays within its bound (a gate that lets everything in).
    wild = WeightTracking(0.8, WeightTrackingConfig(free_force_n=100.0), DT_S)
    wild.set_tare_pose((0.0, 0.0, -1.0))
    _weight_run(wild, 1.0, [_tilt(a, 0) for a in angles])
    assert wild.samples > 0 and wild.mass_error_kg == pytest.approx(0.2 * 0.8)
