"""The motion variable u of NIMA and its derivatives, computed the same way on both sides.

NIMA models the tip force as a polynomial of a motion variable u and its derivatives (thesis
eq. 14-15). The follower builds u from the motion commands it receives, the leader from its own
device motion; both must use this module so that the features the model was identified on are
the features it is rendered with.

Two definitions of u (``MotionDefinition``):

``increment``
    The thesis' literal reading, "incremental position changes of the instrument within δt":
    u(t) = p(t) - p(t - L) with L = ``increment_s`` (default: the 0.3 s identification window).
    u returns to zero within L of the hand stopping, whatever the model says, which is the
    thesis' kick-back argument (§2.4). u̇ and ü are the same differences of velocity and
    acceleration.

``contact_onset``
    Displacement from where the current contact began: u(t) = p(t) - p_ref, with p_ref the
    commanded position at the moment the follower detected contact. u is then the indentation
    of the tissue, the variable a tissue's stiffness is a function of, so sustained contact keeps
    its force. u̇ = ṗ, ü = p̈. The follower sends p_ref with the parameters.

Velocity and acceleration come from causal first-order low-pass filtered backward differences,
so the same position stream gives the same features on either side regardless of who computes
them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np


class MotionDefinition(str, Enum):
    INCREMENT = "increment"
    CONTACT_ONSET = "contact_onset"


@dataclass(frozen=True)
class MotionConfig:
    definition: MotionDefinition = MotionDefinition.CONTACT_ONSET
    increment_s: float = 0.3
    """Lag L of the ``increment`` definition."""
    diff_cutoff_hz: float = 30.0
    """Cut-off of the low-pass applied to each finite difference (velocity, acceleration)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "definition", MotionDefinition(self.definition))
        if not (self.increment_s > 0 and math.isfinite(self.increment_s)):
            raise ValueError(f"increment_s must be > 0, got {self.increment_s}")
        if not (self.diff_cutoff_hz > 0 and math.isfinite(self.diff_cutoff_hz)):
            raise ValueError(f"diff_cutoff_hz must be > 0, got {self.diff_cutoff_hz}")


