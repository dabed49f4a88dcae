"""Kinova Gen3 arm on Kinova's Kortex Python API (``kortex_api``), tool-tip velocity control.

Two links, as in Kinova's own examples (``api_python/examples/utilities.py``): a TCP router on
port 10000 for configuration and high-level commands, and a UDP router on port 10001 for
``BaseCyclic`` feedback, each with its own session. The arm runs in single-level servoing and
is driven by ``TwistCommand`` in the base frame: every tick, ``command_pose`` turns the error
between the last feedback and the target into a twist with ``twist_toward`` (P gain, speed
limits, workspace box). The high-level command path refreshes about every 25 ms (Kinova's
torque-control example), hence the default control rate of 40 Hz.

Kortex reports orientation as Euler angles in degrees, x-y-z Tait-Bryan *extrinsic* (rotation
about fixed X, then fixed Y, then fixed Z: R = Rz(θz)·Ry(θy)·Rx(θx); ``Base.Pose`` in the
Kortex API reference), and angular velocities in deg/s; this module converts both ways.

``kortex_api`` is not on PyPI: Kinova ships the wheel, so it is imported only on connect.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from follower.robot.base import (
    ArmBase,
    ArmError,
    ArmFeedback,
    ArmPose,
    StaleFeedbackError,
    WorkspaceBox,
    limit_twist,
    twist_toward,
)
from shared.geometry import matrix_from_quat, quat_from_matrix, rot_x, rot_y, rot_z

KORTEX_INSTALL_HINT = (
    "The Kinova Gen3 backend needs Kinova's Kortex Python API (module kortex_api), which is not "
    "on PyPI. Download the wheel kortex_api-2.x-py3-none-any.whl (e.g. "
    "kortex_api-2.6.0.post3-py3-none-any.whl) from Kinova's artifactory, linked from "
    "https://github.com/Kinovarobotics/kortex (api_python/examples/readme.md), and install it "
    "into this environment with: python -m pip install ./kortex_api-2.6.0.post3-py3-none-any.whl"
)


@dataclass(frozen=True)
class KinovaGen3Config:
    ip: str = "192.168.1.10"
    """The arm's factory-default address."""
    tcp_port: int = 10000
    """Configuration and high-level commands (TwistCommand, Stop)."""
    udp_port: int = 10001
    """Cyclic feedback (BaseCyclic), refreshed at up to 1 kHz."""
    username: str = "admin"
    password: str = "admin"
    session_inactivity_timeout_ms: int = 10000
    """The session closes itself after this long without traffic."""
    connection_inactivity_timeout_ms: int = 1000
    """The arm stops motion started on this connection after this long without traffic (the
    host died, the cable came out): a twist otherwise persists until replaced. Kinova's
    examples use 2000 ms. It does not replace the service's own watchdog (``hold`` when the
    leader goes quiet): the SDK's session manager may keep the connection alive by itself
    while the loop stalls."""
    control_rate_hz: float = 40.0
    """Rate the caller's loop runs ``read`` → ``command_pose``."""
    lin_gain_1_s: float = 4.0
    """Position P gain: error time constant 0.25 s, well above the 25 ms command period."""
    ang_gain_1_s: float = 4.0
    """Orientation P gain."""
    max_speed_m_s: float = 0.1
    """Tool speed limit; well below the Gen3's own 0.5 m/s for work near a patient."""
    max_angular_speed_rad_s: float = 0.5
    """Tool angular speed limit (about 29 °/s)."""
    workspace: WorkspaceBox = field(
        default_factory=lambda: WorkspaceBox(min_m=(0.25, -0.30, 0.05), max_m=(0.65, 0.30, 0.55))
    )
    """Box in the base frame the tool must stay in: a region in front of the base within the
    Gen3's 902 mm reach. Set it to the surgical field before use."""
    max_feedback_age_s: float = 0.1
    """``command_pose`` refuses to steer from older feedback (four ticks at 40 Hz)."""
    cyclic_timeout_ms: int = 20
    """Router timeout of one RefreshFeedback over UDP."""

    def __post_init__(self) -> None:
        for name in ("control_rate_hz", "lin_gain_1_s", "ang_gain_1_s", "max_speed_m_s",
                     "max_angular_speed_rad_s", "max_feedback_age_s"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        for name in ("tcp_port", "udp_port", "session_inactivity_timeout_ms",
                     "connection_inactivity_timeout_ms", "cyclic_timeout_ms"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


# --------------------------------------------------------------------------- angle conventions


def quat_from_kortex_euler_deg(theta_x_deg: float, theta_y_deg: float, theta_z_deg: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w ≥ 0, of Kortex's (θx, θy, θz) [deg]: extrinsic x-y-z,
    R = Rz(θz)·Ry(θy)·Rx(θx)."""
    rot = rot_z(math.radians(theta_z_deg)) @ rot_y(math.radians(theta_y_deg)) @ rot_x(math.radians(theta_x_deg))
    return quat_from_matrix(rot)


def kortex_euler_deg_from_quat(quat_wxyz: np.ndarray) -> tuple[float, float, float]:
    """Kortex's (θx, θy, θz) [deg] of a quaternion, θy in [−90, 90] (the inverse of
    ``quat_from_kortex_euler_deg`` away from the gimbal lock at θy = ±90°)."""
    r = matrix_from_quat(quat_wxyz)
    theta_y = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    if abs(r[2, 0]) < 1.0 - 1e-12:
        theta_x = math.atan2(r[2, 1], r[2, 2])
        theta_z = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: only θz ∓ θx is defined, put it all in θz
        theta_x = 0.0
        theta_z = math.atan2(-r[0, 1], r[1, 1])
    return math.degrees(theta_x), math.degrees(theta_y), math.degrees(theta_z)


def feedback_from_kortex(base_feedback: Any, actuators: Any, t_s: float) -> ArmFeedback:
    """``ArmFeedback`` from a ``BaseCyclic_pb2.Feedback``'s ``base`` and ``actuators`` (SI units).

    Positions are metres already; Euler angles, angular velocity and joint positions are
    degrees and become radians."""
    b = base_feedback
    pose = ArmPose(
        pos_m=np.array([b.tool_pose_x, b.tool_pose_y, b.tool_pose_z], dtype=float),
        quat_wxyz=quat_from_kortex_euler_deg(b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z),
    )
    joints = np.radians([a.position for a in actuators]) if len(actuators) else None
    return ArmFeedback(
        t_s=t_s,
        pose=pose,
        lin_vel_m_s=np.array([b.tool_twist_linear_x, b.tool_twist_linear_y, b.tool_twist_linear_z], dtype=float),
        ang_vel_rad_s=np.radians([b.tool_twist_angular_x, b.tool_twist_angular_y, b.tool_twist_angular_z]),
        joint_pos_rad=joints,
    )


# --------------------------------------------------------------------------- SDK access


def _import_kortex() -> SimpleNamespace:
    """The Kortex classes this backend uses, imported on first use (the wheel is optional)."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
        from kortex_api.UDPTransport import UDPTransport
    except ImportError as exc:
        raise ImportError(f"{KORTEX_INSTALL_HINT} (import failed: {exc})") from exc
    return SimpleNamespace(
        BaseClient=BaseClient, BaseCyclicClient=BaseCyclicClient, Base_pb2=Base_pb2,
        Session_pb2=Session_pb2, RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions, SessionManager=SessionManager,
        TCPTransport=TCPTransport, UDPTransport=UDPTransport,
    )


@dataclass
class _Link:
    """One transport, its router and (once created) its session."""

    name: str
    transport: Any
    router: Any
    session: Any = None


class KinovaGen3Arm(ArmBase):
    """``Arm`` for a Kinova Gen3 over Kortex: ``read`` refreshes cyclic feedback over UDP,
    ``command_pose`` / ``command_twist`` send a base-frame ``TwistCommand`` over TCP, ``hold``
    and ``close`` send ``Base.Stop``. The caller runs ``read`` → ``command_pose`` at
    ``control_rate_hz``; nothing here runs a thread of its own."""

    def __init__(self, config: KinovaGen3Config | None = None) -> None:
        self.config = config or KinovaGen3Config()
        self._k: SimpleNamespace | None = None
        self._links: list[_Link] = []
        self._base: Any = None
        self._base_cyclic: Any = None
        self._feedback: ArmFeedback | None = None
        self._last_router_error: BaseException | None = None
        self._lock = threading.Lock()  # the router error callback runs on the SDK's thread

    # ------------------------------------------------------------------ lifecycle

    @property
    def is_connected(self) -> bool:
        return self._base is not None

    def connect(self) -> None:
        """Open both links with sessions, set single-level servoing and take a first reading.

        On any failure everything opened so far is torn down again before the error surfaces."""
        if self.is_connected:
            return
        k = self._k = _import_kortex()
        cfg = self.config
        try:
            tcp = self._open_link("tcp", k.TCPTransport(), cfg.tcp_port)
            udp = self._open_link("udp", k.UDPTransport(), cfg.udp_port)
            self._base = k.BaseClient(tcp.router)
            self._base_cyclic = k.BaseCyclicClient(udp.router)
            servoing = k.Base_pb2.ServoingModeInformation()
            servoing.servoing_mode = k.Base_pb2.SINGLE_LEVEL_SERVOING  # twist commands need it
            self._base.SetServoingMode(servoing)
            self.read()
        except BaseException as exc:
            try:
                self._teardown(stop=self._base is not None)
            except ArmError:
                pass  # the connect error is the one to report
            if isinstance(exc, (ArmError, ImportError)) or not isinstance(exc, Exception):
                raise
            raise ArmError(f"Kinova Gen3 at {cfg.ip}: connect failed: {exc}") from exc

    def _open_link(self, name: str, transport: Any, port: int) -> _Link:
        cfg, k = self.config, self._k
        assert k is not None
        router = k.RouterClient(transport, self._on_router_error)
        link = _Link(name=name, transport=transport, router=router)
        transport.connect(cfg.ip, port)
        self._links.append(link)  # connected: from here on teardown must disconnect it
        info = k.Session_pb2.CreateSessionInfo()
        info.username = cfg.username
        info.password = cfg.password
        info.session_inactivity_timeout = cfg.session_inactivity_timeout_ms
        info.connection_inactivity_timeout = cfg.connection_inactivity_timeout_ms
        session = k.SessionManager(router)
        session.CreateSession(info)
        link.session = session
        return link

    def close(self) -> None:
        """Stop the arm, close each session and disconnect each transport, UDP first.

        Every step runs even if an earlier one fails; the first failure is raised at the end.
        Safe to call more than once."""
        self._teardown(stop=self._base is not None)

    def _teardown(self, stop: bool) -> None:
        errors: list[BaseException] = []
        if stop:
            try:
                self._base.Stop()
            except Exception as exc:  # noqa: BLE001 - the sessions must still be closed
                errors.append(exc)
        while self._links:
            link = self._links.pop()
            try:
                if link.session is not None:
                    assert self._k is not None
                    options = self._k.RouterClientSendOptions()
                    options.timeout_ms = 1000  # an arm that went away must not hang the shutdown
                    link.session.CloseSession(options)
            except Exception as exc:  # noqa: BLE001
                errors.append(exc)
            finally:
                try:
                    link.transport.disconnect()
                except Exception as exc:  # noqa: BLE001
                    errors.append(exc)
        self._base = None
        self._base_cyclic = None
        self._feedback = None
        if errors:
            raise ArmError(f"Kinova Gen3 at {self.config.ip}: shutdown incomplete: {errors[0]}") from errors[0]

    def _on_router_error(self, exc: BaseException) -> None:
        with self._lock:
            self._last_router_error = exc

    @property
    def last_router_error(self) -> BaseException | None:
        """The last error the SDK reported asynchronously (e.g. a dropped connection)."""
        with self._lock:
            return self._last_router_error

    # ------------------------------------------------------------------ read / write

    def read(self) -> ArmFeedback:
        self._require_connected("read")
        assert self._k is not None
        options = self._k.RouterClientSendOptions()
        options.timeout_ms = self.config.cyclic_timeout_ms  # a lost UDP packet must not stall the loop
        try:
            feedback = self._base_cyclic.RefreshFeedback(0, options)
        except Exception as exc:
            raise ArmError(f"Kinova Gen3: RefreshFeedback failed: {exc}") from exc
        self._feedback = feedback_from_kortex(feedback.base, feedback.actuators, time.monotonic())
        return self._feedback

    def command_pose(self, target: ArmPose) -> None:
        """Steer toward ``target`` from the last reading, within the speed limits and box."""
        current = self._fresh_pose("command_pose")
        cfg = self.config
        lin, ang = twist_toward(current, target, cfg.lin_gain_1_s, cfg.ang_gain_1_s,
                                cfg.max_speed_m_s, cfg.max_angular_speed_rad_s, cfg.workspace)
        self._send_twist(lin, ang)

    def command_twist(self, lin_vel_m_s: np.ndarray, ang_vel_rad_s: np.ndarray) -> None:
        """Send a base-frame twist, capped to the speed limits and kept out of the box walls
        over one control period."""
        current = self._fresh_pose("command_twist")
        cfg = self.config
        lin, ang = limit_twist(current.pos_m, lin_vel_m_s, ang_vel_rad_s, cfg.max_speed_m_s,
                               cfg.max_angular_speed_rad_s, 1.0 / cfg.control_rate_hz, cfg.workspace)
        self._send_twist(lin, ang)

    def hold(self) -> None:
        """Stop where the arm is (``Base.Stop``)."""
        self._require_connected("hold")
        try:
            self._base.Stop()
        except Exception as exc:
            raise ArmError(f"Kinova Gen3: Stop failed: {exc}") from exc

    def emergency_stop(self) -> None:
        """``Base.ApplyEmergencyStop``: the arm stays stopped until faults are cleared on it."""
        self._require_connected("emergency_stop")
        self._base.ApplyEmergencyStop()

    def _fresh_pose(self, action: str) -> ArmPose:
        self._require_connected(action)
        feedback = self._feedback
        if feedback is None or time.monotonic() - feedback.t_s > self.config.max_feedback_age_s:
            age = "none" if feedback is None else f"{time.monotonic() - feedback.t_s:.3f} s old"
            self.hold()
            raise StaleFeedbackError(f"Kinova Gen3: {action} refused, feedback is {age}; holding. Call read() each tick.")
        return feedback.pose

    def _send_twist(self, lin_vel_m_s: np.ndarray, ang_vel_rad_s: np.ndarray) -> None:
        assert self._k is not None
        base_pb2 = self._k.Base_pb2
        command = base_pb2.TwistCommand()
        command.reference_frame = base_pb2.CARTESIAN_REFERENCE_FRAME_BASE
        command.duration = 0  # documented as not implemented: the twist holds until replaced
        twist = command.twist
        twist.linear_x, twist.linear_y, twist.linear_z = (float(v) for v in lin_vel_m_s)
        ang_deg_s = np.degrees(ang_vel_rad_s)  # Kortex takes angular velocity in deg/s
        twist.angular_x, twist.angular_y, twist.angular_z = (float(w) for w in ang_deg_s)
        try:
            self._base.SendTwistCommand(command)
        except Exception as exc:
            raise ArmError(f"Kinova Gen3: SendTwistCommand failed: {exc}") from exc

    def _require_connected(self, action: str) -> None:
        if not self.is_connected:
            raise ArmError(f"Kinova Gen3: cannot {action} while not connected; call connect() first")


def probe(config: KinovaGen3Config | None = None) -> tuple[bool, str]:
    """(ok, reason): is ``kortex_api`` importable and does the arm accept TCP connections?

    Never raises; at most about a second (the TCP connect timeout). No session is opened."""
    cfg = config or KinovaGen3Config()
    try:
        _import_kortex()
    except ImportError:
        return False, "kortex_api is not installed (Kinova's wheel, see https://github.com/Kinovarobotics/kortex)"
    except Exception as exc:  # noqa: BLE001 - a broken install (e.g. a protobuf mismatch) is a reason too
        return False, f"kortex_api failed to import: {type(exc).__name__}: {exc}"
    try:
        with socket.create_connection((cfg.ip, cfg.tcp_port), timeout=1.0):
            pass
    except Exception as exc:  # noqa: BLE001 - OSError, or a malformed address in the config
        return False, f"kortex_api present; no TCP connection to {cfg.ip}:{cfg.tcp_port}: {exc}"
    return True, f"kortex_api present; {cfg.ip}:{cfg.tcp_port} accepts TCP connections"
