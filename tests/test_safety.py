"""The arm's targets stay in the workspace and move no faster than the speed bound."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from follower.pipeline import FollowerConfig, FollowerPipeline
from follower.safety import TipLimits, bounded_target
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from shared import protocol

LIMITS = TipLimits()
coords = st.floats(-0.5, 0.5, allow_nan=False)
points = st.tuples(coords, coords, coords).map(np.array)


@settings(max_examples=300, deadline=None)
@given(points, points, st.floats(0.0, 0.05))
def test_bounded_target_stays_in_the_box_and_under_the_speed(previous, requested, dt) -> None:
    target, clamped = bounded_target(previous, requested, dt, LIMITS)
    low, high = np.array(LIMITS.low_m), np.array(LIMITS.high_m)
    assert np.all(target >= low) and np.all(target <= high)
    start = np.clip(previous, low, high)
    assert np.linalg.norm(target - start) <= LIMITS.max_speed_m_s * dt + 1e-12
    inside = np.all(requested >= low) and np.all(requested <= high)
    if inside and np.linalg.norm(requested - start) <= LIMITS.max_speed_m_s * dt:
        np.testing.assert_array_equal(target, requested)
        assert not clamped
    else:
        assert clamped


@settings(max_examples=100, deadline=None)
@given(points, points)
def test_repeated_bounded_steps_reach_the_nearest_point_in_the_box(previous, requested) -> None:
    target = previous
    for _ in range(2000):  # 1 m at 0.1 m/s in 5 ms steps: 10 s, enough for the box's diagonal
        target, _ = bounded_target(target, requested, 0.005, LIMITS)
    np.testing.assert_allclose(target, np.clip(requested, LIMITS.low_m, LIMITS.high_m), atol=1e-12)


def test_non_finite_request_holds_and_bad_limits_are_refused() -> None:
    target, clamped = bounded_target(np.zeros(3), np.array([np.nan, 0.0, 0.0]), 0.01, LIMITS)
    np.testing.assert_array_equal(target, np.zeros(3))
    assert clamped
    for bad in ({"low_m": (0.0, 0.0, 0.0), "high_m": (0.0, 1.0, 1.0)}, {"max_speed_m_s": 0.0},
                {"max_speed_m_s": float("inf")}, {"low_m": (np.nan, 0.0, 0.0)}):
        with pytest.raises(ValueError):
            TipLimits(**bad)


def _motion(seq: int, t_s: float, pos) -> bytes:
    return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=int(t_s * 1e9), pos_m=pos, vel_m_s=(0.0, 0.0, 0.0),
                                              quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0, clutch=False, held=True))


def _drive(pipe, world, seconds, command_pos, seq0=0):
    """Run the arm with a fresh copy of the same command every 1 ms; returns tip positions."""
    tips, targets, seq = [], [], seq0
    for k in range(int(round(seconds * world.config.rate_hz))):
        if k % 2 == 0:
            pipe.on_motion(world.t_s, _motion(seq, world.t_s, command_pos))
            seq += 1
        target = pipe.robot_target(world.t_s)
        world.command_tip(target)
        world.step()
        raw, robot = world.read_sensor()
        pipe.step(world.t_s, raw, robot)
        tips.append(robot.tip_pos_m.copy())
        targets.append(None if target is None else target.copy())
    return np.array(tips), targets, seq


def test_a_command_10_cm_away_is_followed_at_the_speed_limit() -> None:
    cfg = WorldConfig()
    world = SurgicalWorld(cfg, seed=0)
    pipe = FollowerPipeline(FollowerConfig(home_tip_m=cfg.home_tip_m), NominalCompensation(cfg.tool_mass_kg, cfg.trocar))
    settle, _, seq = _drive(pipe, world, 0.3, (0.0, 0.0, 0.0))  # tare, settle at home
    start = settle[-1]
    jump = (0.05, 0.05, 0.05)  # 8.7 cm away, inside the box
    tips, targets, _ = _drive(pipe, world, 1.5, jump, seq0=seq)
    steps = np.linalg.norm(np.diff(np.array(targets), axis=0), axis=1)
    dt = 1.0 / cfg.rate_hz
    assert steps.max() <= LIMITS.max_speed_m_s * dt + 1e-12  # the target never jumps
    speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / dt
    assert speed.max() <= 1.05 * LIMITS.max_speed_m_s  # nor does the arm, which follows it
    assert pipe.counters.clamped > 0.5 * len(targets)  # ~0.87 s of the 1.5 s were clamped
    goal = np.array(cfg.home_tip_m) + np.array(jump)
    np.testing.assert_allclose(targets[-1], goal, atol=1e-12)
    assert np.linalg.norm(tips[-1] - goal) < 0.002 and np.linalg.norm(start - goal) > 0.08


def test_a_command_outside_the_workspace_stops_at_its_edge() -> None:
    cfg = WorldConfig()
    world = SurgicalWorld(cfg, seed=0)
    pipe = FollowerPipeline(FollowerConfig(home_tip_m=cfg.home_tip_m), NominalCompensation(cfg.tool_mass_kg, cfg.trocar))
    _, _, seq = _drive(pipe, world, 0.3, (0.0, 0.0, 0.0))
    _, targets, _ = _drive(pipe, world, 0.5, (0.0, 0.0, -0.05), seq0=seq)  # 4 cm into the tissue
    deepest = min(t[2] for t in targets if t is not None)
    assert deepest == pytest.approx(cfg.home_tip_m[2] + LIMITS.low_m[2], abs=1e-12)


def test_emergency_stop_holds_the_arm_whatever_the_leader_sends() -> None:
    cfg = WorldConfig()
    world = SurgicalWorld(cfg, seed=0)
    pipe = FollowerPipeline(FollowerConfig(home_tip_m=cfg.home_tip_m), NominalCompensation(cfg.tool_mass_kg, cfg.trocar))
    _, targets, seq = _drive(pipe, world, 0.4, (0.002, 0.0, 0.0))
    assert targets[-1] is not None
    pipe.estop()
    tips, targets, _ = _drive(pipe, world, 0.3, (0.02, 0.0, 0.0), seq0=seq)
    assert all(t is None for t in targets)
    assert np.linalg.norm(tips[-1] - tips[100]) < 1e-4  # braked to a hold within 50 ms, then still
