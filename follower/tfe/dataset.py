"""Tip-force data sets: the thesis' experiments on the simulated world, and real recordings.

Each sample is the robot-side sensor reading (3 forces, sensor frame), the end-effector
quaternion (w, x, y, z) — the thesis' appendix Predictors = [F_robot(3), q(4)] — and the tip
force (Responses = [F_tip(3)], world frame). The tip velocity is kept beside them for the
physics baseline (it is not an input of the thesis' network), and for the temporal TFE every
sensor sample in order (``TFEStream``).

``simulate`` drives the simulated arm through smooth random waypoints over the workspace, with
the trocar, pressing into the tissue (``contact=True``) or staying above it (the no-contact
experiment, true tip force zero, §3.4). Real recordings load from a CSV with the header
``fx_robot_n,fy_robot_n,fz_robot_n,qw,qx,qy,qz,fx_tip_n,fy_tip_n,fz_tip_n`` and optionally
``vx_m_s,vy_m_s,vz_m_s`` (the tip velocity) and ``px_m,py_m,pz_m`` (the tip position). A
recording with both, one row per sensor sample, also trains the temporal TFE, whose inputs
are made from the samples before each one (``follower.tfe.features``).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from follower.world import GRAVITY_M_S2, SurgicalWorld, WorldConfig, smootherstep
from shared.geometry import continuous_quaternions

CSV_INPUTS = ("fx_robot_n", "fy_robot_n", "fz_robot_n", "qw", "qx", "qy", "qz")
CSV_OUTPUTS = ("fx_tip_n", "fy_tip_n", "fz_tip_n")
CSV_VELOCITY = ("vx_m_s", "vy_m_s", "vz_m_s")
CSV_POSITION = ("px_m", "py_m", "pz_m")
FINE_SPAN_M = 0.003
"""Fine manipulation's reach per segment along each axis (``simulate``)."""


@dataclass(frozen=True)
class TFEStream:
    """A recording at the sensor's rate, every sample in order: what the temporal TFE's
    history is made from (``follower.tfe.features``)."""

    rate_hz: float
    raw_n: np.ndarray
    """(N, 3) sensor force [N], sensor frame."""
    quat_wxyz: np.ndarray
    """(N, 4) sign-continuous."""
    tip_vel_m_s: np.ndarray
    tip_pos_m: np.ndarray


@dataclass(frozen=True)
class TFEDataset:
    x: np.ndarray
    """(n, 7): sensor force [N] in the sensor frame, quaternion (w, x, y, z)."""
    y: np.ndarray
    """(n, 3): tip force [N], world frame."""
    tip_vel_m_s: np.ndarray
    """(n, 3), for the physics baseline; NaN where a recording has none."""
    stream: TFEStream | None = None
    """Every sensor sample the data set's samples were taken from (None: no history known)."""
    stream_rows: np.ndarray | None = None
    """(n,) the row of ``stream`` each sample is, ascending."""
    tared_offset_n: np.ndarray | None = None
    """The offset a nominal tare found before the path (``simulate(tare_s=…)``), already
    subtracted from every sensor reading of ``x`` and ``stream``; None: the readings are raw."""

    def __len__(self) -> int:
        return len(self.x)

    def temporal_inputs(self, spec) -> tuple[np.ndarray, np.ndarray]:
        """(n, spec.width) the temporal TFE's inputs (``follower.tfe.features``) for each sample,
        made from the stream in order, and (n, 3, 3) each sample's rotation (world ← sensor);
        ValueError for a data set without a stream."""
        from follower.tfe.features import features_of_stream

        if self.stream is None or self.stream_rows is None:
            raise ValueError("the temporal TFE needs the recording at the sensor's rate with the tip position and "
                             "velocity (px_m,py_m,pz_m and vx_m_s,vy_m_s,vz_m_s columns)")
        if abs(self.stream.rate_hz - spec.rate_hz) > 1e-9 * spec.rate_hz:
            raise ValueError(f"the recording is at {self.stream.rate_hz:g} Hz, the history is specified at {spec.rate_hz:g} Hz")
        st = self.stream
        return features_of_stream(spec, st.raw_n, st.quat_wxyz, st.tip_vel_m_s, st.tip_pos_m, rows=self.stream_rows)


