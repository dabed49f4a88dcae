"""The simulated surgical scene: tissue, trocar, tool, sensor and arm, deterministic for a seed.

The tissue is Hunt–Crossley along the surface normal (z) with an indentation-dependent shear
stiffness along x and y, so both the normal and the lateral forces are nonlinear in the motion,
which is what NIMA's higher orders are for. ``follower.tissues`` has it and four other laws
(stress-relaxing, hysteretic, layered, linear), any of which the recording (``synthesize``'s
``tissue``) and the scene (``WorldConfig.tissue``) can use instead. ``SurgicalWorld`` puts the
tissue under a tool that enters the body through a trocar (the remote centre of motion):
the seal's friction along and across the shaft, the weight of tool and adapter hanging on the
sensor at the shaft's orientation, a grasped peg, and an arm that tracks commands with a lag.
``synthesize`` is the open-loop recording of ``nima synth``.

Parameter sources (each world draws its true values within ``spread`` of these nominal ones, so
a compensation that uses the nominal values is realistically wrong):

* tissue: the law's own parameters, documented in ``follower.tissues``; by default
  Hunt–Crossley, k = 6000 N/m^1.5, n = 1.5, 2.1 N at 5 mm, damping 8 s/m;
* trocar: the seal's LuGre friction with a Stribeck curve, whose grip depends on the direction,
  the insertion depth and the shaft's tilt (``follower.trocar``, with its sources: 0.25–3 N
  measured on common trocars); 0.5 N sliding and 0.9 N breakaway along the shaft, 0.15 N and
  0.3 N across it. ``trocar_law = "coulomb-viscous"`` gives the memoryless law the scene had
  first (0.5 N Coulomb + 3 N·s/m along, 0.15 N + 1 N·s/m across);
* tool: 0.8 kg hang on the sensor (instrument, adapter and four Dynamixel XM430 servos of about
  82 g each);
* sensor: white noise 0.03 N per axis and a strain-gauge offset of up to ±2 N per axis, a
  Bota SensONE-class sensor at 2 kHz; the offset can drift (``offset_drift_n``, off by default);
* peg: an FLS peg-transfer object of 2 g.

The scripted manoeuvre follows the thesis' peg-transfer phases, with one phase added to
measure what the velocity gate costs:

``free``      motion without contact, above the surface;
``contact``   motion with contact: indentation and lateral drag with varying depth;
``hold``      contact without motion, hand still holding the handle (sustained contact);
``released``  contact without motion, handle let go (the thesis' third phase).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from follower.tissues import HuntCrossleyTissue, TissueLaw, tissue_from_table
from follower.trocar import TROCAR_LAWS, SealTrocar, TrocarFriction
from shared.small import norm

PHASES = ("free", "contact", "hold", "released")
GRAVITY_M_S2 = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class Recording:
    """One tool-tip recording: what ``nima identify`` reads, plus the truth behind it."""

    t_s: np.ndarray
    pos_m: np.ndarray
    force_n: np.ndarray
    """Measured force: true tip force plus sensor noise."""
    true_force_n: np.ndarray
    held: np.ndarray
    phase: np.ndarray
    """Index into ``PHASES`` per sample."""


def smootherstep(x: np.ndarray) -> np.ndarray:
    """C² ramp from 0 (x ≤ 0) to 1 (x ≥ 1): scripted motions start and stop without jerk."""
    if isinstance(x, float):  # a scalar (the simulated hand, every tick): the same numbers, without numpy's overhead
        x = 0.0 if x < 0.0 else 1.0 if x > 1.0 else x
    else:
        x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


def scripted_path(t_s: np.ndarray, rng: np.random.Generator, durations_s: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The intended tip path [m] for the four phases, and the phase index per sample."""
    d_free, d_contact, d_hold, _ = durations_s
    t1, t2, t3 = d_free, d_free + d_contact, d_free + d_contact + d_hold
    pos = np.zeros((len(t_s), 3))
    phase = np.zeros(len(t_s), dtype=int)
    f1, f2, f3 = rng.uniform(0.4, 0.7, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    # Free motion: a lateral sweep 8 mm above the surface, descending to it at the end.
    free = t_s < t1
    tf = t_s[free]
    pos[free, 0] = 0.01 * np.sin(2 * np.pi * f1 * tf + ph[0])
    pos[free, 1] = 0.008 * np.sin(2 * np.pi * f2 * tf + ph[1])
    pos[free, 2] = 0.008 - 0.0085 * smootherstep((tf - (t1 - 1.0)) / 1.0)
    # Contact: indentation 1..7 mm with two frequencies, lateral drag of a few mm.
    contact = (t_s >= t1) & (t_s < t2)
    tc = t_s[contact] - t1
    ramp = smootherstep(tc / 0.5)
    x0, y0 = pos[free][-1, 0] if free.any() else 0.0, pos[free][-1, 1] if free.any() else 0.0
    depth = 0.0005 + ramp * (0.0035 + 0.0025 * np.sin(2 * np.pi * 0.9 * tc + ph[2]) + 0.001 * np.sin(2 * np.pi * 2.3 * tc))
    pos[contact, 0] = x0 + ramp * 0.004 * np.sin(2 * np.pi * f3 * tc)
    pos[contact, 1] = y0 + ramp * 0.003 * np.sin(2 * np.pi * 0.7 * tc + 1.0)
    pos[contact, 2] = -depth
    phase[contact] = 1
    # Hold and release: the pose where the contact phase ended, eased to rest over 0.3 s.
    last = t_s >= t2
    if contact.any() and last.any():
        end = pos[contact][-1]
        pos[last] = end
    phase[(t_s >= t2) & (t_s < t3)] = 2
    phase[t_s >= t3] = 3
    return pos, phase


def synthesize(seed: int = 0, rate_hz: float = 2000.0, noise_n: float = 0.03,
               durations_s: tuple[float, float, float, float] = (2.0, 6.0, 2.0, 2.0),
               tissue: TissueLaw | None = None) -> Recording:
    """A recording of the scripted manoeuvre on the tissue, sampled at the sensor's rate.

    ``noise_n`` is the standard deviation of white sensor noise per axis (a Bota SensONE-class
    sensor's noise is a few hundredths of a newton). ``tissue`` is any law of
    ``follower.tissues`` (Hunt–Crossley by default); it is reset first and then stepped once per
    sample, so a stateful law's history is this recording's alone.
    """
    tissue = HuntCrossleyTissue() if tissue is None else tissue
    tissue.reset()
    dt_s = 1.0 / rate_hz
    rng = np.random.default_rng(seed)
    n = int(round(sum(durations_s) * rate_hz))
    t = np.arange(n) / rate_hz
    pos, phase = scripted_path(t, rng, durations_s)
    # Position commands reach the tip through a smooth path; the hold phase must be exactly still.
    vel = np.gradient(pos, t, axis=0)
    vel[phase >= 2] = 0.0
    true = np.zeros((n, 3))
    anchor = pos[0, :2].copy()
    inside = False
    for i in range(n):
        below = pos[i, 2] < tissue.surface_z_m
        if below and not inside:
            anchor = pos[i, :2].copy()
        inside = below
        true[i] = tissue.step(pos[i], vel[i], anchor, dt_s)
    measured = true + rng.normal(0.0, noise_n, size=true.shape)
    held = (phase != 3).astype(int)
    return Recording(t, pos, measured, true, held, phase)


# --------------------------------------------------------------------------- the closed-loop scene


@dataclass(frozen=True)
class WorldConfig:
    rcm_m: tuple[float, float, float] = (0.0, 0.0, 0.12)
    """The trocar, 12 cm above the tissue surface (z = 0)."""
    home_tip_m: tuple[float, float, float] = (0.0, 0.0, 0.010)
    """Where the tip is when the leader's handle is at the centre of its workspace."""
    tissue: TissueLaw = HuntCrossleyTissue()
    """Any law of ``follower.tissues``; each world steps its own perturbed copy. A configuration
    table (``[follower.world.tissue]``) names the law with ``law`` and sets its parameters."""
    trocar_law: str = "seal"
    """``seal`` (LuGre, Stribeck, direction, depth and tilt: ``seal``) or ``coulomb-viscous``
    (the memoryless law ``trocar`` writes down); see ``follower.trocar``."""
    seal: SealTrocar = SealTrocar()
    """The seal law's nominal parameters; never stepped itself: each world steps its own drawn
    copy (``SealTrocar.perturbed``)."""
    trocar: TrocarFriction = TrocarFriction()
    """The Coulomb + viscous law: the world's friction under ``trocar_law = "coulomb-viscous"``,
    and under either law the nominal model that ``NominalCompensation`` subtracts."""
    tool_mass_kg: float = 0.8
    peg_mass_kg: float = 0.002
    noise_n: float = 0.03
    noise_draw: int = 0
    """Which draw of the sensor's noise: 0 is the rig's own stream (the same seed, the same noise
    as always); any other draws it from a stream of its own, so that one rig (its tissue, trocar,
    tool and offset) can be run again under other noise. A result of one draw carries that
    draw's luck: end to end, NIMA+memory's contact error with the temporal TFE on the rig of
    seed 1 spans 0.046–0.053 N over draws 0–7."""
    bias_max_n: float = 2.0
    offset_drift_n: float = 0.0
    """The sensor's offset drifts by up to ± this [N] per axis, as a strain gauge warming up:
    b(t) = b₀ + Δ (1 − exp(−t/τ)), Δ drawn per axis. Off by default."""
    offset_drift_time_s: float = 60.0
    """τ of the drift."""
    spread: float = 0.1
    """True tissue, trocar and tool parameters lie within ± this fraction of the nominal ones."""
    rate_hz: float = 2000.0

    def __post_init__(self) -> None:
        if self.trocar_law not in TROCAR_LAWS:
            raise ValueError(f"trocar_law must be one of {', '.join(TROCAR_LAWS)}, got {self.trocar_law!r}")
        if not isinstance(self.noise_draw, int) or isinstance(self.noise_draw, bool) or self.noise_draw < 0:
            raise ValueError(f"noise_draw must be a non-negative integer, got {self.noise_draw!r}")
        if not (self.offset_drift_time_s > 0.0):
            raise ValueError(f"offset_drift_time_s must be > 0, got {self.offset_drift_time_s!r}")
        if isinstance(self.tissue, Mapping):
            try:
                object.__setattr__(self, "tissue", tissue_from_table(self.tissue))
            except ValueError as exc:
                raise ValueError(f"tissue: {exc}") from None


def without_trocar(config: WorldConfig) -> WorldConfig:
    """The same scene with the instrument out of the port: no trocar friction (the thesis'
    frame experiment removes the mannequin's top for this; gravity is calibrated so too, since a
    seal at rest still holds the shaft with up to its breakaway force)."""
    return replace(config, trocar_law="coulomb-viscous", trocar=TrocarFriction(0.0, 0.0, 0.0, 0.0))


def _perturbed(value, rng: np.random.Generator, spread: float):
    return value * (1.0 + rng.uniform(-spread, spread))


class SurgicalWorld:
    """Tool, trocar, tissue, peg, sensor and arm. ``step`` advances physics by one sensor period.

    Forces on the tool, in the world frame: the tissue's reaction at the tip (plus a grasped
    peg's weight), the trocar's friction, and gravity on the tool. The sensor between arm and
    tool reads their sum (what the arm holds up), in its own frame, plus offset and noise.

    It is the simulated ``follower.rig.Rig``: unpaced (``step`` returns at once; the service
    keeps it in step with the wall clock), and it knows the true tip force.
    """

    paced = False

    def __init__(self, config: WorldConfig | None = None, seed: int = 0) -> None:
        from follower.robot.sim import SimRobot, SimRobotConfig
        from follower.sensors.sim import SimForceSensor

        self.config = config or WorldConfig()
        cfg = self.config
        rng = np.random.default_rng(seed)
        self.tissue = cfg.tissue.perturbed(rng, cfg.spread)
        coulomb_viscous = cfg.trocar.perturbed(rng, cfg.spread)
        self.tool_mass_kg = _perturbed(cfg.tool_mass_kg, rng, cfg.spread)
        self.rcm_m = np.array(cfg.rcm_m, dtype=float)
        self.home_tip_m = np.array(cfg.home_tip_m, dtype=float)
        self.robot = SimRobot(SimRobotConfig(), self.home_tip_m)
        bias_n = rng.uniform(-cfg.bias_max_n, cfg.bias_max_n, 3)
        noise_rng = rng if cfg.noise_draw == 0 else np.random.default_rng([seed, 17, cfg.noise_draw])
        self.sensor = SimForceSensor(cfg.noise_n, bias_n, noise_rng)
        # The seal and the drift draw from a stream of their own, so that the same seed gives the
        # same tissue, tool, offset and noise under either trocar law.
        extra = np.random.default_rng([seed, 15])
        seal = cfg.seal.perturbed(extra, cfg.spread)
        self.trocar = seal if cfg.trocar_law == "seal" else coulomb_viscous
        self._offset0_n = self.sensor.bias_n.copy()
        self._offset_drift_n = extra.uniform(-cfg.offset_drift_n, cfg.offset_drift_n, 3) if cfg.offset_drift_n > 0 else None
        self.dt_s = 1.0 / cfg.rate_hz
        self.t_s = 0.0
        self._steps = 0
        self.grasped = False
        self._anchor_xy = self.home_tip_m[:2].copy()
        self._inside = False
        self.tip_force_n = np.zeros(3)
        """True force on the tip: tissue reaction plus the grasped peg's weight."""
        self.trocar_force_n = np.zeros(3)

    def shaft_axis(self) -> np.ndarray:
        """Unit vector along the shaft from the tip out through the trocar."""
        d = self.rcm_m - self.robot.tip_pos_m
        return d / norm(d)

    def sensor_rotation(self) -> np.ndarray:
        from shared.geometry import frame_with_z_axis

        return frame_with_z_axis(self.shaft_axis())

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    @property
    def true_tip_force_n(self) -> np.ndarray:
        return self.tip_force_n.copy()

    def command_tip(self, target_m: np.ndarray | None) -> None:
        self.robot.command(target_m)

    def set_grip(self, grip: float) -> None:
        """The jaws hold the peg while the leader's gripper is more than half closed."""
        self.grasped = grip > 0.5

    def close(self) -> None:
        """Nothing to release: the scene is in memory."""

    def step(self) -> None:
        self.robot.step(self.dt_s)
        self._steps += 1
        self.t_s = self._steps * self.dt_s  # not a running sum: no drift against scenario times
        pos, vel = self.robot.tip_pos_m, self.robot.tip_vel_m_s
        below = pos[2] < self.tissue.surface_z_m
        if below and not self._inside:
            self._anchor_xy = pos[:2].copy()
        self._inside = below
        tip = self.tissue.step(pos, vel, self._anchor_xy, self.dt_s)
        if self.grasped:
            tip = tip + self.config.peg_mass_kg * GRAVITY_M_S2
        self.tip_force_n = tip
        out = self.rcm_m - pos
        depth = norm(out)
        axis = out / depth
        tilt = math.acos(min(1.0, max(-1.0, float(axis[2]))))  # the trocar's axis is the world's z
        self.trocar_force_n = self.trocar.step(axis, vel, depth, tilt, self.dt_s)
        if self._offset_drift_n is not None:
            self.sensor.bias_n = self._offset0_n + self._offset_drift_n * (1.0 - math.exp(-self.t_s / self.config.offset_drift_time_s))

    def load_on_sensor_n(self) -> np.ndarray:
        """What the arm holds up, world frame: tip and trocar forces plus the tool's weight."""
        return self.tip_force_n + self.trocar_force_n + self.tool_mass_kg * GRAVITY_M_S2

    def read_sensor(self):
        """One sensor sample: (force in the sensor frame [N], the arm's state)."""
        from follower.robot.sim import RobotState
        from shared.geometry import quat_from_matrix

        rot = self.sensor_rotation()
        raw = self.sensor.read(self.load_on_sensor_n(), rot)
        state = RobotState(self.t_s, self.robot.tip_pos_m.copy(), self.robot.tip_vel_m_s.copy(), quat_from_matrix(rot))
        return raw, state
