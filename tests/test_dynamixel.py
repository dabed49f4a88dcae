"""The Dynamixel instrument: its safety math, the XM430 table, and the real SDK against a
byte-level protocol 2.0 servo emulator on a pty."""

from __future__ import annotations

import itertools
import math
import time

import dynamixel_sdk as dxl
import numpy as np
import pytest
from emulators.dynamixel import (
    ERR_ACCESS,
    ERR_DATA_LIMIT,
    ERR_DATA_RANGE,
    DynamixelBusEmulator,
    build_packet,
    crc16,
    stuff,
    unstuff,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from follower.instrument import control_table as ct
from follower.instrument.base import (
    Instrument,
    InstrumentCommand,
    InstrumentError,
    InstrumentLimits,
    JointRange,
    joint_targets,
    rate_limit,
)
from follower.instrument.dynamixel import (
    DynamixelInstrument,
    DynamixelInstrumentConfig,
    PositionGains,
)
from follower.instrument.sim import SimInstrument, SimInstrumentConfig

IDS = (1, 2, 3, 4)
LIMITS = InstrumentLimits()
STEP_RAD = LIMITS.max_speed_rad_s * 0.01  # the default period


SDK_LATENCY_TIMER_MS = 50
"""The SDK waits 2 × LATENCY_TIMER + 2 ms for a status packet (34 ms, sized for an FTDI
adapter's 16 ms latency timer). On a shared two-core machine the emulator's thread is now and
then not scheduled for that long, so the tests give it 102 ms."""


@pytest.fixture(autouse=True)
def _patient_sdk(monkeypatch):
    monkeypatch.setattr(dxl.port_handler, "LATENCY_TIMER", SDK_LATENCY_TIMER_MS)


def _status_timeout_s() -> float:
    return (2 * SDK_LATENCY_TIMER_MS + 2) / 1000


@pytest.fixture
def bus():
    with DynamixelBusEmulator(IDS) as emulator:
        yield emulator
    assert not emulator._thread.is_alive()


@pytest.fixture
def sdk(bus):
    port = dxl.PortHandler(bus.port)
    assert port.openPort() and port.setBaudRate(1_000_000)
    yield port, dxl.PacketHandler(2.0)
    port.closePort()


def _config(bus: DynamixelBusEmulator, **overrides) -> DynamixelInstrumentConfig:
    return DynamixelInstrumentConfig(port=bus.port, servo_ids=IDS, **overrides)


def _registers(bus, name):
    return [bus.servo(i).get(name) for i in IDS]


def _goals_after(instrument, bus):
    """Goal Position of every servo once the emulator has handled the last SYNC_WRITE (it has
    no status packet; the read's answer comes after it on the same bus)."""
    instrument.read()
    return _registers(bus, "Goal Position")


# -- protocol 2.0 framing ----------------------------------------------------------------------


def test_crc_of_the_emanual_ping_packet():
    # e-manual, protocol 2.0, PING example: FF FF FD 00 01 03 00 01 19 4E (CRC 0x4E19, LSB first)
    packet = bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
    assert crc16(packet[:-2]) == 0x4E19
    assert build_packet(1, bytes([0x01])) == packet
    assert dxl.PacketHandler(2.0).updateCRC(0, list(packet[:-2]), 8) == 0x4E19


@given(st.binary(max_size=64))
def test_stuffing_round_trip_and_no_header_inside(payload):
    stuffed = stuff(payload)
    assert unstuff(stuffed) == payload
    i = stuffed.find(b"\xff\xff\xfd")
    while i >= 0:  # every header pattern inside is followed by the stuffed FD
        assert stuffed[i + 3 : i + 4] == b"\xfd"
        i = stuffed.find(b"\xff\xff\xfd", i + 4)


@settings(max_examples=50)
@given(st.binary(min_size=1, max_size=40))
def test_stuffing_matches_the_sdk(payload):
    handler = dxl.PacketHandler(2.0)
    length = len(payload) + 2
    sdk_packet = handler.addStuffing([0xFF, 0xFF, 0xFD, 0x00, 1, length & 0xFF, length >> 8, *payload, 0, 0])
    ours = build_packet(1, payload)
    assert bytes(sdk_packet[:-2]) == ours[:-2]


# -- the real SDK against the emulator -----------------------------------------------------------


def test_ping_answers_model_number_and_a_missing_id_times_out(sdk):
    port, ph = sdk
    for servo_id in IDS:
        assert ph.ping(port, servo_id) == (ct.MODEL_NUMBER_XM430_W350, dxl.COMM_SUCCESS, 0)
    started = time.monotonic()
    _, result, _ = ph.ping(port, 9)
    assert result == dxl.COMM_RX_TIMEOUT
    assert time.monotonic() - started < _status_timeout_s() + 0.1


def test_broadcast_ping_finds_every_servo(sdk):
    port, ph = sdk
    found, result = ph.broadcastPing(port)
    assert result == dxl.COMM_SUCCESS
    assert sorted(found) == list(IDS)
    assert all(model == ct.MODEL_NUMBER_XM430_W350 for model, _firmware in found.values())


def test_read_write_and_stuffed_values_round_trip(sdk, bus):
    port, ph = sdk
    led = ct.CONTROL_TABLE["LED"].address
    assert ph.write1ByteTxRx(port, 2, led, 1) == (dxl.COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, led) == (1, dxl.COMM_SUCCESS, 0)
    # Extended position mode takes negative goals; -131073 is FF FF FD FF on the wire, which
    # both sides must stuff and unstuff.
    mode = ct.CONTROL_TABLE["Operating Mode"].address
    assert ph.write1ByteTxRx(port, 2, mode, int(ct.OperatingMode.EXTENDED_POSITION)) == (dxl.COMM_SUCCESS, 0)
    goal = ct.CONTROL_TABLE["Goal Position"].address
    value = -131073
    assert ct.to_unsigned(value, 4).to_bytes(4, "little") == b"\xff\xff\xfd\xff"
    assert ph.write4ByteTxRx(port, 2, goal, ct.to_unsigned(value, 4)) == (dxl.COMM_SUCCESS, 0)
    assert bus.servo(2).get("Goal Position") == value
    raw, result, error = ph.read4ByteTxRx(port, 2, goal)
    assert (ct.to_signed(raw, 4), result, error) == (value, dxl.COMM_SUCCESS, 0)


def test_eeprom_write_is_refused_while_torque_is_on(sdk, bus):
    port, ph = sdk
    mode = ct.CONTROL_TABLE["Operating Mode"].address
    torque = ct.CONTROL_TABLE["Torque Enable"].address
    assert ph.write1ByteTxRx(port, 1, torque, 1) == (dxl.COMM_SUCCESS, 0)
    result, error = ph.write1ByteTxRx(port, 1, mode, int(ct.OperatingMode.EXTENDED_POSITION))
    assert (result, error) == (dxl.COMM_SUCCESS, ERR_ACCESS)
    assert "not available" in ph.getRxPacketError(error)
    assert bus.servo(1).get("Operating Mode") == ct.OperatingMode.POSITION
    assert ph.write1ByteTxRx(port, 1, torque, 0) == (dxl.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, mode, int(ct.OperatingMode.EXTENDED_POSITION)) == (dxl.COMM_SUCCESS, 0)
    assert bus.servo(1).get("Operating Mode") == ct.OperatingMode.EXTENDED_POSITION


def test_out_of_range_values_and_read_only_addresses_are_refused(sdk, bus):
    port, ph = sdk
    p_gain = ct.CONTROL_TABLE["Position P Gain"].address
    assert ph.write2ByteTxRx(port, 3, p_gain, 20000) == (dxl.COMM_SUCCESS, ERR_DATA_RANGE)
    assert bus.servo(3).get("Position P Gain") == 800
    bus.servo(3).set("Max Position Limit", 3000)
    goal = ct.CONTROL_TABLE["Goal Position"].address
    assert ph.write4ByteTxRx(port, 3, goal, 3500) == (dxl.COMM_SUCCESS, ERR_DATA_LIMIT)
    assert bus.servo(3).get("Goal Position") == 2048
    present = ct.CONTROL_TABLE["Present Position"].address
    assert ph.write4ByteTxRx(port, 3, present, 100) == (dxl.COMM_SUCCESS, ERR_ACCESS)


def test_group_sync_write_then_sync_read(sdk, bus):
    port, ph = sdk
    goal = ct.CONTROL_TABLE["Goal Position"]
    present = ct.CONTROL_TABLE["Present Position"]
    for servo_id in IDS:  # no profile: the emulated servo jumps to its goal
        assert ph.write1ByteTxRx(port, servo_id, ct.CONTROL_TABLE["Torque Enable"].address, 1)[0] == dxl.COMM_SUCCESS
    targets = {1: 1000, 2: 1500, 3: 2500, 4: 3000}
    writer = dxl.GroupSyncWrite(port, ph, goal.address, goal.size)
    for servo_id, ticks in targets.items():
        assert writer.addParam(servo_id, list(ticks.to_bytes(4, "little")))
    assert writer.txPacket() == dxl.COMM_SUCCESS
    reader = dxl.GroupSyncRead(port, ph, present.address, present.size)
    for servo_id in IDS:
        assert reader.addParam(servo_id)
    assert reader.txRxPacket() == dxl.COMM_SUCCESS
    assert {i: reader.getData(i, present.address, present.size) for i in IDS} == targets


# -- the instrument on the emulated bus ----------------------------------------------------------


def test_connect_configures_every_servo_then_enables_torque(bus):
    cfg = _config(bus, gains=PositionGains(p=640, i=12, d=30), profile_velocity_rad_s=2.0,
                  profile_acceleration_rad_s2=20.0)
    with DynamixelInstrument(cfg) as instrument:
        assert isinstance(instrument, Instrument)
        assert _registers(bus, "Torque Enable") == [1, 1, 1, 1]
        assert _registers(bus, "Operating Mode") == [ct.OperatingMode.POSITION] * 4
        assert _registers(bus, "Position P Gain") == [640] * 4
        assert _registers(bus, "Position I Gain") == [12] * 4
        assert _registers(bus, "Position D Gain") == [30] * 4
        assert _registers(bus, "Profile Velocity") == [round(2.0 / ct.VELOCITY_UNIT_RAD_S)] * 4  # 83
        assert _registers(bus, "Profile Acceleration") == [round(20.0 / ct.PROFILE_ACCELERATION_UNIT_RAD_S2)] * 4
        pitch_ticks = round(1.40 / ct.RAD_PER_TICK)
        assert bus.servo(2).get("Min Position Limit") == 2048 - pitch_ticks
        assert bus.servo(2).get("Max Position Limit") == 2048 + pitch_ticks
        assert _registers(bus, "Goal Position") == [2048] * 4  # held where the servos were
        writes = [name for name, _ in bus.servo(1).writes]
        assert writes[0] == "Torque Enable" and writes[-1] == "Torque Enable"
        assert writes.index("Goal Position") < len(writes) - 1
    assert _registers(bus, "Torque Enable") == [0, 0, 0, 0]


def test_command_writes_limited_rate_limited_goal_ticks(bus):
    zeros, directions = (2048, 2000, 2100, 1950), (1, -1, 1, -1)
    cfg = _config(bus, zero_offset_ticks=zeros, directions=directions)
    for servo_id, zero in zip(IDS, zeros):  # servos resting at their zeros
        bus.servo(servo_id).set("Present Position", zero)
    with DynamixelInstrument(cfg) as instrument:
        wide = InstrumentCommand(wrist_pitch_rad=10.0, wrist_yaw_rad=0.3, grip=0.5, roll_rad=-0.05)
        instrument.command(wide)
        # One step: every joint moves at most max_speed × period = 0.03 rad (20 ticks).
        assert _goals_after(instrument, bus) == [2048 - 20, 2000 - 20, 2100 + 20, 1950 - 20]
        for _ in range(60):
            instrument.command(wide)
        opening = 0.5 * LIMITS.max_opening_rad
        jaw1, jaw2 = 0.3 + opening / 2, 0.3 - opening / 2
        assert _goals_after(instrument, bus) == [
            2048 + ct.rad_to_ticks(-0.05),
            2000 - ct.rad_to_ticks(1.40),  # pitch clamped to its limit, direction -1
            2100 + ct.rad_to_ticks(jaw1),
            1950 - ct.rad_to_ticks(jaw2),
        ]
    assert _registers(bus, "Torque Enable") == [0, 0, 0, 0]


def test_read_reports_joint_state_in_si_units(bus):
    cfg = _config(bus, zero_offset_ticks=(2048, 2000, 2048, 2048), directions=(1, -1, 1, 1))
    with DynamixelInstrument(cfg) as instrument:
        roll, pitch = bus.servo(1), bus.servo(2)
        roll.set("Goal Position", 3072)
        roll.set("Present Position", 3072)
        roll.set("Present Current", -100)
        start_rad = -(pitch.get("Present Position") - 2000) * ct.RAD_PER_TICK  # direction -1, zero at 2000
        set_at = time.monotonic()
        pitch.set("Goal Position", 3000)  # far away: moving at the profile velocity
        state = instrument.read()
        read_by = time.monotonic()
    assert state.position_rad[0] == pytest.approx(math.pi / 2)
    assert state.current_a[0] == pytest.approx(-0.269)
    assert not state.moving[0] and state.velocity_rad_s[0] == 0.0
    assert state.moving[1]
    profile_units = round(cfg.profile_velocity_rad_s / ct.VELOCITY_UNIT_RAD_S)
    assert state.velocity_rad_s[1] == pytest.approx(-profile_units * 0.229 * 2 * math.pi / 60)
    # Just started toward 3000, direction -1: at most as far as the profile velocity goes between
    # the goal and the read (however slowly the host ran), and half a tick of rounding.
    travelled_max_rad = profile_units * ct.VELOCITY_UNIT_RAD_S * (read_by - set_at) + 0.5 * ct.RAD_PER_TICK
    assert start_rad - travelled_max_rad <= state.position_rad[1] <= start_rad + 0.5 * ct.RAD_PER_TICK <= 0.0
    assert state.fresh.all() and not state.hardware_error.any()


def test_a_silent_servo_is_tolerated_then_raises_naming_it(bus):
    with DynamixelInstrument(_config(bus, max_consecutive_read_failures=3)) as instrument:
        bus.servo(3).silent = True
        started = time.monotonic()
        for _ in range(2):
            state = instrument.read()
            assert state.fresh.tolist() == [True, True, False, True]
        with pytest.raises(InstrumentError, match=r"servo 3 did not answer 3 consecutive reads.*no status packet") as info:
            instrument.read()
        elapsed = time.monotonic() - started
        assert info.value.servo_id == 3
        assert elapsed < 3 * _status_timeout_s() + 0.2  # three reads, each one status timeout
    assert [bus.servo(i).get("Torque Enable") for i in (1, 2, 4)] == [0, 0, 0]


def test_a_servo_that_comes_back_resets_its_failure_count(bus):
    with DynamixelInstrument(_config(bus, max_consecutive_read_failures=2)) as instrument:
        for _ in range(3):
            bus.servo(2).silent = True
            assert not instrument.read().fresh[1]
            bus.servo(2).silent = False
            assert instrument.read().fresh.all()


def test_corrupt_status_packets_count_as_failed_reads(bus):
    with DynamixelInstrument(_config(bus, max_consecutive_read_failures=2)) as instrument:
        bus.servo(4).corrupt_crc = True
        assert instrument.read().fresh.tolist() == [True, True, True, False]
        with pytest.raises(InstrumentError, match="servo 4 .*Incorrect status packet") as info:
            instrument.read()
        assert info.value.servo_id == 4
        bus.servo(4).corrupt_crc = False


def test_a_hardware_error_raises_at_once_with_its_bits(bus):
    with DynamixelInstrument(_config(bus)) as instrument:
        bus.servo(2).inject_hardware_error(int(ct.HardwareError.OVERLOAD | ct.HardwareError.OVERHEATING))
        with pytest.raises(InstrumentError, match="servo 2 hardware error: overheating, overload") as info:
            instrument.read()
    assert info.value.servo_id == 2
    assert info.value.state.hardware_error.tolist() == [0, 0x24, 0, 0]
    assert _registers(bus, "Torque Enable") == [0, 0, 0, 0]


def test_connect_names_a_missing_servo_and_leaves_the_port_closed():
    with DynamixelBusEmulator((1, 2, 4)) as bus:
        instrument = DynamixelInstrument(DynamixelInstrumentConfig(port=bus.port, servo_ids=IDS))
        with pytest.raises(InstrumentError, match="servo 3 did not answer ping") as info:
            instrument.connect()
        assert info.value.servo_id == 3
        assert not instrument.is_connected
        assert [bus.servo(i).get("Torque Enable") for i in (1, 2, 4)] == [0, 0, 0]


def test_connect_checks_the_model_number(bus):
    bus.servo(2).set("Model Number", 1060)  # an XL430-W250
    with pytest.raises(InstrumentError, match="servo 2 is model 1060, expected 1020"):
        DynamixelInstrument(_config(bus)).connect()


def test_a_servo_in_shutdown_aborts_connect_with_all_torque_off(bus):
    bus.servo(4).inject_hardware_error(int(ct.HardwareError.ELECTRICAL_SHOCK))
    instrument = DynamixelInstrument(_config(bus))
    with pytest.raises(InstrumentError, match="servo 4 write Torque Enable = 1.*not available") as info:
        instrument.connect()
    assert info.value.servo_id == 4
    assert not instrument.is_connected
    assert _registers(bus, "Torque Enable") == [0, 0, 0, 0]


def test_a_lost_status_packet_at_connect_is_tried_again(bus):
    bus.servo(2).lose_replies = 2  # two answers lost in a row, within three attempts
    with DynamixelInstrument(_config(bus)):
        assert _registers(bus, "Torque Enable") == [1, 1, 1, 1]
    assert bus.servo(2).lose_replies == 0


def test_a_servo_whose_answers_stay_lost_aborts_connect_naming_it(bus):
    instrument = DynamixelInstrument(_config(bus))
    bus.servo(3).lose_replies = instrument.config.connect_attempts
    with pytest.raises(InstrumentError, match="servo 3 did not answer ping.*no status packet") as info:
        instrument.connect()
    assert info.value.servo_id == 3
    assert not instrument.is_connected
    assert _registers(bus, "Torque Enable") == [0, 0, 0, 0]


def test_close_runs_after_an_error_in_the_with_block(bus):
    with pytest.raises(RuntimeError, match="planner"), DynamixelInstrument(_config(bus)):
        assert _registers(bus, "Torque Enable") == [1, 1, 1, 1]
        raise RuntimeError("planner failed")
    assert _registers(bus, "Torque Enable") == [0, 0, 0, 0]


def test_close_with_a_silent_servo_still_closes_the_port(bus):
    instrument = DynamixelInstrument(_config(bus))
    instrument.connect()
    bus.servo(1).silent = True
    started = time.monotonic()
    instrument.close()
    # Each confirming write is tried connect_attempts times; the silent servo's cost no more.
    assert time.monotonic() - started < instrument.config.connect_attempts * _status_timeout_s() + 0.2
    assert not instrument.is_connected
    assert [bus.servo(i).get("Torque Enable") for i in (2, 3, 4)] == [0, 0, 0]
    instrument.close()  # a second close is harmless


def test_config_rejects_ranges_the_servo_cannot_hold():
    with pytest.raises(ValueError, match="outside one turn"):
        DynamixelInstrumentConfig(port="x", limits=InstrumentLimits(roll=JointRange(-math.pi, math.pi)))
    DynamixelInstrumentConfig(
        port="x", limits=InstrumentLimits(roll=JointRange(-4.0, 4.0)), operating_mode=ct.OperatingMode.EXTENDED_POSITION
    )
    with pytest.raises(ValueError, match="distinct"):
        DynamixelInstrumentConfig(port="x", servo_ids=(1, 1, 2, 3))
    with pytest.raises(ValueError, match="gain p"):
        PositionGains(p=20000)


# -- the pure safety math --------------------------------------------------------------------


def test_jaw_mapping_opens_symmetrically_about_the_yaw():
    open_ = joint_targets(InstrumentCommand(0.2, 0.1, grip=0.0), LIMITS)
    closed = joint_targets(InstrumentCommand(0.2, 0.1, grip=1.0), LIMITS)
    np.testing.assert_allclose(open_, [0.0, 0.2, 0.1 + LIMITS.max_opening_rad / 2, 0.1 - LIMITS.max_opening_rad / 2])
    np.testing.assert_allclose(closed, [0.0, 0.2, 0.1, 0.1])


def test_near_the_jaw_limit_the_yaw_gives_way_not_the_grip():
    limits = InstrumentLimits(yaw=JointRange(-1.6, 1.6), jaw=JointRange(-1.75, 1.75), max_opening_rad=1.0)
    targets = joint_targets(InstrumentCommand(0.0, 1.6, grip=0.0), limits)
    assert targets[2] == pytest.approx(1.75)
    assert targets[2] - targets[3] == pytest.approx(1.0)


@given(
    st.floats(-10, 10), st.floats(-10, 10), st.floats(0, 1), st.floats(-10, 10),
)
def test_joint_targets_stay_inside_every_limit(pitch, yaw, grip, roll):
    targets = joint_targets(InstrumentCommand(pitch, yaw, grip, roll), LIMITS)
    for value, joint_range in zip(targets, LIMITS.joint_ranges()):
        assert joint_range.min_rad - 1e-12 <= value <= joint_range.max_rad + 1e-12
    assert targets[2] - targets[3] == pytest.approx((1 - grip) * LIMITS.max_opening_rad)
    assert LIMITS.yaw.min_rad - 1e-12 <= (targets[2] + targets[3]) / 2 <= LIMITS.yaw.max_rad + 1e-12


@given(
    st.lists(st.floats(-100, 100), min_size=4, max_size=4),
    st.lists(st.floats(-100, 100), min_size=4, max_size=4),
    st.floats(0, 1),
)
def test_rate_limit_bounds_each_step(target, previous, step):
    out = rate_limit(np.array(target), np.array(previous), step)
    assert np.all(np.abs(out - np.array(previous)) <= step + 1e-9)
    reachable = np.abs(np.array(target) - np.array(previous)) <= step
    np.testing.assert_allclose(out[reachable], np.array(target)[reachable])


def test_commands_reject_nonsense():
    with pytest.raises(ValueError, match="grip"):
        InstrumentCommand(0.0, 0.0, grip=1.5)
    with pytest.raises(ValueError, match="finite"):
        InstrumentCommand(math.nan, 0.0, grip=0.5)
    with pytest.raises(ValueError, match="jaw range"):
        InstrumentLimits(max_opening_rad=4.0)


# -- control table and units -------------------------------------------------------------------


def test_control_table_matches_the_xm430_emanual():
    expected = {
        "Model Number": (0, 2), "ID": (7, 1), "Baud Rate": (8, 1), "Return Delay Time": (9, 1),
        "Operating Mode": (11, 1), "Velocity Limit": (44, 4), "Max Position Limit": (48, 4),
        "Min Position Limit": (52, 4), "Torque Enable": (64, 1), "LED": (65, 1),
        "Status Return Level": (68, 1), "Hardware Error Status": (70, 1), "Velocity I Gain": (76, 2),
        "Velocity P Gain": (78, 2), "Position D Gain": (80, 2), "Position I Gain": (82, 2),
        "Position P Gain": (84, 2), "Profile Acceleration": (108, 4), "Profile Velocity": (112, 4),
        "Goal Position": (116, 4), "Moving": (122, 1), "Present Current": (126, 2),
        "Present Velocity": (128, 4), "Present Position": (132, 4), "Present Temperature": (146, 1),
    }
    assert {name: tuple(ct.CONTROL_TABLE[name]) for name in expected} == expected
    registers = sorted(ct.CONTROL_TABLE.values())
    for before, after in itertools.pairwise(registers):
        assert before.address + before.size <= after.address  # no overlaps


def test_unit_conversions():
    assert ct.ticks_to_rad(1) == pytest.approx(math.radians(0.088), rel=2e-3)
    assert ct.rad_to_ticks(math.pi) == 2048
    assert ct.velocity_units_to_rad_s(1) == pytest.approx(0.229 * 2 * math.pi / 60)
    assert ct.current_units_to_a(1193) == pytest.approx(3.209, abs=1e-3)
    assert ct.to_signed(0xFFFFFFFF, 4) == -1 and ct.to_unsigned(-1, 2) == 0xFFFF
    assert ct.describe_hardware_error(0x24) == "overheating, overload"
    assert ct.describe_hardware_error(0) == "none"


@given(st.integers(-1_048_575, 1_048_575))
def test_ticks_round_trip(ticks):
    assert ct.rad_to_ticks(ct.ticks_to_rad(ticks)) == ticks
    assert ct.to_signed(ct.to_unsigned(ticks, 4), 4) == ticks


# -- the simulated instrument ------------------------------------------------------------------


def test_sim_instrument_tracks_with_the_same_limits_and_speed_cap():
    cfg = SimInstrumentConfig(time_constant_s=0.02, max_joint_speed_rad_s=2.0)
    with SimInstrument(cfg) as sim:
        assert isinstance(sim, Instrument)
        for _ in range(300):
            sim.command(InstrumentCommand(wrist_pitch_rad=5.0, wrist_yaw_rad=0.0, grip=1.0))
            sim.step(0.01)
            assert np.all(np.abs(sim.read().velocity_rad_s) <= 2.0 + 1e-9)
        state = sim.read()
    assert state.position_rad[1] == pytest.approx(LIMITS.pitch.max_rad, abs=1e-3)
    assert state.jaw_opening_rad == pytest.approx(0.0)
    with pytest.raises(InstrumentError):
        sim.read()