def gravity_directions(quat_wxyz: np.ndarray) -> np.ndarray:
    """(n, 3) gravity's direction in the sensor frame, Rᵀ (0, 0, −1), for (n, 4) quaternions."""
    q = quat_wxyz / np.linalg.norm(quat_wxyz, axis=1, keepdims=True)
    w, x, y, z = q.T
    return -np.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], axis=1)


def simulate(samples: int = 25_000, seed: int = 0, contact: bool = True, world: WorldConfig | None = None,
             every: int = 16, segment_s: float = 0.4, path_seed: int | None = None, fine_share: float = 0.0,
             fine_span_m: float = FINE_SPAN_M, tare_s: float = 0.0) -> TFEDataset:
    """The thesis' experiment (2) on the simulated world: ``samples`` at 2 kHz / ``every``.

    ``seed`` picks the world (its true tissue, trocar, tool and sensor parameters: the rig);
    ``path_seed`` the arm's waypoints, so that a second experiment on the same rig (the
    no-contact one) uses the same seed and another path. Every sensor sample is kept in the
    data set's ``stream``, the samples are every ``every``-th of them.

    Each segment of ``segment_s`` goes to a random waypoint of the workspace (±40 mm across,
    half of them pressing into the tissue with ``contact``), or, with probability
    ``fine_share``, is fine manipulation: a move of up to ``fine_span_m`` along each axis from
    where the tip is. The workspace's segments average about 125 mm/s and pass through the
    seal's Stribeck range (a few mm/s) only as they start and stop, too briefly for its
    bristles to settle; handling tissue moves the tip by millimetres at a few mm/s, turning
    often, where the seal grips with its breakaway force.

    ``tare_s`` > 0: first the tool rests at home for that long and the sensor is tared as the
    follower tares it (``follower.tip_force.NominalTare``: the nominal tool weight, not the
    rig's); every reading after is kept with that offset subtracted (``tared_offset_n``), and
    with the weight's error away from the tare pose (the rig's tool mass is not the nominal
    one), which the follower learns while the tool is free. That is what a network must learn
    from to serve rigs it was not trained on: their offsets (up to ±2 N) and weights are then
    known to it only through the tare and the weight tracking, as they are to the follower."""
    world_cfg = world or WorldConfig()
    sim = SurgicalWorld(world_cfg, seed=seed)
    offset = None
    if tare_s > 0.0:
        from follower.tip_force import NominalTare

        tare = NominalTare(world_cfg.tool_mass_kg)
        home_tip = np.array(world_cfg.home_tip_m)
        tare_quats = []
        for _ in range(max(1, int(round(tare_s * world_cfg.rate_hz)))):
            sim.command_tip(home_tip)
            sim.step()
            raw, robot = sim.read_sensor()
            tare.add_tare_sample(raw, robot.quat_wxyz)
            tare_quats.append(robot.quat_wxyz)
        tare.finish_tare()
        offset = tare.offset_n
        tare_gravity_s = gravity_directions(np.array(tare_quats)).mean(axis=0)
        tare_gravity_s /= np.linalg.norm(tare_gravity_s)
    rng = np.random.default_rng(seed + 1000 if path_seed is None else path_seed)
    home = np.array(world_cfg.home_tip_m)
    low_z = -0.010 if contact else 0.003
    steps_per_segment = int(segment_s * world_cfg.rate_hz)
    total = samples * every
    raw_s, quat_s, vel_s, pos_s = (np.zeros((total, k)) for k in (3, 4, 3, 3))
    y = np.zeros((samples, 3))
    start = home.copy()
    k = 0
    while k < total:
        if fine_share > 0.0 and rng.random() < fine_share:  # no draw without: the paths of before
            target = start + rng.uniform(-fine_span_m, fine_span_m, 3)
            target[:2] = np.clip(target[:2], -0.04, 0.04)
            target[2] = np.clip(target[2], low_z, 0.03)
        else:
            target = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(low_z, 0.03)])
            if contact and rng.random() < 0.5:
                target[2] = rng.uniform(-0.010, -0.001)  # half the segments press in, up to ~6 N
        for j in range(steps_per_segment):
            s = smootherstep((j + 1) / steps_per_segment)
            sim.command_tip(start + s * (target - start))
            sim.step()
            raw, robot = sim.read_sensor()
            raw_s[k], quat_s[k], vel_s[k], pos_s[k] = raw, robot.quat_wxyz, robot.tip_vel_m_s, robot.tip_pos_m
            k += 1
            if k % every == 0:
                y[k // every - 1] = sim.tip_force_n
            if k >= total:
                break
        start = target
    quat_s = continuous_quaternions(quat_s)
    if offset is not None:
        raw_s -= offset
        # What the follower's weight tracking (``follower.zeroing.WeightTracking``) removes once
        # it has learnt the tool's weight: the weight's error away from the tare pose. Trained
        # without it, a network would learn an average over the rigs' tool masses.
        dm_n = (sim.tool_mass_kg - world_cfg.tool_mass_kg) * float(-GRAVITY_M_S2[2])
        gravity_s = gravity_directions(quat_s)
        raw_s -= dm_n * (gravity_s - tare_gravity_s)
    rows = np.arange(every - 1, total, every)
    x = np.hstack([raw_s[rows], quat_s[rows]])
    stream = TFEStream(float(world_cfg.rate_hz), raw_s, quat_s, vel_s, pos_s)
    return TFEDataset(x, y, vel_s[rows].copy(), stream, rows, offset)


def save_csv(path: str | Path, data: TFEDataset) -> None:
    """The samples in the documented layout, with the tip position when the data set has a
    stream (its rows are then the samples', not every sensor sample)."""
    from shared.files import write_atomically

    pos = data.stream.tip_pos_m[data.stream_rows] if data.stream is not None and data.stream_rows is not None else None

    def write(handle) -> None:
        w = csv.writer(handle)
        w.writerow(CSV_INPUTS + CSV_OUTPUTS + CSV_VELOCITY + (CSV_POSITION if pos is not None else ()))
        for i, (xi, yi, vi) in enumerate(zip(data.x, data.y, data.tip_vel_m_s)):
            extra = tuple(pos[i]) if pos is not None else ()
            w.writerow([f"{val:.9g}" for val in (*xi, *yi, *vi, *extra)])

    write_atomically(path, write)


def load_csv(path: str | Path, rate_hz: float = 2000.0) -> TFEDataset:
    """A recording in the documented layout; ValueError naming the row or column otherwise.

    With the velocity and position columns the rows are taken as consecutive sensor samples at
    ``rate_hz``: they are then also the data set's stream, which the temporal TFE needs."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            rows = list(csv.reader(handle))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not rows:
        raise ValueError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in CSV_INPUTS + CSV_OUTPUTS if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)}")
    has_velocity = all(c in header for c in CSV_VELOCITY)
    has_position = has_velocity and all(c in header for c in CSV_POSITION)
    columns = CSV_INPUTS + CSV_OUTPUTS + (CSV_VELOCITY if has_velocity else ()) + (CSV_POSITION if has_position else ())
    idx = [header.index(c) for c in columns]
    values = []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            vals = [float(row[i]) for i in idx]
        except (ValueError, IndexError):
            raise ValueError(f"{path}: row {line}: not a number in one of {', '.join(columns)}") from None
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"{path}: row {line}: not finite")
        values.append(vals)
    if not values:
        raise ValueError(f"{path}: no data rows")
    data = np.array(values)
    vel = data[:, 10:13] if has_velocity else np.full((len(data), 3), np.nan)
    x = data[:, :7].copy()
    x[:, 3:] = continuous_quaternions(x[:, 3:])
    if not has_position:
        return TFEDataset(x, data[:, 7:10], vel)
    stream = TFEStream(float(rate_hz), x[:, :3], x[:, 3:], vel, data[:, 13:16])
    return TFEDataset(x, data[:, 7:10], vel, stream, np.arange(len(x)))
