"""Zeroing on the fly: the sensor's offset re-estimated whenever the tool is known to be free.

A strain-gauge sensor's offset drifts as it warms (``WorldConfig.offset_drift_n`` simulates it),
and every extractor was fitted or tared with the offset of its own moment. ``OffsetZeroing``
wraps any extractor: it subtracts a correction from each raw reading before the extractor sees
it, and moves that correction toward what the extractor still reads while the tool is free.

*Free* means: the extracted tip force has stayed below ``free_force_n`` and the tip slower than
``slow_m_s`` for ``dwell_s`` without a break. Only then, sample by sample, the correction moves
toward the residual (the extracted force, back in the sensor frame: an offset error Δb shows as
R Δb) with the time constant ``time_constant_s``, by at most ``max_rate_n_s`` per second on each
axis, and never beyond ``max_correction_n`` from the tare.

What it can and cannot do:

* a contact above ``free_force_n`` never moves the correction: the dwell restarts at every sample
  above it, so a real contact force is never zeroed;
* a contact lighter than ``free_force_n`` held still is indistinguishable from a free tool with an
  offset; it is zeroed at most at ``max_rate_n_s`` (0.02 N/s: a tenth of a newton takes 5 s);
* a drift faster than ``max_rate_n_s``, or larger than ``free_force_n`` before the first free
  moment, is not followed: the bounds are what keeps the first two promises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from follower.world import GRAVITY_M_S2
from shared.geometry import matrix_from_quat


@dataclass(frozen=True)
class ZeroingConfig:
    enabled: bool = True
    free_force_n: float = 0.25
    """Below this extracted force (magnitude) the tool may be free."""
    slow_m_s: float = 0.01
    """Below this tip speed the tool may be free (friction and dynamics stay small)."""
    dwell_s: float = 0.3
    """Both must hold this long without a break before the correction moves."""
    time_constant_s: float = 2.0
    max_rate_n_s: float = 0.02
    """The largest change of the correction per second, per axis."""
    max_correction_n: float = 1.0
    """The largest correction, per axis, from the offset at the tare."""

    def __post_init__(self) -> None:
        _check_switch_and_positives(self, "zeroing", ("free_force_n", "slow_m_s", "dwell_s", "time_constant_s",
                                                      "max_rate_n_s", "max_correction_n"))


def _check_switch_and_positives(config, prefix: str, names: tuple[str, ...]) -> None:
    """``config.enabled`` a bool and each of ``names`` a positive finite number; ValueError
    naming ``prefix.name`` otherwise."""
    if not isinstance(config.enabled, bool):
        raise ValueError(f"{prefix}.enabled must be true or false, got {config.enabled!r}")
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{prefix}.{name} must be a positive number, got {value!r}")


class OffsetZeroing:
    """An extractor (any: nominal, gravity, a TFE) with its sensor offset tracked while free."""

    def __init__(self, inner, config: ZeroingConfig, sample_period_s: float) -> None:
        if not (sample_period_s > 0):
            raise ValueError(f"sample_period_s must be > 0, got {sample_period_s!r}")
        self.inner = inner
        self.config = config
        self.dt_s = float(sample_period_s)
        self.correction_n = np.zeros(3)
        """Subtracted from every raw reading, sensor frame [N]."""
        self.free_s = 0.0
        """How long the tool has been free without a break."""
        self.updates = 0
        """Samples at which the correction moved."""
        self._gain = min(1.0, self.dt_s / config.time_constant_s)
        self._max_step = config.max_rate_n_s * self.dt_s
        self._free_sq = config.free_force_n ** 2
        self._slow_sq = config.slow_m_s ** 2

    @property
    def tared(self) -> bool:
        return self.inner.tared

    def add_tare_sample(self, raw_n: np.ndarray, quat_wxyz: np.ndarray) -> None:
        self.inner.add_tare_sample(raw_n, quat_wxyz)

    def finish_tare(self) -> None:
        self.inner.finish_tare()

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                tip_pos_m: np.ndarray | None = None) -> np.ndarray:
        force = self.inner.extract(raw_n - self.correction_n, quat_wxyz, tip_vel_m_s, tip_pos_m)
        cfg = self.config
        f0, f1, f2 = force.tolist()
        v0, v1, v2 = tip_vel_m_s.tolist() if isinstance(tip_vel_m_s, np.ndarray) else tip_vel_m_s
        free = f0 * f0 + f1 * f1 + f2 * f2 < self._free_sq and v0 * v0 + v1 * v1 + v2 * v2 < self._slow_sq
        self.free_s = self.free_s + self.dt_s if free else 0.0
        if self.free_s >= cfg.dwell_s:
            residual = matrix_from_quat(quat_wxyz).T @ force  # R Δb → Δb
            step = np.clip(self._gain * residual, -self._max_step, self._max_step)
            self.correction_n = np.clip(self.correction_n + step, -cfg.max_correction_n, cfg.max_correction_n)
            self.updates += 1
        return force

    def stats(self) -> dict:
        return {"correction_n": [round(float(c), 4) for c in self.correction_n], "updates": self.updates}


def with_zeroing(extractor, config: ZeroingConfig, sample_period_s: float):
    """``extractor`` wrapped in ``OffsetZeroing`` when the configuration enables it."""
    return OffsetZeroing(extractor, config, sample_period_s) if config.enabled else extractor


@dataclass(frozen=True)
class WeightTrackingConfig:
    enabled: bool = True
    free_force_n: float = 0.25
    """Below this extracted force (magnitude) the tool may be free."""
    dwell_s: float = 0.3
    """It must stay below it this long without a break before a sample counts."""
    memory_s: float = 30.0
    """The free samples' weight halves every ``memory_s`` · ln 2 of free time."""
    prior_mass_kg: float = 0.05
    """How far from the nominal mass the weight is believed before any free sample (one SD)."""
    prior_offset_n: float = 0.05
    """Likewise for the offset fitted beside it (not applied: that is ``OffsetZeroing``'s)."""
    max_mass_fraction: float = 0.2
    """The mass correction stays within ± this fraction of the nominal mass."""
    solve_every: int = 20
    """Free samples between two solutions of the 4 × 4 normal equations."""

    def __post_init__(self) -> None:
        _check_switch_and_positives(self, "weight_tracking", ("free_force_n", "dwell_s", "memory_s", "prior_mass_kg",
                                                              "prior_offset_n", "max_mass_fraction"))
        if isinstance(self.solve_every, bool) or not isinstance(self.solve_every, int) or self.solve_every < 1:
            raise ValueError(f"weight_tracking.solve_every must be a positive whole number, got {self.solve_every!r}")


