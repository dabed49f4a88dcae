"""The real follower rig: a Kinova arm carrying the instrument through the trocar, a Bota F/T sensor
between them, and the instrument's servos, composed into one ``follower.rig.Rig``.

Timing. The sensor paces the loop: ``step`` blocks on its next frame, so ``rate_hz`` is the
sensor's rate. The arm is read and commanded at its own control rate (Kinova: 40 Hz, the rate
its high-level twist path refreshes at), the instrument at its servo period; both happen inside
the ``step`` whose frame reaches their tick. ``t_s`` is the sensor's own timestamp (evenly
spaced, unlike host receipt times, which bunch up with USB polling) mapped onto the host's
``time.monotonic`` clock by an offset that follows the host slowly, so a sensor crystal that
drifts by tens of ppm does not drift the staleness checks against commands stamped on arrival.

Kinematics. A tip target goes through ``clamp_tip_to_workspace`` and ``pivot_step`` (speed
bound, shaft through the trocar) onto a setpoint that advances from the previous setpoint, not
from the measured tip: the arm's P loop then tracks a moving setpoint instead of crawling
toward one a single step ahead of it. The step is also shortened so that neither the flange's
speed nor the shaft's turn rate exceeds the configured bounds: a saturated arm would lag in
position and orientation by different amounts and lever the shaft against the trocar. The
setpoint becomes an arm pose with ``tool_pose_for_tip`` at the roll the arm had when it
connected (the tool is never spun to a reference roll on the first command).

Frames. ``follower.robot.rcm`` and the pipeline's gravity and trocar compensation use the sim's
sensor frame: z along the shaft pointing out of the patient. The Bota sensor is taken to be
mounted in that frame (its z along the shaft, away from the tool), so its ``force_n`` goes to
the pipeline unchanged. A Kinova Gen3's tool frame has z pointing from the flange toward the
tool, i.e. into the patient; ``HardwareConfig.arm_tool_in_sensor_quat_wxyz`` is that fixed
rotation (default 180° about x), applied explicitly both ways.

Safety. Any ``SensorError``, ``ArmError`` or ``InstrumentError`` holds the arm, leaves the jaws as
they are (a held needle stays held) and raises ``RigError``; the rig then refuses to step. One
refusal is not a failure: an arm that refuses a command because its reading, taken at the start
of the same tick, has grown older than its adapter allows (``StaleFeedbackError``: this host
stalled the rig's thread between the two) has stopped itself; the rig counts it
(``arm_stalls``) and the next tick reads the arm afresh and re-engages from where the tip is.
Three such ticks in a row fail the rig (``ARM_STALLS_IN_A_ROW_MAX``).
``close`` always holds the arm, turns the instrument's torque off, closes the sensor and the
arm, each step running even when an earlier one failed.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Self

import numpy as np

from follower.instrument.base import InstrumentCommand, InstrumentError
from follower.instrument.dynamixel import DynamixelInstrument, DynamixelInstrumentConfig
from follower.instrument.sim import SimInstrument, SimInstrumentConfig
from follower.rig import RigError
from follower.robot.base import ArmError, ArmFeedback, ArmPose, StaleFeedbackError
from follower.robot.kinova import KinovaGen3Arm, KinovaGen3Config
from follower.robot.rcm import (
    RCMConfig,
    flange_rotation,
    pivot_step,
    shaft_offset_from_trocar_m,
    tip_from_tool_pose,
    tool_pose_for_tip,
)
from follower.robot.sim import RobotState
from follower.sensors.base import ForceTorqueReading, SensorError
from follower.sensors.bota_serial import BotaSerialConfig, BotaSerialSensor
from follower.sensors.bota_vendor import BotaVendorConfig, BotaVendorSensor
from shared.geometry import matrix_from_quat, quat_conjugate, quat_multiply

_log = logging.getLogger(__name__)
ARM_STALLS_IN_A_ROW_MAX = 3
"""Arm ticks in a row whose command came too late after their reading, at which the rig fails."""

DEVICE_ERRORS = (SensorError, ArmError, InstrumentError)


class Device(NamedTuple):
    """A backend as built from the configuration: the device and its nominal period."""

    device: Any
    period_s: Callable[[], float]
    """Nominal time between samples or commands; asked after connect (some only know then)."""


def _bota_serial(config: HardwareConfig) -> Device:
    return Device(BotaSerialSensor(config.bota_serial), lambda: config.bota_serial.period_s)


def _bota_vendor(config: HardwareConfig) -> Device:
    sensor = BotaVendorSensor(config.bota_vendor)  # imports bota_driver, an optional extra
    return Device(sensor, lambda: sensor.expected_period_s)


def _kinova(config: HardwareConfig) -> Device:
    return Device(KinovaGen3Arm(config.kinova), lambda: 1.0 / config.kinova.control_rate_hz)


def _dynamixel(config: HardwareConfig) -> Device:
    return Device(DynamixelInstrument(config.dynamixel), lambda: config.dynamixel.period_s)


def _sim_instrument(config: HardwareConfig) -> Device:
    return Device(SimInstrument(config.sim_instrument), lambda: config.sim_instrument.period_s)


SENSORS: dict[str, Callable[[HardwareConfig], Device]] = {"bota_serial": _bota_serial, "bota_vendor": _bota_vendor}
ARMS: dict[str, Callable[[HardwareConfig], Device]] = {"kinova": _kinova}
INSTRUMENTS: dict[str, Callable[[HardwareConfig], Device]] = {"dynamixel": _dynamixel, "sim": _sim_instrument}
"""Backends by the name the configuration uses; ``sim`` is an instrument that accepts and limits
commands without moving anything, for a rig whose wrist is not mounted yet."""


@dataclass(frozen=True)
class HardwareConfig:
    """Which devices make up the rig and how they are mounted. Each backend's own settings sit
    in the table named after it (``[follower.hardware.bota_serial]`` …); only the chosen
    backend's table is used. The tool length is ``rcm.tool_length_m``: the distance from the
    point the arm reports as its tool pose to the instrument's tip."""

    sensor: str = "bota_serial"
    """``bota_serial`` (SensONE over USB, pyserial) or ``bota_vendor`` (Bota's bota_driver)."""
    bota_serial: BotaSerialConfig = field(default_factory=lambda: BotaSerialConfig(port="/dev/ttyUSB0"))
    bota_vendor: BotaVendorConfig = field(default_factory=BotaVendorConfig)
    arm: str = "kinova"
    kinova: KinovaGen3Config = field(default_factory=KinovaGen3Config)
    instrument: str = "dynamixel"
    """``dynamixel`` (four XM430 servos) or ``sim``."""
    dynamixel: DynamixelInstrumentConfig = field(default_factory=lambda: DynamixelInstrumentConfig(port="/dev/ttyUSB1"))
    sim_instrument: SimInstrumentConfig = field(default_factory=SimInstrumentConfig)
    rcm: RCMConfig = field(default_factory=RCMConfig)
    """The trocar and its limits, in the arm's base frame."""
    arm_tool_in_sensor_quat_wxyz: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 0.0)
    """Orientation of the arm's reported tool frame in the sensor (RCM flange) frame:
    R_arm_tool = R_sensor · R(q). 180° about x: the Kinova tool frame's z points into the patient,
    the sensor frame's out of it, and their x axes coincide."""
    home_tip_m: tuple[float, float, float] = (0.0, 0.0, 0.010)
    """Tip position for the leader's workspace centre, in the arm's base frame; inside the
    trocar's limits."""
    max_tip_speed_m_s: float = 0.05
    """Fastest the tip setpoint moves."""
    max_flange_speed_m_s: float = 0.08
    """Fastest the arm's tool point moves; below the arm's own limit (Kinova: 0.1 m/s) so the
    arm never saturates and bends the shaft at the trocar."""
    max_shaft_rate_rad_s: float = 0.4
    """Fastest the shaft turns about the trocar; below the arm's own limit (Kinova: 0.5 rad/s)."""
    max_trocar_offset_m: float = 0.005
    """At connect the measured shaft must pass this close to ``rcm.trocar_m``: farther means the
    tool is not in the port as configured (or the mounting rotation is wrong), and pivoting
    about the configured point would drag the abdominal wall."""
    clock_time_constant_s: float = 10.0
    """How slowly the sensor-to-host clock offset follows the host: long enough to average out
    USB receipt jitter, short against the drift of a sensor crystal."""

    def __post_init__(self) -> None:
        for name, chosen, known in (("sensor", self.sensor, SENSORS), ("arm", self.arm, ARMS),
                                    ("instrument", self.instrument, INSTRUMENTS)):
            if chosen not in known:
                raise ValueError(f"{name} {chosen!r} is not a backend; known: {', '.join(sorted(known))}")
        quat = np.asarray(self.arm_tool_in_sensor_quat_wxyz, dtype=float)
        if quat.shape != (4,) or abs(float(np.linalg.norm(quat)) - 1.0) > 1e-6:
            raise ValueError(f"arm_tool_in_sensor_quat_wxyz must be a unit quaternion, got {self.arm_tool_in_sensor_quat_wxyz}")
        for name in ("max_tip_speed_m_s", "max_flange_speed_m_s", "max_shaft_rate_rad_s", "max_trocar_offset_m",
                     "clock_time_constant_s"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be > 0 and finite, got {value}")
        if len(self.home_tip_m) != 3:
            raise ValueError(f"home_tip_m needs 3 components, got {self.home_tip_m}")


class _SensorTimeline:
    """Sensor timestamps on the host's monotonic clock: t = sensor time + offset, the offset an
    exponential average of (receipt time − sensor time). A stall that delays receipt by s
    seconds moves t by at most s·dt/τ per frame, so t keeps increasing for any stall below τ."""

    def __init__(self, time_constant_s: float) -> None:
        self.time_constant_s = time_constant_s
        self._offset_s: float | None = None
        self._last_sensor_s = -math.inf

    def t_s(self, reading: ForceTorqueReading) -> float:
        observed = reading.t_s - reading.sensor_time_s
        if self._offset_s is None or reading.sensor_time_s < self._last_sensor_s:
            self._offset_s = observed  # first frame, or a sensor that restarted its clock
        else:
            dt_s = reading.sensor_time_s - self._last_sensor_s
            self._offset_s += min(dt_s / self.time_constant_s, 1.0) * (observed - self._offset_s)
        self._last_sensor_s = reading.sensor_time_s
        return reading.sensor_time_s + self._offset_s


class HardwareRig:
    """The real rig (see the module docstring). ``with HardwareRig(config) as rig:`` connects
    and closes; the service calls ``connect`` itself."""

    paced = True

    def __init__(self, config: HardwareConfig) -> None:
        self.config = config
        sensor, arm, instrument = (SENSORS[config.sensor](config), ARMS[config.arm](config),
                                   INSTRUMENTS[config.instrument](config))
        self.sensor, self.arm, self.instrument = sensor.device, arm.device, instrument.device
        self._periods = {"sensor": sensor.period_s, "arm": arm.period_s, "instrument": instrument.period_s}
        self.home_tip_m = np.array(config.home_tip_m, dtype=float)
        self._tool_offset = np.asarray(config.arm_tool_in_sensor_quat_wxyz, dtype=float)
        self._timeline = _SensorTimeline(config.clock_time_constant_s)
        self.rate_hz = self.dt_s = math.nan
        self.arm_period_s = self.instrument_period_s = math.nan
        self._t_s = time.monotonic()
        self._reading: ForceTorqueReading | None = None
        self._feedback: ArmFeedback | None = None
        self._tip_m = np.zeros(3)
        self._tip_vel_m_s = np.zeros(3)
        self._sensor_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._roll_rad = 0.0
        self._target_m: np.ndarray | None = None
        self._setpoint_m: np.ndarray | None = None
        self._holding = True
        self._instrument_command = InstrumentCommand(0.0, 0.0, 0.0)
        self._next_arm_s = -math.inf
        self._next_instrument_s = -math.inf
        self._connected = False
        self._arm_up = False
        self.failure: RigError | None = None
        """The error that stopped the rig, once one has."""
        self.arm_ticks = 0
        """Arm read → command cycles run."""
        self.arm_stalls = 0
        """Arm ticks whose command the arm refused as too late after their own reading."""
        self._stalls_in_a_row = 0

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self) -> None:
        """Arm first (so it can be held whatever fails next), then instrument, then sensor.
        On any failure everything opened is closed again and ``RigError`` raised."""
        if self._connected:
            return
        self._connected = True  # from here on close() tears down whatever came up
        try:
            self.arm.connect()
            self._arm_up = True
            self.arm.hold()
            feedback = self.arm.read()
            self._take_feedback(feedback)
            offset_m = shaft_offset_from_trocar_m(self.config.rcm, feedback.pose.pos_m, self._sensor_quat)
            if offset_m > self.config.max_trocar_offset_m:
                raise ArmError(
                    f"the shaft passes {offset_m * 1e3:.1f} mm from the configured trocar "
                    f"{self.config.rcm.trocar_m} (allowed {self.config.max_trocar_offset_m * 1e3:.1f} mm): "
                    "check rcm.trocar_m, rcm.tool_length_m and arm_tool_in_sensor_quat_wxyz")
            self._roll_rad = self._measured_roll_rad()
            self.instrument.connect()
            self.sensor.connect()
            self.dt_s = float(self._periods["sensor"]())
            self.rate_hz = 1.0 / self.dt_s
            self.arm_period_s = float(self._periods["arm"]())
            self.instrument_period_s = float(self._periods["instrument"]())
        except BaseException as exc:
            try:
                self.close()
            except RigError:
                _log.exception("closing the rig after a failed connect")
            if isinstance(exc, (*DEVICE_ERRORS, OSError)):
                raise RigError(f"the hardware rig could not connect: {exc}") from exc
            raise  # e.g. ImportError naming the vendor package to install

    def close(self) -> None:
        """Hold the arm, instrument torque off, close the sensor, close the arm: every step runs;
        the first failure is raised as ``RigError`` once all have."""
        if not self._connected:
            return
        self._connected = False
        errors: list[BaseException] = []
        steps = [("close the instrument", self.instrument.close), ("close the sensor", self.sensor.close),
                 ("close the arm", self.arm.close)]
        if self._arm_up:  # first of all: the arm must not keep moving while the rest shuts down
            steps.insert(0, ("hold the arm", self.arm.hold))
        self._arm_up = False
        for what, action in steps:
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - the next device must still be made safe
                _log.warning("hardware rig: could not %s: %s", what, exc)
                errors.append(exc)
        if errors:
            raise RigError(f"the hardware rig did not shut down cleanly: {errors[0]}") from errors[0]

    # -- the Rig protocol --------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self._t_s

    @property
    def last_reading(self) -> ForceTorqueReading | None:
        """The sensor's last frame in full (torque, temperature, status), for monitoring."""
        return self._reading

    @property
    def true_tip_force_n(self) -> None:
        return None  # a real rig only measures

    def command_tip(self, target_m: np.ndarray | None) -> None:
        """Store the target; it reaches the arm at the arm's next control tick."""
        self._target_m = None if target_m is None else np.array(target_m, dtype=float)

    def set_grip(self, grip: float, wrist_pitch_rad: float = 0.0, wrist_yaw_rad: float = 0.0,
                 roll_rad: float = 0.0) -> None:
        """Jaw closure 0 … 1; the wrist stays at zero unless its angles are given. Sent at the
        instrument's next tick."""
        grip = min(max(float(grip), 0.0), 1.0) if math.isfinite(grip) else self._instrument_command.grip
        self._instrument_command = InstrumentCommand(wrist_pitch_rad, wrist_yaw_rad, grip, roll_rad)

    def step(self) -> None:
        """Wait for the next sensor frame; run the arm's and the instrument's ticks when due."""
        if self.failure is not None:
            raise RigError(f"the hardware rig has stopped: {self.failure}") from self.failure
        if not self._connected:
            raise RigError("the hardware rig is not connected: call connect()")
        reading = self._guard("force sensor", self.sensor.read)
        self._reading = reading
        self._t_s = self._timeline.t_s(reading)
        now = reading.t_s
        if now >= self._next_arm_s:
            self._next_arm_s = _next_tick(self._next_arm_s, now, self.arm_period_s)
            self._guard("arm", self._arm_tick)
        if now >= self._next_instrument_s:
            self._next_instrument_s = _next_tick(self._next_instrument_s, now, self.instrument_period_s)
            self._guard("instrument", self._instrument_tick)

    def read_sensor(self) -> tuple[np.ndarray, RobotState]:
        """The frame's force in the sensor frame, and the tip's state from the last arm reading,
        carried forward at its velocity to this frame's time (at most one arm period), so the
        2 kHz motion the pipeline differentiates has no 40 Hz staircase in it."""
        if self._reading is None or self._feedback is None:
            raise RigError("no sensor frame yet: call step() first")
        ahead_s = min(max(self._reading.t_s - self._feedback.t_s, 0.0), self.arm_period_s)
        tip = self._tip_m + self._tip_vel_m_s * ahead_s
        state = RobotState(self._t_s, tip, self._tip_vel_m_s.copy(), self._sensor_quat.copy())
        return np.array(self._reading.force_n), state

    # -- device ticks ------------------------------------------------------------------------

    def _arm_tick(self) -> None:
        self._take_feedback(self.arm.read())
        self.arm_ticks += 1
        if self._target_m is None:
            if not self._holding:
                self.arm.hold()
                self._holding = True
            self._setpoint_m = None
            return
        if self._setpoint_m is None:  # (re)engaging: start from where the tip is
            self._setpoint_m = self._tip_m.copy()
        self._setpoint_m = self._next_setpoint(self._setpoint_m, self._target_m)
        flange_pos_m, flange_quat = tool_pose_for_tip(self.config.rcm, self._setpoint_m, self._roll_rad)
        try:
            self.arm.command_pose(ArmPose(pos_m=flange_pos_m, quat_wxyz=quat_multiply(flange_quat, self._tool_offset)))
        except StaleFeedbackError:
            self.arm_stalls += 1
            self._stalls_in_a_row += 1
            if self._stalls_in_a_row >= ARM_STALLS_IN_A_ROW_MAX:
                raise  # a host that stalls every tick cannot drive the arm: the rig fails
            _log.warning("hardware rig: the arm refused a command as too late after its reading "
                         "(this thread stalled); it has stopped, the next tick re-engages")
            self._holding, self._setpoint_m = True, None
            return
        self._stalls_in_a_row = 0
        self._holding = False

    def _next_setpoint(self, setpoint_m: np.ndarray, target_m: np.ndarray) -> np.ndarray:
        """``pivot_step`` toward the target, shortened until the flange and the shaft move
        within their bounds over one arm period."""
        cfg, period_s = self.config, self.arm_period_s
        max_step_m = cfg.max_tip_speed_m_s * period_s
        flange_pos_m, _ = tool_pose_for_tip(cfg.rcm, setpoint_m, self._roll_rad)
        shaft = _unit(flange_pos_m - setpoint_m)
        for _ in range(4):  # the motion is smooth in the step length: a few rescalings converge
            step = pivot_step(cfg.rcm, setpoint_m, target_m - setpoint_m, max_step_m, self._roll_rad)
            turn_rad = math.acos(min(1.0, float(np.dot(shaft, _unit(step.flange_pos_m - step.tip_m)))))
            flange_m = float(np.linalg.norm(step.flange_pos_m - flange_pos_m))
            scale = min(1.0, cfg.max_flange_speed_m_s * period_s / max(flange_m, 1e-15),
                        cfg.max_shaft_rate_rad_s * period_s / max(turn_rad, 1e-15))
            if scale >= 1.0:
                return step.tip_m
            max_step_m = max(float(np.linalg.norm(step.tip_m - setpoint_m)) * scale * 0.99, 1e-9)
        return setpoint_m.copy()  # not within the bounds even shortened: stay this tick

    def _instrument_tick(self) -> None:
        self.instrument.command(self._instrument_command)
        self.instrument.read()  # a servo that missed the sync write, or faulted, shows up here

    # -- helpers -----------------------------------------------------------------------------

    def _take_feedback(self, feedback: ArmFeedback) -> None:
        """Tip state from the arm's tool pose: the sensor frame is the tool frame turned back by
        the mounting rotation; the tip sits ``tool_length_m`` down the shaft from it."""
        cfg = self.config
        self._feedback = feedback
        self._sensor_quat = quat_multiply(np.asarray(feedback.pose.quat_wxyz), quat_conjugate(self._tool_offset))
        self._sensor_quat /= np.linalg.norm(self._sensor_quat)
        self._tip_m = tip_from_tool_pose(cfg.rcm, feedback.pose.pos_m, self._sensor_quat)
        shaft_out = matrix_from_quat(self._sensor_quat)[:, 2]
        # tip = flange − L·z, so its velocity is the flange's minus L·(ω × z)
        self._tip_vel_m_s = (np.asarray(feedback.lin_vel_m_s)
                             - cfg.rcm.tool_length_m * np.cross(feedback.ang_vel_rad_s, shaft_out))

    def _measured_roll_rad(self) -> float:
        """The roll about the shaft at which ``flange_rotation`` reproduces the measured frame."""
        reference = flange_rotation(self.config.rcm, self._tip_m, 0.0)
        relative = reference.T @ matrix_from_quat(self._sensor_quat)
        return math.atan2(relative[1, 0], relative[0, 0])

    def _guard(self, what: str, action: Callable[[], Any]) -> Any:
        try:
            return action()
        except DEVICE_ERRORS as exc:
            self._fail(what, exc)

    def _fail(self, what: str, exc: BaseException) -> None:
        try:
            self.arm.hold()
        except Exception:  # noqa: BLE001 - the original failure is the one to report
            _log.exception("hardware rig: could not hold the arm after a %s failure", what)
        self.failure = RigError(f"{what} failed: {exc}; the arm is holding, close the rig")
        raise self.failure from exc


def _next_tick(scheduled_s: float, now_s: float, period_s: float) -> float:
    """The tick after ``scheduled_s``; after a stall, one period from now (no burst of ticks)."""
    following = scheduled_s + period_s
    return following if following > now_s else now_s + period_s


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
