"""The simulated surgical scene's physics: trocar, tissue, gravity, compensation, arm, peg."""

from __future__ import annotations

import numpy as np
import pytest

from follower.robot.sim import SimRobot, SimRobotConfig
from follower.tip_force import NominalCompensation
from follower.world import GRAVITY_M_S2, HuntCrossleyTissue, SurgicalWorld, TrocarFriction, WorldConfig
from shared.geometry import matrix_from_quat

CLEAN = WorldConfig(noise_n=0.0, bias_max_n=0.0, spread=0.0, trocar_law="coulomb-viscous")
"""The memoryless trocar: at rest it holds nothing, and ``NominalCompensation`` writes it down."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _settle(world: SurgicalWorld, target_m, seconds: float = 1.0) -> None:
    world.command_tip(None if target_m is None else np.asarray(target_m, dtype=float))
    for _ in range(int(round(seconds * world.config.rate_hz))):
        world.step()


# --------------------------------------------------------------------------- trocar friction


def test_trocar_friction_opposes_motion_for_random_axes_and_velocities() -> None:
    rng = np.random.default_rng(11)
    trocar = TrocarFriction()
    checked = 0
    for _ in range(2000):
        axis = _unit(rng.normal(size=3))
        direction = _unit(rng.normal(size=3))
        speed = 10.0 ** rng.uniform(-4, -0.5)  # 0.1 mm/s .. 0.3 m/s
        v = speed * direction
        if np.linalg.norm(v) <= 1e-4:
            continue
        f = trocar.force(axis, v)
        assert np.all(np.isfinite(f))
        assert float(np.dot(f, v)) < 0.0, (axis, v, f)
        checked += 1
    assert checked > 1900


def test_trocar_friction_is_zero_at_rest() -> None:
    trocar = TrocarFriction()
    for axis in (np.array([0.0, 0.0, 1.0]), _unit(np.array([0.3, -0.2, 0.9]))):
        f = trocar.force(axis, np.zeros(3))
        assert np.array_equal(f, np.zeros(3))


def test_trocar_friction_axial_and_lateral_split_matches_coulomb_plus_viscous() -> None:
    trocar = TrocarFriction(coulomb_axial_n=0.5, viscous_axial_n_s_m=3.0, coulomb_lateral_n=0.15,
                            viscous_lateral_n_s_m=1.0, smoothing_m_s=1e-3)
    axis = _unit(np.array([0.2, -0.1, 0.97]))
    lateral_dir = _unit(np.cross(axis, np.array([1.0, 0.0, 0.0])))
    v_axial, v_lateral = 0.02, -0.004  # m/s
    v = v_axial * axis + v_lateral * lateral_dir
    f = trocar.force(axis, v)

    f_axial = float(np.dot(f, axis))
    expected_axial = -(0.5 * np.tanh(v_axial / 1e-3) + 3.0 * v_axial)
    assert f_axial == pytest.approx(expected_axial, rel=1e-12, abs=1e-12)

    f_lateral = f - f_axial * axis
    lateral_speed = abs(v_lateral)
    expected_lateral_mag = 0.15 * np.tanh(lateral_speed / 1e-3) + 1.0 * lateral_speed
    assert np.linalg.norm(f_lateral) == pytest.approx(expected_lateral_mag, rel=1e-12)
    # ...and it points against the lateral motion.
    np.testing.assert_allclose(f_lateral, -expected_lateral_mag * np.sign(v_lateral) * lateral_dir, atol=1e-12)

    # Well above the smoothing speed, the Coulomb part is saturated: nearly 0.5 N + 3 N·s/m · v.
    assert abs(f_axial) == pytest.approx(0.5 + 3.0 * v_axial, rel=1e-6)


# --------------------------------------------------------------------------- tissue


def test_no_tissue_force_above_the_surface() -> None:
    tissue = HuntCrossleyTissue()
    anchor = np.zeros(2)
    for z in (0.0, 1e-9, 1e-4, 0.005, 0.1):
        for vel in (np.zeros(3), np.array([0.05, -0.02, -0.3]), np.array([0.0, 0.0, 0.5])):
            f = tissue.force(np.array([0.003, -0.002, z]), vel, anchor)
            assert np.array_equal(f, np.zeros(3)), (z, vel, f)


def test_tissue_normal_force_positive_and_monotone_in_depth() -> None:
    tissue = HuntCrossleyTissue()
    depths = np.linspace(1e-4, 0.012, 60)
    for rate in (0.0, 0.01, -0.05):  # at rest, indenting, withdrawing slowly (depth_rate = -vz)
        fz = np.array([tissue.force(np.array([0.0, 0.0, -d]), np.array([0.0, 0.0, -rate]), np.zeros(2))[2] for d in depths])
        assert np.all(fz > 0.0)
        assert np.all(np.diff(fz) > 0.0), rate
    # Hunt–Crossley at rest: k δ^n exactly.
    d = 0.005
    f = tissue.force(np.array([0.0, 0.0, -d]), np.zeros(3), np.zeros(2))
    assert f[2] == pytest.approx(tissue.stiffness_n_m * d**tissue.exponent, rel=1e-12)


def test_tissue_never_pulls_even_when_withdrawing_fast() -> None:
    tissue = HuntCrossleyTissue()
    for d in np.linspace(1e-4, 0.012, 25):
        for vz in np.linspace(0.0, 2.0, 41):  # withdrawing: moving up out of the tissue
            f = tissue.force(np.array([0.001, 0.0, -d]), np.array([0.0, 0.0, vz]), np.zeros(2))
            assert f[2] >= 0.0
    # Withdrawal faster than 1/c: the damping term would make the force negative; it is clipped to zero.
    fast = 2.0 / tissue.damping_s_m
    f = tissue.force(np.array([0.0, 0.0, -0.005]), np.array([0.0, 0.0, fast]), np.zeros(2))
    assert f[2] == 0.0


# --------------------------------------------------------------------------- gravity on the sensor

TIP_TARGETS = [
    (0.0, 0.0, 0.010),
    (0.03, 0.0, 0.010),
    (-0.03, 0.02, 0.020),
    (0.0, -0.04, 0.005),
    (0.025, 0.025, 0.030),
]


def test_gravity_term_matches_m_g_at_each_orientation() -> None:
    world = SurgicalWorld(CLEAN, seed=5)
    assert world.tool_mass_kg == CLEAN.tool_mass_kg
    weight = world.tool_mass_kg * GRAVITY_M_S2
    raws = []
    for target in TIP_TARGETS:
        _settle(world, target, seconds=1.0)
        raw, state = world.read_sensor()
        assert state.tip_pos_m[2] > world.tissue.surface_z_m
        np.testing.assert_allclose(state.tip_pos_m, target, atol=1e-9)
        assert np.linalg.norm(state.tip_vel_m_s) < 1e-9
        rot = matrix_from_quat(state.quat_wxyz)
        np.testing.assert_allclose(rot @ raw, weight, atol=1e-6)
        np.testing.assert_allclose(world.sensor_rotation() @ raw, weight, atol=1e-6)
        raws.append(raw)
    raws = np.array(raws)
    # The reading is in the sensor frame: it changes with the shaft's orientation.
    for i in range(len(raws)):
        for j in range(i + 1, len(raws)):
            assert np.linalg.norm(raws[i] - raws[j]) > 0.05, (TIP_TARGETS[i], TIP_TARGETS[j])
    # The sensor's z axis runs along the shaft, so the weight's component along it is m g cos(tilt).
    np.testing.assert_allclose(np.linalg.norm(raws, axis=1), np.linalg.norm(weight), rtol=1e-9)


# --------------------------------------------------------------------------- nominal compensation


def test_nominal_compensation_recovers_true_tip_force_with_exact_parameters() -> None:
    cfg = WorldConfig(noise_n=0.0, bias_max_n=2.0, spread=0.0, trocar_law="coulomb-viscous")
    world = SurgicalWorld(cfg, seed=7)
    assert np.max(np.abs(world.sensor.bias_n)) > 0.2  # a real offset to tare away
    comp = NominalCompensation(cfg.tool_mass_kg, cfg.trocar)
    world.command_tip(None)
    for _ in range(400):  # 0.2 s at rest, out of contact
        world.step()
        raw, state = world.read_sensor()
        comp.add_tare_sample(raw, state.quat_wxyz)
    comp.finish_tare()
    np.testing.assert_allclose(comp.offset_n, world.sensor.bias_n, atol=1e-9)

    # Press into the tissue while moving sideways, then come back up.
    home = world.home_tip_m
    targets = [home + np.array([0.008, -0.004, -0.016]), home + np.array([-0.006, 0.004, -0.014]), home]
    max_tip, max_trocar, max_speed, in_contact = 0.0, 0.0, 0.0, 0
    for target in targets:
        world.command_tip(target)
        for _ in range(800):
            world.step()
            raw, state = world.read_sensor()
            tip = comp.extract(raw, state.quat_wxyz, state.tip_vel_m_s)
            np.testing.assert_allclose(tip, world.tip_force_n, atol=1e-6)
            max_tip = max(max_tip, float(np.linalg.norm(world.tip_force_n)))
            max_trocar = max(max_trocar, float(np.linalg.norm(world.trocar_force_n)))
            max_speed = max(max_speed, float(np.linalg.norm(state.tip_vel_m_s)))
            in_contact += state.tip_pos_m[2] < 0.0
    # The check covered pressing (real tissue force) and moving (real friction to remove).
    assert max_tip > 1.0
    assert max_trocar > 0.3
    assert max_speed > 0.02
    assert in_contact > 500


def test_nominal_compensation_refuses_to_extract_before_tare() -> None:
    comp = NominalCompensation(0.8, TrocarFriction())
    with pytest.raises(RuntimeError):
        comp.extract(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    with pytest.raises(RuntimeError):
        comp.finish_tare()


# --------------------------------------------------------------------------- determinism


def _readings(seed: int, n: int = 1500, noise_draw: int = 0, noise_free: bool = False) -> np.ndarray:
    world = SurgicalWorld(WorldConfig(noise_draw=noise_draw), seed=seed)
    home = world.home_tip_m
    out = []
    for k in range(n):
        if k == 100:
            world.command_tip(home + np.array([0.004, -0.002, -0.015]))
        if k == 900:
            world.command_tip(None)
        world.grasped = 600 <= k < 1200
        world.step()
        raw, _ = world.read_sensor()
        out.append(world.load_on_sensor_n() if noise_free else raw)
    return np.array(out)


def test_same_seed_same_readings_different_seed_different() -> None:
    a, b = _readings(3), _readings(3)
    assert np.array_equal(a, b)
    c = _readings(4)
    assert not np.allclose(a, c)
    wa, wc = SurgicalWorld(WorldConfig(), seed=3), SurgicalWorld(WorldConfig(), seed=4)
    assert not np.allclose(wa.sensor.bias_n, wc.sensor.bias_n)
    assert np.array_equal(wa.sensor.bias_n, SurgicalWorld(WorldConfig(), seed=3).sensor.bias_n)


def test_another_noise_draw_changes_only_the_noise_of_the_same_rig() -> None:
    own, again = _readings(3), _readings(3, noise_draw=0)
    assert np.array_equal(own, again)  # draw 0 is the rig's own stream
    d1, d2 = _readings(3, noise_draw=1), _readings(3, noise_draw=2)
    assert not np.allclose(own, d1) and not np.allclose(d1, d2)
    # The same rig: the same offset, and the same load on the sensor sample by sample.
    worlds = [SurgicalWorld(WorldConfig(noise_draw=k), seed=3) for k in (0, 1)]
    assert np.array_equal(worlds[0].sensor.bias_n, worlds[1].sensor.bias_n)
    assert np.array_equal(_readings(3, noise_free=True), _readings(3, noise_draw=1, noise_free=True))
    # What differs is noise of the sensor's SD, with no offset between the draws.
    diff = (d1 - own).ravel()
    assert abs(diff.mean()) < 0.004
    assert np.std(diff) == pytest.approx(np.sqrt(2) * WorldConfig().noise_n, rel=0.05)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_world_config_rejects_a_noise_draw_that_is_not_a_whole_number(bad) -> None:
    with pytest.raises(ValueError, match="noise_draw"):
        WorldConfig(noise_draw=bad)


# --------------------------------------------------------------------------- the arm


def test_robot_tracks_a_step_with_lag() -> None:
    robot = SimRobot(SimRobotConfig(), np.zeros(3))
    target = np.array([0.01, 0.0, 0.0])
    robot.command(target)
    dt = 5e-4
    robot.step(dt)
    assert np.linalg.norm(robot.tip_pos_m - target) > 0.009  # not instantly
    for _ in range(39):  # 20 ms in
        robot.step(dt)
    assert np.linalg.norm(robot.tip_pos_m - target) > 0.002  # still lagging
    for _ in range(560):  # 0.3 s in
        robot.step(dt)
    assert np.linalg.norm(robot.tip_pos_m - target) < 1e-3


def test_robot_respects_max_speed() -> None:
    cfg = SimRobotConfig(max_speed_m_s=0.1)
    robot = SimRobot(cfg, np.zeros(3))
    robot.command(np.array([0.1, -0.05, 0.08]))
    dt = 5e-4
    speeds, prev = [], robot.tip_pos_m.copy()
    for _ in range(4000):
        robot.step(dt)
        speeds.append(float(np.linalg.norm(robot.tip_vel_m_s)))
        assert np.linalg.norm(robot.tip_pos_m - prev) <= cfg.max_speed_m_s * dt * (1 + 1e-9)
        prev = robot.tip_pos_m.copy()
    assert max(speeds) <= cfg.max_speed_m_s * (1 + 1e-12)
    assert max(speeds) >= cfg.max_speed_m_s * (1 - 1e-9)  # the limit was binding
    np.testing.assert_allclose(robot.tip_pos_m, [0.1, -0.05, 0.08], atol=1e-4)


def test_robot_holds_still_with_none_command() -> None:
    start = np.array([0.01, 0.02, 0.03])
    robot = SimRobot(SimRobotConfig(), start)
    robot.command(None)
    for _ in range(2000):
        robot.step(5e-4)
    assert np.array_equal(robot.tip_pos_m, start)
    assert np.array_equal(robot.tip_vel_m_s, np.zeros(3))

    # Moving, then None: it brakes where it is instead of carrying on to the old target.
    robot.command(start + np.array([0.05, 0.0, 0.0]))
    for _ in range(60):
        robot.step(5e-4)
    x_release, v_release = robot.tip_pos_m[0], robot.tip_vel_m_s[0]
    assert v_release > 0.05
    robot.command(None)
    for _ in range(2000):
        robot.step(5e-4)
    omega = 2 * np.pi * SimRobotConfig().bandwidth_hz
    assert np.linalg.norm(robot.tip_vel_m_s) < 1e-9
    assert x_release < robot.tip_pos_m[0] <= x_release + v_release / (2 * omega) * 1.05
    assert robot.tip_pos_m[0] < start[0] + 0.04


# --------------------------------------------------------------------------- the peg


def test_grasped_peg_adds_its_weight_to_the_tip_force() -> None:
    world = SurgicalWorld(CLEAN, seed=2)
    _settle(world, world.home_tip_m, seconds=0.5)
    peg = CLEAN.peg_mass_kg * GRAVITY_M_S2
    world.step()
    raw_free, state = world.read_sensor()
    assert np.array_equal(world.tip_force_n, np.zeros(3))
    world.grasped = True
    world.step()
    raw_grasped, state = world.read_sensor()
    np.testing.assert_allclose(world.tip_force_n, peg, atol=1e-15)
    assert world.tip_force_n[2] < 0.0  # downward
    rot = matrix_from_quat(state.quat_wxyz)
    np.testing.assert_allclose(rot @ (raw_grasped - raw_free), peg, atol=1e-9)

    # In contact too: tissue reaction plus the peg's weight.
    target = world.home_tip_m + np.array([0.0, 0.0, -0.014])
    _settle(world, target, seconds=1.0)
    tissue_only = world.tissue.force(world.robot.tip_pos_m, world.robot.tip_vel_m_s, world._anchor_xy)
    assert tissue_only[2] > 0.5
    np.testing.assert_allclose(world.tip_force_n, tissue_only + peg, atol=1e-12)