class WeightTracking:
    """The tool's true weight, learnt while the tool is free and moves: what a tare cannot give.

    A tare at one pose finds the offset plus the weight's error along gravity at that pose
    (Δm g), and nothing tells the two apart there. Tilted, the error shows across the shaft: a
    tool 10 % off its nominal 0.8 kg, 10° from its tare pose, reads 0.14 N that is not at the
    tip. While the extracted force has stayed below ``free_force_n`` for ``dwell_s`` (the tip
    force is then zero), each sample's residual r = Rᵀ f (sensor frame) is regressed on
    r = δb + Δm · Rᵀ g_vec − Δm · Rᵀ₀ g_vec (the tare pose's weight error is in the offset
    already) by exponentially forgotten least squares with a prior toward the nominal mass,
    and the weight part, Δm · (g_s − g_s0), is what ``correction_n`` gives, sensor frame, to
    subtract from the tared reading. The offset part δb is fitted so that a constant residual is
    not taken for weight, and left to ``OffsetZeroing``. The regression needs the pose to vary
    while free; where it does not, the prior keeps the correction at zero."""

    def __init__(self, nominal_mass_kg: float, config: WeightTrackingConfig, sample_period_s: float) -> None:
        self.config = config
        self.nominal_mass_kg = float(nominal_mass_kg)
        self.dt_s = float(sample_period_s)
        self.mass_error_kg = 0.0
        self.free_s = 0.0
        self.samples = 0
        """Free samples regressed."""
        self._g0 = (0.0, 0.0, 0.0)
        self._forget = math.exp(-self.dt_s / config.memory_s)
        self._a = np.zeros((4, 4))
        self._z = np.zeros(4)
        self._prior = np.diag([config.prior_offset_n ** -2] * 3 + [config.prior_mass_kg ** -2])
        self._free_sq = config.free_force_n ** 2
        self._max_dm = config.max_mass_fraction * self.nominal_mass_kg

    def set_tare_pose(self, gravity_dir_s: tuple[float, float, float]) -> None:
        """Gravity's direction in the sensor frame at the tare (its mean over the tare)."""
        self._g0 = tuple(float(v) for v in gravity_dir_s)

    def correction_n(self, gravity_dir_s: tuple[float, float, float]) -> tuple[float, float, float]:
        """The weight's error at this pose, less the tare pose's, sensor frame [N]."""
        k = self.mass_error_kg * G_N_KG
        g0 = self._g0
        return (k * (gravity_dir_s[0] - g0[0]), k * (gravity_dir_s[1] - g0[1]), k * (gravity_dir_s[2] - g0[2]))

    def observe(self, force_world_n, rotation, gravity_dir_s, applied_n) -> None:
        """One sample's extracted force (world frame), its rotation (world ← sensor, 9 floats row
        by row), gravity's direction and the correction applied to it (sensor frame)."""
        f0, f1, f2 = force_world_n
        free = f0 * f0 + f1 * f1 + f2 * f2 < self._free_sq
        self.free_s = self.free_s + self.dt_s if free else 0.0
        if self.free_s < self.config.dwell_s:
            return
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation
        # the residual in the sensor frame, plus what was applied: the weight error's whole effect
        t = (r00 * f0 + r10 * f1 + r20 * f2 + applied_n[0], r01 * f0 + r11 * f1 + r21 * f2 + applied_n[1],
             r02 * f0 + r12 * f1 + r22 * f2 + applied_n[2])
        g0 = self._g0
        h = (G_N_KG * (gravity_dir_s[0] - g0[0]), G_N_KG * (gravity_dir_s[1] - g0[1]), G_N_KG * (gravity_dir_s[2] - g0[2]))
        a, z, lam = self._a, self._z, self._forget
        a *= lam
        z *= lam
        a[0, 0] += 1.0
        a[1, 1] += 1.0
        a[2, 2] += 1.0
        a[0, 3] += h[0]
        a[1, 3] += h[1]
        a[2, 3] += h[2]
        a[3, 3] += h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
        z[0] += t[0]
        z[1] += t[1]
        z[2] += t[2]
        z[3] += h[0] * t[0] + h[1] * t[1] + h[2] * t[2]
        self.samples += 1
        if self.samples % self.config.solve_every == 0:
            a[3, :3] = a[:3, 3]
            theta = np.linalg.solve(a + self._prior, z)
            dm = float(theta[3])
            self.mass_error_kg = self._max_dm if dm > self._max_dm else (-self._max_dm if dm < -self._max_dm else dm)

    def stats(self) -> dict:
        return {"mass_kg": round(self.nominal_mass_kg + self.mass_error_kg, 4), "free_samples": self.samples}


G_N_KG = float(-GRAVITY_M_S2[2])
"""Gravity's magnitude [N/kg]."""
