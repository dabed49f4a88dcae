"""The real ``HardwareRig`` end to end: the Bota driver against its pty emulator, the Dynamixel
instrument against the protocol-2.0 bus emulator, the Kinova adapter against the fake
``kortex_api`` (whose arm follows its twist commands), and the follower service on top."""

from __future__ import annotations

import math
import threading
import time
import tomllib
from pathlib import Path

import dynamixel_sdk as dxl
import numpy as np
import pytest
from emulators.bota import BotaEmulator, default_wrench
from emulators.dynamixel import DynamixelBusEmulator
from fakes import install_modules
from fakes.kortex import KortexArm, kortex_modules

from follower.hardware import HardwareConfig, HardwareRig
from follower.instrument.base import InstrumentCommand, InstrumentLimits, joint_targets
from follower.instrument.dynamixel import DynamixelInstrumentConfig
from follower.rig import Rig, RigError
from follower.robot.kinova import KinovaGen3Config, quat_from_kortex_euler_deg
from follower.robot.rcm import RCMConfig, shaft_offset_from_trocar_m, tip_from_tool_pose
from follower.sensors.bota_serial import BotaSerialConfig
from follower.service import FollowerServiceConfig, run_follower
from follower.world import SurgicalWorld
from nima_app.services_demo import free_port
from shared import keys
from shared.config import ConfigError, build
from shared.geometry import matrix_from_quat, quat_from_matrix
from shared.transport import ZenohOptions, open_session

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "nima.toml"
IDS = (1, 2, 3, 4)
SINC_LENGTH = 128
"""2.5 ms per frame (400 Hz): a rate the emulator's thread keeps on a shared two-core machine."""
TROCAR_M = (0.45, 0.0, 0.12)
FLOOR_Z_M = -0.015
RCM = RCMConfig(trocar_m=TROCAR_M, workspace_box_m=((0.40, -0.05, FLOOR_Z_M), (0.50, 0.05, 0.10)))
START_FLANGE_M = (0.45, 0.0, 0.40)
"""Tool 40 cm above a tip 12 cm below the trocar, the shaft vertical through it."""
START_THETA_DEG = (180.0, 0.0, 90.0)
"""Tool z pointing down (into the patient), rolled 90° about the shaft."""
ARM_TOOL_IN_SENSOR = np.array([0.0, 1.0, 0.0, 0.0])


@pytest.fixture(autouse=True)
def _patient_sdk(monkeypatch):
    # As in test_dynamixel: a status timeout a busy two-core machine cannot miss.
    monkeypatch.setattr(dxl.port_handler, "LATENCY_TIMER", 50)


@pytest.fixture
def kortex(monkeypatch: pytest.MonkeyPatch) -> KortexArm:
    arm = KortexArm(moves=True)
    arm.set_pose(START_FLANGE_M, START_THETA_DEG)
    install_modules(monkeypatch, kortex_modules(arm))
    return arm


@pytest.fixture
def bota(tmp_path):
    with BotaEmulator(tmp_path, sinc_length=SINC_LENGTH) as emulator:
        yield emulator


@pytest.fixture
def bus():
    with DynamixelBusEmulator(IDS) as emulator:
        yield emulator


@pytest.fixture
def config(bota, bus) -> HardwareConfig:
    return HardwareConfig(
        bota_serial=BotaSerialConfig(port=bota.path, sinc_length=SINC_LENGTH, settle_s=0.05),
        dynamixel=DynamixelInstrumentConfig(port=bus.port, servo_ids=IDS),
        kinova=KinovaGen3Config(),
        rcm=RCM, home_tip_m=(0.45, 0.0, 0.0), max_tip_speed_m_s=0.05)


def arm_state(kortex: KortexArm) -> tuple[np.ndarray, np.ndarray]:
    """The fake arm's tool pose as (position, sensor-frame quaternion): the Kinova tool frame
    turned back by the 180° mounting rotation about x."""
    b = kortex.base
    pos = np.array([b["tool_pose_x"], b["tool_pose_y"], b["tool_pose_z"]])
    tool = matrix_from_quat(quat_from_kortex_euler_deg(b["tool_pose_theta_x"], b["tool_pose_theta_y"], b["tool_pose_theta_z"]))
    return pos, quat_from_matrix(tool @ matrix_from_quat(ARM_TOOL_IN_SENSOR).T)


def goal_ticks(bus: DynamixelBusEmulator) -> list[int]:
    return [bus.servo(i).get("Goal Position") for i in IDS]


