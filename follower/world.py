"""A simulated tool–tissue contact: nonlinear viscoelastic tissue and a scripted manoeuvre.

Deterministic for a seed. The tissue is Hunt–Crossley along the surface normal (z) with an
indentation-dependent shear stiffness along x and y, so both the normal and the lateral forces
are nonlinear in the motion, which is what NIMA's higher orders are for.

The scripted manoeuvre follows the thesis' peg-transfer phases, with one phase added to
measure what the velocity gate costs:

``free``      motion without contact, above the surface;
``contact``   motion with contact: indentation and lateral drag with varying depth;
``hold``      contact without motion, hand still holding the handle (sustained contact);
``released``  contact without motion, handle let go (the thesis' third phase).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PHASES = ("free", "contact", "hold", "released")


@dataclass(frozen=True)
class HuntCrossleyTissue:
    """f_z = k δ^n (1 + c δ̇) for indentation δ > 0; shear f_xy = -(k_s δ) Δxy - b_s δ ẋy."""

    stiffness_n_m: float = 6000.0
    """k in N/m^n: about 2 N at 5 mm for n = 1.5, soft-organ-like."""
    exponent: float = 1.5
    damping_s_m: float = 8.0
    """c in s/m: 8 % more force at 10 mm/s indentation speed."""
    shear_n_m2: float = 4.0e4
    """k_s in N/m²: lateral stiffness 200 N/m at 5 mm indentation."""
    shear_damping_n_s_m2: float = 400.0
    surface_z_m: float = 0.0

    def force(self, pos_m: np.ndarray, vel_m_s: np.ndarray, anchor_xy_m: np.ndarray) -> np.ndarray:
        """Force of the tissue on the tool [N] for a tool tip at pos with velocity vel.

        ``anchor_xy_m`` is where the tip entered the tissue: the shear spring pulls toward it.
        """
        depth = self.surface_z_m - pos_m[2]
        if depth <= 0.0:
            return np.zeros(3)
        depth_rate = -vel_m_s[2]
        normal = self.stiffness_n_m * depth**self.exponent * (1.0 + self.damping_s_m * depth_rate)
        shear_k = self.shear_n_m2 * depth
        shear_b = self.shear_damping_n_s_m2 * depth
        lateral = -shear_k * (pos_m[:2] - anchor_xy_m) - shear_b * vel_m_s[:2]
        return np.array([lateral[0], lateral[1], max(normal, 0.0)])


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


def _smooth(x: np.ndarray) -> np.ndarray:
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
    pos[free, 2] = 0.008 - 0.0085 * _smooth((tf - (t1 - 1.0)) / 1.0)
    # Contact: indentation 1..7 mm with two frequencies, lateral drag of a few mm.
    contact = (t_s >= t1) & (t_s < t2)
    tc = t_s[contact] - t1
    ramp = _smooth(tc / 0.5)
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
               tissue: HuntCrossleyTissue | None = None) -> Recording:
    """A recording of the scripted manoeuvre on the tissue, sampled at the sensor's rate.

    ``noise_n`` is the standard deviation of white sensor noise per axis (a Bota SensONE-class
    sensor's noise is a few hundredths of a newton).
    """
    tissue = tissue or HuntCrossleyTissue()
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
        true[i] = tissue.force(pos[i], vel[i], anchor)
    measured = true + rng.normal(0.0, noise_n, size=true.shape)
    held = (phase != 3).astype(int)
    return Recording(t, pos, measured, true, held, phase)