class Differentiator:
    """Causal velocity and acceleration of a 3-D position stream with irregular sampling.

    Each derivative is a backward difference smoothed by a first-order low-pass whose
    coefficient follows the actual sample interval, so jittered or dropped samples do not
    change the filter's time constant.
    """

    def __init__(self, cutoff_hz: float) -> None:
        self._omega = 2.0 * math.pi * cutoff_hz
        self._t: float | None = None
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]

    def update(self, t_s: float, pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feed one sample; returns (velocity m/s, acceleration m/s²) after it.

        In plain floats, component by component: the same operations in the same order as on
        3-vectors, so the same numbers, without numpy's overhead (twice a sample at 2 kHz)."""
        p = np.asarray(pos_m, dtype=float).tolist()
        if self._t is None:
            self._t, self._p = t_s, p
            return np.array(self._v), np.array(self._a)
        dt = t_s - self._t
        if dt <= 0.0:
            # A repeated or out-of-order stamp carries no derivative information.
            return np.array(self._v), np.array(self._a)
        alpha = 1.0 - math.exp(-self._omega * dt)
        v_old, p_old = self._v, self._p
        v_new = [v + alpha * ((x - x0) / dt - v) for x, x0, v in zip(p, p_old, v_old)]
        self._a = [a + alpha * ((vn - v) / dt - a) for a, vn, v in zip(self._a, v_new, v_old)]
        self._v = v_new
        self._t, self._p = t_s, p
        return np.array(self._v), np.array(self._a)


def kinematics(t_s: np.ndarray, pos_m: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """Position, velocity and acceleration of a whole recording, shape (n, 3, 3).

    Axis 1 is the quantity (p, ṗ, p̈), axis 2 the Cartesian axis. Identical to feeding the
    samples one by one into a ``Differentiator``.
    """
    t_s = np.asarray(t_s, dtype=float)
    pos_m = np.asarray(pos_m, dtype=float)
    out = np.empty((len(t_s), 3, 3))
    diff = Differentiator(cutoff_hz)
    for i in range(len(t_s)):
        v, a = diff.update(t_s[i], pos_m[i])
        out[i, 0], out[i, 1], out[i, 2] = pos_m[i], v, a
    return out


class KinematicsHistory:
    """Recent (t, p, ṗ, p̈) samples, to look up the state L seconds ago for ``increment``."""

    def __init__(self, horizon_s: float) -> None:
        self._horizon_s = horizon_s
        self._samples: deque[tuple[float, np.ndarray]] = deque()

    def push(self, t_s: float, kin: np.ndarray) -> None:
        self._samples.append((t_s, np.array(kin, dtype=float)))
        # Keep one sample older than the horizon so a lookup at exactly t - L can interpolate.
        while len(self._samples) > 2 and self._samples[1][0] <= t_s - self._horizon_s:
            self._samples.popleft()

    def at(self, t_s: float) -> np.ndarray:
        """Kinematics at time t, linearly interpolated; clamped to the oldest sample held."""
        if not self._samples:
            raise LookupError("no motion samples yet")
        first_t, first = self._samples[0]
        if t_s <= first_t:
            return first
        prev_t, prev = first_t, first
        for st, sk in self._samples:
            if st >= t_s:
                w = (t_s - prev_t) / (st - prev_t) if st > prev_t else 1.0
                return prev + w * (sk - prev)
            prev_t, prev = st, sk
        return prev


class MotionTracker:
    """Turns a position stream into the NIMA motion basis (u, u̇, ü) per axis.

    ``update`` returns the kinematics (p, ṗ, p̈) of the newest sample; ``increment`` gives the
    ``increment`` basis, and ``anchored_basis`` the ``contact_onset`` one for a given anchor.
    """

    def __init__(self, config: MotionConfig, keep_history: bool | None = None) -> None:
        """``keep_history``: keep the samples ``increment`` looks back on (default: only for the
        ``increment`` definition, the one ``unanchored_basis`` needs them for; a leader, which
        renders whichever definition a model names, keeps them)."""
        self.config = config
        self._diff = Differentiator(config.diff_cutoff_hz)
        keep = config.definition is MotionDefinition.INCREMENT if keep_history is None else keep_history
        self._history = KinematicsHistory(config.increment_s) if keep else None
        self._t: float | None = None
        self._kin = np.zeros((3, 3))

    def update(self, t_s: float, pos_m: np.ndarray) -> np.ndarray:
        v, a = self._diff.update(t_s, pos_m)
        kin = np.empty((3, 3))
        kin[0], kin[1], kin[2] = pos_m, v, a
        self._kin = kin
        self._t = t_s
        if self._history is not None:
            self._history.push(t_s, self._kin)
        return self._kin.copy()

    @property
    def kinematics(self) -> np.ndarray:
        return self._kin.copy()

    def increment(self) -> np.ndarray:
        """(p, ṗ, p̈) now minus ``increment_s`` ago: the ``increment`` basis, (3, 3)."""
        if self._t is None:
            return np.zeros((3, 3))
        if self._history is None:
            raise RuntimeError("this tracker keeps no history (keep_history=False): it has no increment")
        return self._kin - self._history.at(self._t - self.config.increment_s)

    def unanchored_basis(self) -> np.ndarray:
        """What the identifier takes: the increment basis, or the kinematics to anchor."""
        if self.config.definition is MotionDefinition.INCREMENT:
            return self.increment()
        return self.kinematics


def anchored_basis(kin: np.ndarray, reference_pos_m: np.ndarray | None) -> np.ndarray:
    """(u, u̇, ü) of the ``contact_onset`` definition from kinematics (p, ṗ, p̈)."""
    out = np.array(kin, dtype=float, copy=True)
    if reference_pos_m is not None:
        out[..., 0, :] -= np.asarray(reference_pos_m, dtype=float)
    return out


def increment_basis(t_s: np.ndarray, kin: np.ndarray, lag_s: float) -> np.ndarray:
    """(u, u̇, ü) of the ``increment`` definition for a whole recording, shape (n, 3, 3)."""
    t_s = np.asarray(t_s, dtype=float)
    lagged = np.empty_like(kin)
    flat = kin.reshape(len(t_s), -1)
    for j in range(flat.shape[1]):
        lagged.reshape(len(t_s), -1)[:, j] = np.interp(t_s - lag_s, t_s, flat[:, j])
    return kin - lagged