def expected_goal_ticks(config: DynamixelInstrumentConfig, grip: float) -> list[int]:
    return config.joint_to_ticks(joint_targets(InstrumentCommand(0.0, 0.0, grip), InstrumentLimits()))


def test_the_simulated_world_is_a_rig() -> None:
    world = SurgicalWorld()
    assert isinstance(world, Rig) and not world.paced and world.rate_hz == 2000.0
    world.set_grip(0.8)
    assert world.grasped
    world.step()
    assert np.array_equal(world.true_tip_force_n, world.tip_force_n)
    world.close()


def test_commands_move_the_arm_within_its_limits_through_the_trocar(kortex, bota, bus, config) -> None:
    rig = HardwareRig(config)
    rig.connect()
    try:
        assert isinstance(rig, Rig) and rig.paced and rig.rate_hz == pytest.approx(400.0, rel=0.01)
        # A target beyond the floor of the box and 3 cm to the side: the tip goes there at the
        # speed limit and stops on the floor.
        target = np.array([0.48, 0.01, -0.04])
        poses, t_s, raw, sensor_time = [], [], [], []
        start = time.monotonic()
        grip = 0.0
        while time.monotonic() - start < 1.6:
            if time.monotonic() - start > 0.8:
                grip = 1.0
            rig.command_tip(target)
            rig.set_grip(grip)
            rig.step()
            force, _ = rig.read_sensor()
            t_s.append(rig.t_s)
            raw.append(force)
            sensor_time.append(rig.last_reading.sensor_time_s)
            # The pose as of its last integration, at that time: the fake arm integrates its twist
            # when the rig's thread refreshes its feedback, so the pose read here may be a tick old.
            while True:
                at = kortex.pose_time_s
                state = arm_state(kortex)
                if kortex.pose_time_s == at:  # not integrated again while it was read
                    break
            poses.append((at or time.monotonic(), *state))
        wall_s = time.monotonic() - start
        closed = goal_ticks(bus)
    finally:
        rig.close()

    # Readings flow at the sensor's rate, on a clock that runs with the host's.
    spacing = np.diff(t_s)
    assert np.median(spacing) == pytest.approx(1.0 / 400.0, rel=0.05)
    assert np.all(spacing > 0)
    print(f"{len(t_s)} readings in {wall_s:.2f} s ({len(t_s) / wall_s:.0f} Hz of the sensor's {rig.rate_hz:.0f})")
    assert abs(t_s[-1] - time.monotonic()) < 0.5  # the emulator's thread may lag, not stop
    # The arm is read at its own control rate (40 Hz), not at every sensor frame (400 Hz).
    refreshes = kortex.log.count("udp.RefreshFeedback")
    print(f"the arm read {refreshes} times ({refreshes / wall_s:.0f} Hz)")
    assert 0 < refreshes < len(t_s) / 2
    # The raw force is the sensor's own reading, in its frame.
    assert np.allclose(raw, [default_wrench(s)[0] for s in sensor_time], atol=1e-5)

    tips = np.array([tip_from_tool_pose(RCM, pos, quat) for _, pos, quat in poses])
    times = np.array([t for t, _, _ in poses])
    # The shaft stays through the trocar the whole way (the P loop's lag stays within 1 mm).
    offsets = [shaft_offset_from_trocar_m(RCM, pos, quat) for _, pos, quat in poses]
    assert max(offsets) < 1e-3
    # Within the workspace: never below the floor (1 mm of tracking overshoot allowed).
    assert tips[:, 2].min() > FLOOR_Z_M - 1e-3
    # Within the speed limit, over windows of a few arm ticks.
    i = np.searchsorted(times, times + 0.1)
    ok = i < len(times)
    speed = np.linalg.norm(tips[i[ok]] - tips[ok], axis=1) / (times[i[ok]] - times[ok])
    assert speed.max() < 1.2 * config.max_tip_speed_m_s
    assert speed.max() > 0.5 * config.max_tip_speed_m_s  # and it did move
    # It got there: the target's x and y, z on the floor.
    assert tips[-1] == pytest.approx([0.48, 0.01, FLOOR_Z_M], abs=2e-3)
    # The roll the arm had is kept: the tool was not spun to a reference roll.
    assert kortex.base["tool_pose_theta_z"] == pytest.approx(START_THETA_DEG[2], abs=5.0)
    # The grip closed the jaws on the way.
    assert closed == expected_goal_ticks(config.dynamixel, 1.0)


