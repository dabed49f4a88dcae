"""Tip-force data sets: the thesis' experiments on the simulated world, and real recordings.

Each sample is the robot-side sensor reading (3 forces, sensor frame), the end-effector
quaternion (w, x, y, z) — the thesis' appendix Predictors = [F_robot(3), q(4)] — and the tip
force (Responses = [F_tip(3)], world frame). The tip velocity is kept beside them for the
physics baseline (it is not a network input, as in the thesis).

``simulate`` drives the simulated arm through smooth random waypoints over the workspace, with
the trocar, pressing into the tissue (``contact=True``) or staying above it (the no-contact
experiment, true tip force zero, §3.4). Real recordings load from a CSV with the header
``fx_robot_n,fy_robot_n,fz_robot_n,qw,qx,qy,qz,fx_tip_n,fy_tip_n,fz_tip_n`` and optionally
``vx_m_s,vy_m_s,vz_m_s``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from follower.world import SurgicalWorld, WorldConfig, smootherstep
from shared.geometry import continuous_quaternions

CSV_INPUTS = ("fx_robot_n", "fy_robot_n", "fz_robot_n", "qw", "qx", "qy", "qz")
CSV_OUTPUTS = ("fx_tip_n", "fy_tip_n", "fz_tip_n")
CSV_VELOCITY = ("vx_m_s", "vy_m_s", "vz_m_s")


@dataclass(frozen=True)
class TFEDataset:
    x: np.ndarray
    """(n, 7): sensor force [N] in the sensor frame, quaternion (w, x, y, z)."""
    y: np.ndarray
    """(n, 3): tip force [N], world frame."""
    tip_vel_m_s: np.ndarray
    """(n, 3), for the physics baseline; NaN where a recording has none."""

    def __len__(self) -> int:
        return len(self.x)


def simulate(samples: int = 25_000, seed: int = 0, contact: bool = True, world: WorldConfig | None = None,
             every: int = 16, segment_s: float = 0.4, path_seed: int | None = None) -> TFEDataset:
    """The thesis' experiment (2) on the simulated world: ``samples`` at 2 kHz / ``every``.

    ``seed`` picks the world (its true tissue, trocar, tool and sensor parameters: the rig);
    ``path_seed`` the arm's waypoints, so that a second experiment on the same rig (the
    no-contact one) uses the same seed and another path."""
    world_cfg = world or WorldConfig()
    sim = SurgicalWorld(world_cfg, seed=seed)
    rng = np.random.default_rng(seed + 1000 if path_seed is None else path_seed)
    home = np.array(world_cfg.home_tip_m)
    low_z = -0.010 if contact else 0.003
    steps_per_segment = int(segment_s * world_cfg.rate_hz)
    x, y, v = [], [], []
    start = home.copy()
    k = 0
    while len(x) < samples:
        target = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(low_z, 0.03)])
        if contact and rng.random() < 0.5:
            target[2] = rng.uniform(-0.010, -0.001)  # half the segments press in, up to ~6 N
        for j in range(steps_per_segment):
            s = smootherstep((j + 1) / steps_per_segment)
            sim.command_tip(start + s * (target - start))
            sim.step()
            k += 1
            if k % every == 0:
                raw, robot = sim.read_sensor()
                x.append(np.concatenate([raw, robot.quat_wxyz]))
                y.append(sim.tip_force_n.copy())
                v.append(robot.tip_vel_m_s.copy())
                if len(x) >= samples:
                    break
        start = target
    x_arr = np.array(x)
    x_arr[:, 3:] = continuous_quaternions(x_arr[:, 3:])
    return TFEDataset(x_arr, np.array(y), np.array(v))


def save_csv(path: str | Path, data: TFEDataset) -> None:
    from shared.files import write_atomically

    def write(handle) -> None:
        w = csv.writer(handle)
        w.writerow(CSV_INPUTS + CSV_OUTPUTS + CSV_VELOCITY)
        for xi, yi, vi in zip(data.x, data.y, data.tip_vel_m_s):
            w.writerow([f"{val:.9g}" for val in (*xi, *yi, *vi)])

    write_atomically(path, write)


def load_csv(path: str | Path) -> TFEDataset:
    """A recording in the documented layout; ValueError naming the row or column otherwise."""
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
    columns = CSV_INPUTS + CSV_OUTPUTS + (CSV_VELOCITY if has_velocity else ())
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
    return TFEDataset(x, data[:, 7:10], vel)