def test_grip_reaches_the_servos_goal_positions(kortex, bota, bus, config) -> None:
    with HardwareRig(config) as rig:
        for grip in (0.0, 1.0, 0.4):
            start = time.monotonic()
            while time.monotonic() - start < 0.4:  # 3 rad/s rate limit: 0.2 s for a full opening
                rig.command_tip(None)
                rig.set_grip(grip)
                rig.step()
            assert goal_ticks(bus) == expected_goal_ticks(config.dynamixel, grip), grip
    assert kortex.twists == []  # no target: the arm was only held


def test_an_unplugged_sensor_stops_the_rig_and_close_still_makes_it_safe(kortex, bota, bus, config) -> None:
    rig = HardwareRig(config)
    rig.connect()
    for _ in range(100):
        rig.command_tip(np.array([0.46, 0.0, 0.0]))
        rig.set_grip(1.0)
        rig.step()
    assert kortex.twists and [bus.servo(i).get("Torque Enable") for i in IDS] == [1, 1, 1, 1]
    bota.unplug()
    log_at_unplug = len(kortex.log)
    with pytest.raises(RigError, match="force sensor failed: the Bota sensor .* was unplugged.*the arm is holding"):
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            rig.command_tip(np.array([0.46, 0.0, 0.0]))
            rig.step()
    assert "tcp.Stop" in kortex.log[log_at_unplug:]
    twists = len(kortex.twists)
    with pytest.raises(RigError, match="has stopped"):
        rig.step()  # a failed rig does not touch the devices again
    assert len(kortex.twists) == twists
    rig.close()
    after = kortex.log[log_at_unplug:]
    assert after[-5:] == ["tcp.Stop", "udp.CloseSession", "udp.disconnect", "tcp.CloseSession", "tcp.disconnect"]
    assert kortex.open_links == set()
    assert [bus.servo(i).get("Torque Enable") for i in IDS] == [0, 0, 0, 0]
    rig.close()  # twice is harmless


def test_a_tool_not_in_the_configured_trocar_is_refused_at_connect(kortex, bota, bus, config) -> None:
    from dataclasses import replace

    wrong = replace(config, rcm=RCMConfig(trocar_m=(0.40, 0.0, 0.12)))
    with pytest.raises(RigError, match="passes 50.0 mm from the configured trocar"):
        HardwareRig(wrong).connect()
    assert kortex.twists == [] and kortex.open_links == set()


def _follower_config(config: HardwareConfig, **kwargs) -> FollowerServiceConfig:
    return FollowerServiceConfig(rig="hardware", hardware=config, **kwargs)


def test_the_follower_service_runs_on_the_hardware_rig(kortex, bota, bus, config, tmp_path) -> None:
    record = tmp_path / "follower.npz"
    with open_session(ZenohOptions()) as session:
        stats = run_follower(session, _follower_config(config, duration_s=1.0, record=str(record)))
    models, nbytes = stats["sent"][keys.impedance("left")]
    # Sensor-paced: one sample per frame; a model every 1/100 s of sensor time after the tare.
    assert stats["samples"] > 0.6 * 400 * 1.0
    assert stats["samples"] <= stats["loop"]["ticks"] <= stats["samples"] + 1  # one sample per pass
    # On change: at least the 50 ms keep-alive.
    assert models >= 0.6 * 20 * (1.0 - 0.2) and 150 < nbytes / models < 2000  # an ImpedanceMsg, with a law once it has one
    saved = np.load(record)
    assert "true_n" not in saved.files and len(saved["measured_n"]) == stats["samples"]
    assert kortex.open_links == set() and [bus.servo(i).get("Torque Enable") for i in IDS] == [0, 0, 0, 0]


def test_the_service_stops_publishing_when_the_sensor_is_unplugged(kortex, bota, bus, config, tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record = tmp_path / "follower.npz"
    received: list[float] = []
    error: list[BaseException] = []
    with open_session(ZenohOptions(listen=(endpoint,))) as follower_session, \
            open_session(ZenohOptions(connect=(endpoint,))) as leader_session:
        leader_session.declare_subscriber(keys.impedance("left"), lambda _s: received.append(time.monotonic()))

        def serve() -> None:
            try:
                run_follower(follower_session, _follower_config(config, duration_s=10.0, record=str(record)))
            except RigError as exc:
                error.append(exc)

        thread = threading.Thread(target=serve)
        thread.start()
        deadline = time.monotonic() + 5.0
        while len(received) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        unplugged_at = time.monotonic()
        bota.unplug()
        thread.join(timeout=5.0)
        assert not thread.is_alive()
        stopped_at = time.monotonic()
        time.sleep(0.3)  # anything still in flight arrives
    assert len(error) == 1 and "force sensor failed" in str(error[0])
    assert len(received) >= 20
    assert stopped_at - unplugged_at < 1.0  # noticed at once, not at the 10 s duration
    assert max(received) < stopped_at + 0.1  # and the model stream ended with the service
    assert "tcp.Stop" in kortex.log and kortex.open_links == set()
    assert [bus.servo(i).get("Torque Enable") for i in IDS] == [0, 0, 0, 0]
    assert len(np.load(record)["measured_n"]) > 100  # the recording up to the fault is kept


def test_the_deploy_example_builds_a_hardware_configuration() -> None:
    lines = DEPLOY.read_text().splitlines()
    begin = lines.index("# --- hardware example: begin")
    end = lines.index("# --- hardware example: end")
    example = "\n".join(line.removeprefix("#").removeprefix(" ") for line in lines[begin + 1 : end])
    data = tomllib.loads(example)["follower"]
    config = build(FollowerServiceConfig, {"rig": "hardware", **data}, "follower")
    hw = config.hardware
    assert (hw.sensor, hw.arm, hw.instrument) == ("bota_serial", "kinova", "dynamixel")
    assert hw.bota_serial.sinc_length == 64 and hw.dynamixel.servo_ids == IDS
    assert hw.rcm.trocar_m == (0.45, 0.0, 0.12) and hw.kinova.workspace.max_m == (0.65, 0.30, 0.55)
    assert math.isclose(np.linalg.norm(hw.arm_tool_in_sensor_quat_wxyz), 1.0)


@pytest.mark.parametrize("data, message", [
    ({"rig": "robot"}, "rig must be one of hardware, sim"),
    ({"hardware": {"sensor": "ati"}}, "sensor 'ati' is not a backend; known: bota_serial, bota_vendor"),
    ({"hardware": {"instrument": "cable"}}, "instrument 'cable' is not a backend; known: dynamixel, sim"),
    ({"hardware": {"arm_tool_in_sensor_quat_wxyz": [0.0, 2.0, 0.0, 0.0]}}, "must be a unit quaternion"),
])
def test_a_bad_rig_configuration_names_the_key(data, message) -> None:
    with pytest.raises(ConfigError) as info:
        build(FollowerServiceConfig, data, "follower")
    assert message in str(info.value)


def test_a_stall_between_reading_the_arm_and_commanding_it_stops_the_arm_for_one_tick(kortex, bota, bus, config,
                                                                                     monkeypatch) -> None:
    """The Kinova adapter refuses a command whose reading is over 0.1 s old, and stops the arm.
    When the rig's own thread stalled between the two (a busy host), the rig goes on: the next
    tick reads the arm afresh and re-engages. A host that stalls three ticks in a row fails it."""
    rig = HardwareRig(config)
    rig.connect()
    try:
        plan = rig._next_setpoint
        stalls_left = [1]

        def stalled(setpoint_m, target_m):
            if rig.arm_ticks > 5 and stalls_left[0] > 0:
                stalls_left[0] -= 1
                time.sleep(0.15)  # between the tick's read and its command, past the adapter's 0.1 s
            return plan(setpoint_m, target_m)

        monkeypatch.setattr(rig, "_next_setpoint", stalled)
        deadline = time.monotonic() + 1.0
        stall_at = None
        while time.monotonic() < deadline:
            rig.command_tip(np.array([0.46, 0.0, 0.0]))
            rig.step()
            if rig.arm_stalls and stall_at is None:
                stall_at = len(kortex.log)
        # (one more stall of the host's own beside the one made here would count too)
        assert rig.failure is None and rig.arm_stalls >= 1
        assert kortex.log[stall_at - 1] == "tcp.Stop"  # the adapter stopped the arm
        assert "tcp.SendTwistCommand" in kortex.log[stall_at:]  # and the rig drove it again
        before = rig.arm_stalls
        stalls_left[0] = 3
        with pytest.raises(RigError, match="arm failed: Kinova Gen3: command_pose refused, feedback is"):
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                rig.command_tip(np.array([0.46, 0.0, 0.0]))
                rig.step()
        assert rig.arm_stalls - before >= 3  # each counted, the third in a row failing the rig
    finally:
        rig.close()
