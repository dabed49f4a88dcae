"""Nonlinear Impedance Matching (NIMA): identification on the follower, rendering on the leader.

Thesis §2.3.3 / §3.3.2. Per axis i the tip force is a polynomial of the motion basis
s = (u, u̇, ü) of that axis (no cross-talk, eq. 16):

    f_i = m_i · u*_N,   u*_N = (u, u̇, ü, u², u̇², ü², …, u^N, u̇^N, ü^N)   (eq. 15, 3N terms)

identified over a rolling window (``window_s`` = 0.3 s) by least squares (eq. 17-20) for
N = 1…5, one N chosen per axis and window. IMA is the same code with N fixed to 1.

Choices the thesis leaves open, made here:

* **Scaled features.** u in metres to the 5th power is ~1e-15, and its Gram entries ~1e-30.
  Each quantity is divided by a fixed scale (1 mm, 10 mm/s, 100 mm/s² by default) before it is
  raised to a power, and the parameters on the wire are newtons per scaled feature.
* **Solve.** The window's normal equations are equilibrated (unit diagonal), factored once
  per axis by a slightly shifted Cholesky (whose leading blocks serve the lower orders) and
  refined once against the unshifted equations: the least-squares solution of eq. 17-20,
  without ever inverting X̂X̂ᵀ. A quantity whose RMS over the window is below
  ``motion_floor`` (in scaled units) is left out altogether, so a window without motion gives
  exactly zero parameters and zero force.
* **Regularisation.** Over a window of smooth hand motion u, u̇ and ü are nearly collinear; an
  unregularised high-order fit then follows the sensor noise along the directions the window
  does not determine and predicts badly outside it (the held-out score rejects it and N = 1
  wins). A ridge on the equilibrated equations, λ = ``ridge_scale`` × (residual of the
  order-5 fit / Σf²) per axis, an empirical noise-to-signal ratio taken from the previous
  identification, shrinks just those directions: a noise-free window is solved exactly, a
  window of noise alone (free motion) shrinks to nearly zero force. ``ridge_scale`` = 0.03 was
  chosen on seed 1 of both the offline recording and the closed-loop lab; on seed 0 of the
  recording it takes NIMA's error in motion with contact from 0.101 N to 0.040 N against the
  true force, and the share of windows choosing N > 1 from 21 % to 49 %.
* **Sufficient statistics.** Gram matrix Σφφᵀ, Σφf and Σf² per axis, updated by the newest
  sample and down-dated by the oldest: an update costs O(p²), p = 15. The order-N problem is the
  leading 3N×3N block of the N = 5 one. To bound rounding drift the statistics are rebuilt from
  the stored rows once per window length of updates (amortised O(p²) as well).
* **Order selection.** The models are nested, so the window's own residual always prefers N = 5.
  By default each order is scored by the Bayesian information criterion, n·ln(RSS/n) + 3N·ln n,
  and the best wins. The alternative fits each order on the window without its newest
  ``holdout_s`` and scores it by its error on those samples, a forward prediction like the one
  the leader makes; the lowest order within ``selection_tolerance`` of the best wins and is
  refitted on the whole window. With the ridge, BIC renders slightly better on the simulated
  tissue (MAE in motion with contact 0.065 N against 0.069 N, seed 0, no delay; also at 50 ms
  and 300 ms delay and on seeds 1 and 2) and needs one solve instead of two. An order
  whose polynomial, evaluated over the support the window saw, leaves the measured force range
  by more than that range again (plus 0.5 N) is passed over: the fallback to a lower N before
  extrapolation reaches the leader.
* **Support.** The model carries the box of (u, u̇, ü) the window saw (always containing 0)
  and the range of force it measured; the leader clamps the basis into the box and the force
  into the range, so a degree-5 polynomial is never evaluated where it was not fitted.

The rendering law of the leader, ``f_d = gate · clamp(M · X(t))`` with staleness fade and
bounded rate of change, is ``ForceRenderer`` below; its pieces are pure functions. IMA is
identification with ``orders=(1,)``; DFR, the baseline, is ``ForceRenderer.step_direct``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property

import numpy as np

from shared.motion import MotionDefinition, anchored_basis

MAX_ORDER = 5
N_QUANTITIES = 3  # u, u̇, ü
N_AXES = 3
N_FEATURES = N_QUANTITIES * MAX_ORDER
AXIS_NAMES = ("x", "y", "z")
DEFAULT_FEATURE_SCALE = (1e-3, 1e-2, 1e-1)
"""Scale of u [m], u̇ [m/s], ü [m/s²]: 1 mm, 10 mm/s, 100 mm/s², typical of a surgeon's hand."""
PARAM_LIMIT = 1e9
"""Largest |coefficient| (N per scaled feature) a model may carry; the wire rejects larger."""


# --------------------------------------------------------------------------- features


def augmented_state(scaled_basis: np.ndarray, order: int) -> np.ndarray:
    """u*_N of eq. 15 from the scaled basis (…, 3) → (…, 3N), ordered u, u̇, ü, u², u̇², ü², …"""
    s = np.asarray(scaled_basis, dtype=float)
    powers = np.cumprod(np.broadcast_to(s[..., None, :], s.shape[:-1] + (order, s.shape[-1])), axis=-2)
    return powers.reshape(s.shape[:-1] + (order * s.shape[-1],))


def block_diagonal_m(params_per_axis: list[np.ndarray]) -> np.ndarray:
    """M of eq. 16 (3 × 9N) from the three m_i of one common order N."""
    widths = {len(p) for p in params_per_axis}
    if len(widths) != 1:
        raise ValueError("eq. 16 needs one common order N for the three axes")
    width = widths.pop()
    m = np.zeros((N_AXES, N_AXES * width))
    for i, p in enumerate(params_per_axis):
        m[i, i * width : (i + 1) * width] = p
    return m


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class AxisModel:
    """The identified impedance of one axis: m_i, its order and where it holds."""

    order: int
    params: np.ndarray
    """3·order coefficients in newtons per scaled feature, ordered as ``augmented_state``."""
    support_lo: np.ndarray
    """Lowest u [m], u̇ [m/s], ü [m/s²] seen in the window (≤ 0)."""
    support_hi: np.ndarray
    """Highest u [m], u̇ [m/s], ü [m/s²] seen in the window (≥ 0)."""
    force_lo_n: float
    force_hi_n: float
    fit_rmse_n: float

    @staticmethod
    def zero(order: int = 1) -> "AxisModel":
        return AxisModel(order, np.zeros(3 * order), np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class _PackedModel:
    """Plain-float copies of a model for the haptic loop."""

    horner: list[list[list[float]]]  # [axis][quantity] -> coefficients, highest power first
    lo_list: list[list[float]]  # [axis][quantity] SI
    hi_list: list[list[float]]
    inv_scale_list: list[float]
    force_lo_list: list[float]
    force_hi_list: list[float]


@dataclass(frozen=True)
class ImpedanceModel:
    """M with everything the leader needs to render it against its own motion."""

    axes: tuple[AxisModel, AxisModel, AxisModel]
    window_end_s: float = 0.0
    window_s: float = 0.3
    motion_def: MotionDefinition = MotionDefinition.CONTACT_ONSET
    increment_s: float = 0.3
    reference_pos_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    feature_scale: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_FEATURE_SCALE))

    @property
    def orders(self) -> tuple[int, int, int]:
        return tuple(a.order for a in self.axes)  # type: ignore[return-value]

    @cached_property
    def packed(self) -> "_PackedModel":
        """The model as padded arrays, for evaluation inside the 1 kHz loop."""
        horner = [
            [[float(c) for c in np.asarray(a.params, dtype=float)[j::N_QUANTITIES][::-1]] for j in range(N_QUANTITIES)]
            for a in self.axes
        ]
        return _PackedModel(
            horner=horner,
            lo_list=[[float(x) for x in a.support_lo] for a in self.axes],
            hi_list=[[float(x) for x in a.support_hi] for a in self.axes],
            inv_scale_list=[1.0 / float(x) for x in self.feature_scale],
            force_lo_list=[float(a.force_lo_n) for a in self.axes],
            force_hi_list=[float(a.force_hi_n) for a in self.axes],
        )

    @staticmethod
    def zero(**kwargs) -> "ImpedanceModel":
        return ImpedanceModel(axes=(AxisModel.zero(), AxisModel.zero(), AxisModel.zero()), **kwargs)


def evaluate(model: ImpedanceModel, basis: np.ndarray) -> np.ndarray:
    """clamp(M · X): the force [N] the model predicts for the basis (u, u̇, ü) × (x, y, z).

    ``basis`` has shape (3 quantities, 3 axes) in SI units. Each quantity is clamped into the
    window's support before the polynomial is evaluated, each axis force into the window's
    measured force range. Zero basis gives exactly zero force (the model has no intercept).
    """
    # Plain floats and Horner's rule: for 9 polynomials of degree ≤ 5 this is several times
    # faster than numpy's per-call overhead, which matters inside the 1 kHz loop.
    packed = model.packed
    rows = np.asarray(basis, dtype=float).T.tolist()
    out = [0.0, 0.0, 0.0]
    for i in range(N_AXES):
        total = 0.0
        for j in range(N_QUANTITIES):
            x = min(max(rows[i][j], packed.lo_list[i][j]), packed.hi_list[i][j]) * packed.inv_scale_list[j]
            acc = 0.0
            for c in packed.horner[i][j]:  # highest power first
                acc = (acc + c) * x
            total += acc
        out[i] = min(max(total, packed.force_lo_list[i]), packed.force_hi_list[i])
    return np.array(out)


def leader_basis(model: ImpedanceModel, kinematics: np.ndarray, increment_basis: np.ndarray) -> np.ndarray:
    """The leader's (u, u̇, ü) for this model's motion definition.

    ``kinematics`` is the device's (p, ṗ, p̈) now; ``increment_basis`` its (p, ṗ, p̈) now minus
    ``increment_s`` ago. Both (3, 3).
    """
    if model.motion_def is MotionDefinition.INCREMENT:
        return np.asarray(increment_basis, dtype=float)
    return anchored_basis(kinematics, model.reference_pos_m)


def _support_probes(model: ImpedanceModel) -> list[np.ndarray]:
    """27 bases on each axis' support box (low, zero, high of each quantity), shared by the axes."""
    probes = []
    for a in range(3):
        for b in range(3):
            for c in range(3):
                basis = np.zeros((N_QUANTITIES, N_AXES))
                for i, axis in enumerate(model.axes):
                    pick = (axis.support_lo, np.zeros(3), axis.support_hi)
                    basis[:, i] = [pick[a][0], pick[b][1], pick[c][2]]
                probes.append(basis)
    return probes


def perceptibly_different(new: ImpedanceModel, old: ImpedanceModel | None, jnd_fraction: float = 0.08, floor_n: float = 0.05) -> bool:
    """Whether the leader would feel the change from ``old`` to ``new``.

    Both models are evaluated over the new model's support; a change is felt when some force
    differs by more than the just-noticeable difference, ``jnd_fraction`` of the old force
    (Weber fraction of force perception, 7–10 %), or ``floor_n`` near zero force. A new
    anchor or a new order always counts.
    """
    if old is None or old.orders != new.orders or not np.array_equal(old.reference_pos_m, new.reference_pos_m):
        return True
    for basis in _support_probes(new):
        f_new, f_old = evaluate(new, basis), evaluate(old, basis)
        if np.any(np.abs(f_new - f_old) > np.maximum(jnd_fraction * np.abs(f_old), floor_n)):
            return True
    return False


# --------------------------------------------------------------------------- identification


class Selection(str, Enum):
    HOLDOUT = "holdout"
    BIC = "bic"


@dataclass(frozen=True)
class IdentifyConfig:
    window_s: float = 0.3
    orders: tuple[int, ...] = (1, 2, 3, 4, 5)
    selection: Selection = Selection.BIC
    holdout_s: float = 0.06
    """Newest part of the window kept out of the fit to score each order (holdout selection)."""
    selection_tolerance: float = 0.02
    """The lowest order whose score is within this fraction of the best one wins."""
    feature_scale: tuple[float, float, float] = DEFAULT_FEATURE_SCALE
    jitter: float = 1e-12
    """Shift of the equilibrated normal matrix's diagonal that makes its Cholesky factor exist."""
    refinements: int = 1
    """Refinement steps against the unshifted normal equations (see ``solve_all_orders``)."""
    ridge_scale: float = 0.03
    """Ridge λ = ridge_scale × (residual of the previous order-5 fit / Σf²) per axis: no
    shrinkage on noise-free data, strong shrinkage where the force is mostly noise."""
    motion_floor: float = 1e-3
    """A quantity whose window RMS is below this (scaled units: 1 µm, 10 µm/s, 0.1 mm/s²) is
    treated as absent."""
    contact_on_n: float = 0.3
    """Force norm above which a contact begins (``contact_onset`` definition)."""
    contact_off_n: float = 0.15
    """Force norm below which the contact ends."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "selection", Selection(self.selection))
        orders = tuple(sorted(set(int(n) for n in self.orders)))
        if not orders or orders[0] < 1 or orders[-1] > MAX_ORDER:
            raise ValueError(f"orders must lie in 1..{MAX_ORDER}, got {self.orders}")
        object.__setattr__(self, "orders", orders)
        if not (0 < self.window_s <= 60):
            raise ValueError(f"window_s must be in (0, 60], got {self.window_s}")
        if not (0 < self.holdout_s < self.window_s):
            raise ValueError(f"holdout_s must be in (0, window_s), got {self.holdout_s}")
        if any(not (s > 0 and math.isfinite(s)) for s in self.feature_scale):
            raise ValueError(f"feature_scale must be positive, got {self.feature_scale}")
        if not (0 <= self.contact_off_n <= self.contact_on_n):
            raise ValueError("need 0 <= contact_off_n <= contact_on_n")


class SufficientStats:
    """Σφφᵀ, Σφf, Σf², n per axis for the N = 5 features; lower orders are leading blocks."""

    def __init__(self) -> None:
        self.gram = np.zeros((N_AXES, N_FEATURES, N_FEATURES))
        self.cross = np.zeros((N_AXES, N_FEATURES))
        self.ff = np.zeros(N_AXES)
        self.n = 0

    @staticmethod
    def batch_terms(phi: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Summed contribution of samples phi (m, 3, 15), f (m, 3)."""
        phi = np.asarray(phi, dtype=float)
        f = np.asarray(f, dtype=float)
        if len(phi) == 1:
            p, g = phi[0], f[0]
            return p[:, :, None] * p[:, None, :], p * g[:, None], g * g
        gram = np.matmul(np.swapaxes(phi, 0, 1).swapaxes(1, 2), np.swapaxes(phi, 0, 1))  # (3, 15, 15)
        return gram, np.einsum("mai,ma->ai", phi, f), np.einsum("ma,ma->a", f, f)

    def add(self, terms: tuple[np.ndarray, np.ndarray, np.ndarray], count: int = 1) -> None:
        self.gram += terms[0]
        self.cross += terms[1]
        self.ff += terms[2]
        self.n += count

    def remove(self, terms: tuple[np.ndarray, np.ndarray, np.ndarray], count: int = 1) -> None:
        self.gram -= terms[0]
        self.cross -= terms[1]
        self.ff -= terms[2]
        self.n -= count

    @classmethod
    def from_rows(cls, phi: np.ndarray, f: np.ndarray) -> "SufficientStats":
        """From scratch: phi (n, 3, 15), f (n, 3)."""
        out = cls()
        if len(phi):
            out.add(cls.batch_terms(phi, f), len(phi))
        return out

    @classmethod
    def stack(cls, parts: list["SufficientStats"]) -> "SufficientStats":
        """Several statistics along a new leading dimension, to be solved in one batch."""
        out = cls()
        out.gram = np.stack([p.gram for p in parts])
        out.cross = np.stack([p.cross for p in parts])
        out.ff = np.stack([p.ff for p in parts])
        out.n = np.array([p.n for p in parts])  # type: ignore[assignment]
        return out

    def minus(self, other: "SufficientStats") -> "SufficientStats":
        out = SufficientStats()
        out.gram = self.gram - other.gram
        out.cross = self.cross - other.cross
        out.ff = self.ff - other.ff
        out.n = self.n - other.n
        return out


_ORDER_MASK = np.arange(N_FEATURES)[None, :] < N_QUANTITIES * np.arange(1, MAX_ORDER + 1)[:, None]
"""(5 orders, 15): which features the order-N model uses (the leading 3N)."""


def solve_all_orders(stats: SufficientStats, config: IdentifyConfig, ridge: np.ndarray | float = 0.0) -> np.ndarray:
    """Least-squares m for every axis and order at once: (…, 3 axes, 5 orders, 15), zero-padded.

    The normal equations are equilibrated to a unit diagonal and factored once per axis by
    Cholesky with a tiny shift ``config.jitter``; the leading 3N×3N block of that factor is the
    factor of the order-N problem, so one factorisation serves all five orders. Iterative
    refinement against the unshifted equations then removes most of the shift's bias
    wherever the problem is determined (iterated Tikhonov), and leaves directions the window
    did not excite near zero. Always finite; exactly zero without excitation.

    ``ridge`` (per axis, broadcastable to the leading dimensions and the axis) adds λ·I to the
    equilibrated normal equations: ridge regression on unit-norm features.

    ``stats`` may be stacked (``SufficientStats.stack``): leading dimensions are solved together.
    """
    n = np.maximum(np.asarray(stats.n, dtype=float), 1.0)
    n = n.reshape(n.shape + (1, 1))  # per batch entry, broadcast over axes and quantities
    diag = np.einsum("...ii->...i", stats.gram)
    # RMS of each base quantity (power 1) decides whether it was excited at all.
    rms = np.sqrt(np.maximum(diag[..., :N_QUANTITIES], 0.0) / n)
    excited = np.concatenate([rms >= config.motion_floor] * MAX_ORDER, axis=-1) & (diag > 0)
    d = np.where(excited, 1.0 / np.sqrt(np.where(excited, diag, 1.0)), 0.0)
    eye = np.eye(N_FEATURES)
    lam = np.asarray(ridge, dtype=float)[..., None, None]
    a_eq = stats.gram * d[..., :, None] * d[..., None, :] + lam * np.where(excited, 1.0, 0.0)[..., None] * eye
    mask = _ORDER_MASK.T  # (15, 5 orders): systems are solved as columns, one per order
    rhs = (stats.cross * d)[..., :, None] * mask
    # Features left out get an identity row: decoupled, right-hand side zero, solution zero.
    a = a_eq + np.where(excited, 0.0, 1.0)[..., None] * eye
    linv = _shifted_cholesky_inverse(a, config.jitter)
    linv_t = np.swapaxes(linv, -1, -2)

    def approx_solve(r: np.ndarray) -> np.ndarray:
        # L⁻¹ is lower triangular: its leading block is the inverse of the leading block of L.
        return (linv_t @ ((linv @ r) * mask)) * mask

    y = approx_solve(rhs)  # (…, 3 axes, 15, 5 orders)
    for _ in range(config.refinements):
        residual = (rhs - a_eq @ y) * mask
        y = y + approx_solve(residual)
    params = np.swapaxes(y, -1, -2) * d[..., None, :]
    return np.where(np.isfinite(params), params, 0.0)


def _shifted_cholesky_inverse(a: np.ndarray, jitter: float) -> np.ndarray:
    """L⁻¹ with L Lᵀ = a + δI per axis; δ grows from ``jitter`` until a factor exists."""
    eye = np.eye(a.shape[-1])
    shift = jitter
    while True:
        try:
            return np.linalg.inv(np.linalg.cholesky(a + shift * eye))
        except np.linalg.LinAlgError:
            if shift >= 1.0:
                return np.zeros_like(a)
            shift *= 1e3


def residual_sse(stats: SufficientStats, params: np.ndarray) -> np.ndarray:
    """Σ(f - m·φ)² over the samples of ``stats`` for params (…, 3, 5, 15) → (…, 3, 5), ≥ 0."""
    p = np.asarray(params, dtype=float)
    quad = np.sum((p @ stats.gram) * p, axis=-1)
    lin = (p @ stats.cross[..., :, None])[..., 0]
    return np.maximum(stats.ff[..., None] - 2.0 * lin + quad, 0.0).astype(float)


_GRIDS: dict[int, np.ndarray] = {}


def polynomial_ranges(params: np.ndarray, lo: np.ndarray, hi: np.ndarray, points: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of every axis' and order's separable polynomial over its support box.

    params (3 axes, 5 orders, 15) zero-padded; lo, hi (3 axes, 3 quantities) in scaled units.
    The model is a sum of one univariate polynomial per quantity, so its range over the box lies
    within the sum of the per-quantity ranges, each sampled on a grid including the ends.
    Returns (low, high), each (3 axes, 5 orders).
    """
    grid = _GRIDS.get(points)
    if grid is None:
        grid = _GRIDS.setdefault(points, np.linspace(0.0, 1.0, points))
    s = lo[:, :, None] + grid[None, None, :] * (hi - lo)[:, :, None]  # (axes, q, g)
    powers = np.cumprod(np.broadcast_to(s[..., None], s.shape + (MAX_ORDER,)), axis=-1)  # (axes, q, g, k)
    coeffs = params.reshape(N_AXES, MAX_ORDER, MAX_ORDER, N_QUANTITIES)  # (axes, o, k, q)
    values = np.einsum("aokq,aqgk->aoqg", coeffs, powers)
    return values.min(axis=-1).sum(axis=-1), values.max(axis=-1).sum(axis=-1)


_TIME_TOL_S = 1e-9


class _Ring:
    """Samples of the window in arrival order, in growable ring arrays (no per-sample objects).

    Every sample is stored twice, at i and i + capacity, so the window is always one contiguous
    slice ``[start, start + count)`` and needs no gather.
    """

    def __init__(self, capacity: int = 1024) -> None:
        self.capacity = capacity
        self.t = np.zeros(2 * capacity)
        self.motion = np.zeros((2 * capacity, N_QUANTITIES, N_AXES))
        self.force = np.zeros((2 * capacity, N_AXES))
        self.phi = np.zeros((2 * capacity, N_AXES, N_FEATURES))
        self.start = 0
        self.count = 0

    def _grow(self) -> None:
        live = self.window()
        self.__init__(2 * self.capacity)  # type: ignore[misc]
        for name, values in zip(("t", "motion", "force", "phi"), live):
            arr = getattr(self, name)
            arr[: len(values)] = values
            arr[self.capacity : self.capacity + len(values)] = values
        self.count = len(live[0])

    def push(self, t_s: np.ndarray, motion: np.ndarray, force_n: np.ndarray, phi: np.ndarray) -> None:
        """Append m samples: t (m,), motion (m, 3, 3), force (m, 3), phi (m, 3, 15)."""
        m = len(t_s)
        while self.count + m > self.capacity:
            self._grow()
        idx = (self.start + self.count + np.arange(m)) % self.capacity
        for name, values in (("t", t_s), ("motion", motion), ("force", force_n), ("phi", phi)):
            arr = getattr(self, name)
            arr[idx] = values
            arr[idx + self.capacity] = values
        self.count += m

    def drop_oldest(self, k: int) -> None:
        self.start = (self.start + k) % self.capacity
        self.count -= k

    def window(self, first: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Views (t, motion, force, phi) of the samples from the ``first``-oldest on."""
        sl = slice(self.start + first, self.start + self.count)
        return self.t[sl], self.motion[sl], self.force[sl], self.phi[sl]

    def set_phi(self, phi: np.ndarray) -> None:
        """Replace the features of every live sample (both copies)."""
        idx = (self.start + np.arange(self.count)) % self.capacity
        self.phi[idx] = phi
        self.phi[idx + self.capacity] = phi


class Identifier:
    """Rolling-window NIMA identification for N = 1…5 with O(p²) updates.

    Feed every (motion, force) pair with ``add``; call ``identify`` whenever a model is wanted
    (e.g. at 100 Hz). ``motion`` is the follower's ``MotionTracker.unanchored_basis()``: the
    increment basis for ``increment``, the kinematics (p, ṗ, p̈) for ``contact_onset``, which
    the identifier anchors at the contact it detects from the force.
    """

    def __init__(
        self,
        config: IdentifyConfig | None = None,
        motion_def: MotionDefinition = MotionDefinition.CONTACT_ONSET,
        increment_s: float = 0.3,
    ) -> None:
        self.config = config or IdentifyConfig()
        self.motion_def = MotionDefinition(motion_def)
        self.increment_s = increment_s
        self._scale = np.asarray(self.config.feature_scale, dtype=float)
        self._ring = _Ring()
        self._holdout_first = 0  # position (from the oldest) of the first held-out sample
        self._stats = SufficientStats()
        self._hold_stats = SufficientStats()
        self._reference = np.zeros(3)
        self._in_contact = False
        self._have_reference = False
        self._removed_since_rebuild = 0
        self._t_last: float | None = None
        self._ridge = np.zeros(N_AXES)

    # -- state

    @property
    def reference_pos_m(self) -> np.ndarray:
        return self._reference.copy()

    @property
    def in_contact(self) -> bool:
        return self._in_contact

    @property
    def stats(self) -> SufficientStats:
        return self._stats

    @property
    def holdout_stats(self) -> SufficientStats:
        return self._hold_stats

    def window_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, phi, f) of the samples in the window, oldest first, for checks and plots."""
        t, _, force, phi = self._ring.window()
        return t.copy(), phi.copy(), force.copy()

    # -- updates

    def _features(self, motion: np.ndarray) -> np.ndarray:
        """(…, 3 q, 3 axes) motion → (…, 3 axes, 15) scaled features."""
        basis = self._basis(motion) / self._scale[:, None]
        return augmented_state(np.swapaxes(basis, -1, -2), MAX_ORDER)

    def _basis(self, motion: np.ndarray) -> np.ndarray:
        if self.motion_def is MotionDefinition.CONTACT_ONSET:
            return anchored_basis(motion, self._reference)
        return motion

    def add(self, t_s: float, motion: np.ndarray, force_n: np.ndarray) -> None:
        """Add the newest sample: motion (3 quantities, 3 axes), force (3,)."""
        self.add_batch(np.array([t_s], dtype=float), np.asarray(motion, dtype=float)[None], np.asarray(force_n, dtype=float)[None])

    def add_batch(self, t_s: np.ndarray, motion: np.ndarray, force_n: np.ndarray) -> None:
        """Add m samples in time order and drop those older than the window and the holdout.

        t (m,), motion (m, 3, 3), force (m, 3). The statistics change by the outer products of
        the rows that enter and leave: O(p²) per sample, vectorised over the batch (a sensor
        delivers its 2 kHz samples in bursts).
        """
        t_s = np.asarray(t_s, dtype=float).reshape(-1)
        motion = np.asarray(motion, dtype=float).reshape(len(t_s), N_QUANTITIES, N_AXES)
        force_n = np.asarray(force_n, dtype=float).reshape(len(t_s), N_AXES)
        if not len(t_s):
            return
        if not (np.all(np.isfinite(t_s)) and np.all(np.isfinite(motion)) and np.all(np.isfinite(force_n))):
            raise ValueError("identification samples must be finite")
        previous = self._t_last if self._t_last is not None else -np.inf
        if t_s[0] < previous or np.any(np.diff(t_s) < 0):
            raise ValueError(f"time went backwards at {t_s[np.argmax(np.diff(np.concatenate([[previous], t_s])) < 0)]}")
        self._t_last = float(t_s[-1])
        anchor_moved = self.motion_def is MotionDefinition.CONTACT_ONSET and self._update_contact(motion, force_n)
        phi = self._features(motion)
        ring = self._ring
        ring.push(t_s, motion, force_n, phi)
        if not anchor_moved:
            terms = SufficientStats.batch_terms(phi, force_n)
            self._stats.add(terms, len(t_s))
            self._hold_stats.add(terms, len(t_s))
        # The window is (t - window_s, t], the holdout (t - holdout_s, t]; the tolerance keeps
        # float rounding of sample times from letting one sample too many stay in.
        times = ring.window()[0]
        leave_window = int(np.searchsorted(times, self._t_last - self.config.window_s + _TIME_TOL_S, side="right"))
        leave_holdout = int(np.searchsorted(times, self._t_last - self.config.holdout_s + _TIME_TOL_S, side="right"))
        if not anchor_moved:
            _, _, old_force, old_phi = ring.window()
            if leave_holdout > self._holdout_first:
                span = slice(self._holdout_first, leave_holdout)
                self._hold_stats.remove(SufficientStats.batch_terms(old_phi[span], old_force[span]), leave_holdout - self._holdout_first)
            if leave_window:
                self._stats.remove(SufficientStats.batch_terms(old_phi[:leave_window], old_force[:leave_window]), leave_window)
        self._holdout_first = max(leave_holdout, self._holdout_first) - leave_window
        ring.drop_oldest(leave_window)
        self._removed_since_rebuild += leave_window
        if anchor_moved or self._removed_since_rebuild >= max(ring.count, 1):
            self._rebuild()

    def _update_contact(self, motion: np.ndarray, force_n: np.ndarray) -> bool:
        """Hysteresis contact detector over a batch; True when the anchor moved (rebuild)."""
        moved = False
        if not self._have_reference:
            self._reference = motion[0, 0].copy()
            self._have_reference = moved = True
        magnitudes = np.sqrt(np.einsum("ij,ij->i", force_n, force_n)).tolist()
        on, off = self.config.contact_on_n, self.config.contact_off_n
        for i, magnitude in enumerate(magnitudes):
            if not self._in_contact and magnitude >= on:
                self._in_contact = moved = True
                self._reference = motion[i, 0].copy()
            elif self._in_contact and magnitude < off:
                self._in_contact = False
        return moved

    def _rebuild(self) -> None:
        """Recompute features and statistics of every stored sample from scratch."""
        ring = self._ring
        _, motion, force, _ = ring.window()
        phi = self._features(motion)
        ring.set_phi(phi)
        self._stats = SufficientStats.from_rows(phi, force)
        self._hold_stats = SufficientStats.from_rows(phi[self._holdout_first :], force[self._holdout_first :])
        self._removed_since_rebuild = 0

    # -- the model

    def support(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per axis: basis lo/hi (3 axes, 3 quantities) SI, always containing 0; force lo/hi."""
        if not self._ring.count:
            z = np.zeros((N_AXES, N_QUANTITIES))
            return z, z.copy(), np.zeros(N_AXES), np.zeros(N_AXES)
        _, motion, forces, _ = self._ring.window()
        flat = motion.reshape(len(motion), -1)
        lo = flat.min(axis=0).reshape(N_QUANTITIES, N_AXES)
        hi = flat.max(axis=0).reshape(N_QUANTITIES, N_AXES)
        if self.motion_def is MotionDefinition.CONTACT_ONSET:  # u = p - anchor: shift the box
            lo[0] -= self._reference
            hi[0] -= self._reference
        f_lo, f_hi = forces.min(axis=0), forces.max(axis=0)
        return np.minimum(lo, 0.0).T, np.maximum(hi, 0.0).T, np.minimum(f_lo, 0.0), np.maximum(f_hi, 0.0)

    def identify(self) -> tuple[ImpedanceModel, dict]:
        """The model of the current window and the per-order scores behind its choice.

        Returns (model, info) with info = {"scores": (3, 5) selection score per axis and order
        (inf where not eligible), "rmse_n": (3, 5) window fit RMSE}.
        """
        cfg = self.config
        n = self._stats.n
        ridge = self._ridge
        if cfg.selection is Selection.HOLDOUT:
            # The whole window (the model to send) and its training part (to score) in one batch.
            both = SufficientStats.stack([self._stats, self._stats.minus(self._hold_stats)])
            full, trained = solve_all_orders(both, cfg, ridge)
            scores = residual_sse(self._hold_stats, trained)
        else:
            full = solve_all_orders(self._stats, cfg, ridge)
        sse_full = residual_sse(self._stats, full)
        rmse = np.sqrt(sse_full / max(n, 1))
        # The next window's ridge from this one's noise-to-signal ratio: the noise level changes
        # slowly, and estimating it from the model just solved saves a second factorisation.
        ff = self._stats.ff
        ratio = np.where(ff > 0, sse_full[:, MAX_ORDER - 1] / np.where(ff > 0, ff, 1.0), 0.0)
        self._ridge = cfg.ridge_scale * np.clip(ratio, 0.0, 1.0)
        if cfg.selection is Selection.BIC:
            k = N_QUANTITIES * np.arange(1, MAX_ORDER + 1)
            scores = max(n, 1) * np.log(sse_full / max(n, 1) + 1e-300) + k[None, :] * math.log(max(n, 2))
        lo, hi, f_lo, f_hi = self.support()
        r_lo, r_hi = polynomial_ranges(full, lo / self._scale, hi / self._scale)
        margin = (f_hi - f_lo + 0.5)[:, None]
        eligible = (r_lo >= f_lo[:, None] - margin) & (r_hi <= f_hi[:, None] + margin)
        eligible &= np.all(np.abs(full) <= PARAM_LIMIT, axis=-1)
        in_config = np.zeros(MAX_ORDER, dtype=bool)
        in_config[np.asarray(cfg.orders) - 1] = True
        eligible &= in_config
        eligible[:, cfg.orders[0] - 1] = True  # the lowest configured order is the last resort
        scores = np.where(eligible, scores, np.inf)
        axes = []
        for i in range(N_AXES):
            order = self._choose(scores[i])
            params = full[i, order - 1, : N_QUANTITIES * order]
            if not np.all(np.abs(params) <= PARAM_LIMIT):
                params = np.zeros_like(params)
            axes.append(AxisModel(order, params.copy(), lo[i], hi[i], float(f_lo[i]), float(f_hi[i]), float(rmse[i, order - 1])))
        model = ImpedanceModel(
            axes=tuple(axes),  # type: ignore[arg-type]
            window_end_s=self._t_last if self._t_last is not None else 0.0,
            window_s=cfg.window_s,
            motion_def=self.motion_def,
            increment_s=self.increment_s,
            reference_pos_m=self._reference.copy(),
            feature_scale=self._scale.copy(),
        )
        return model, {"scores": scores, "rmse_n": rmse}

    def _choose(self, scores: np.ndarray) -> int:
        finite = [(scores[o - 1], o) for o in self.config.orders if np.isfinite(scores[o - 1])]
        if not finite:
            return self.config.orders[0]
        best = min(s for s, _ in finite)
        if self.config.selection is Selection.BIC:
            return min(o for s, o in finite if s == best)
        bound = best * (1.0 + self.config.selection_tolerance) + 1e-12
        return min(o for s, o in finite if s <= bound)


# --------------------------------------------------------------------------- rendering


class FeedbackMethod(str, Enum):
    NIMA = "nima"
    """Identify the impedance, send its parameters, render locally (IMA: orders (1,))."""
    DFR = "dfr"
    """Direct force reflection, the baseline: send the measured tip force, render it."""


class Gate(str, Enum):
    VELOCITY = "velocity"
    PRESENCE = "presence"


@dataclass(frozen=True)
class RenderConfig:
    max_force_n: float = 8.0
    """Omega.7 peak force is 12 N; 8 N leaves margin for continuous use."""
    max_rise_n_s: float = 200.0
    """Largest rate at which the rendered force may grow [N/s]."""
    max_fall_n_s: float = 8000.0
    """Largest rate at which it may shrink [N/s]: the full 8 N within one 1 kHz tick, so a
    released handle is not pushed on."""
    stale_s: float = 0.1
    """Parameters older than this (since receipt) start to fade out."""
    fade_s: float = 0.05
    """Duration of the fade from full force to zero once parameters are stale."""
    gate: Gate = Gate.PRESENCE
    velocity_gate_on_m_s: float = 1e-3
    """Thesis §3.4: no force below 1 mm/s hand velocity."""
    velocity_gate_full_m_s: float = 2e-3
    """Speed at which the smooth velocity gate reaches one."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "gate", Gate(self.gate))
        positive = ("max_force_n", "max_rise_n_s", "max_fall_n_s", "stale_s", "fade_s")
        for name in positive:
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not (0 <= self.velocity_gate_on_m_s < self.velocity_gate_full_m_s):
            raise ValueError("need 0 <= velocity_gate_on_m_s < velocity_gate_full_m_s")


def smoothstep(x: float) -> float:
    """C¹ ramp: 0 for x ≤ 0, 1 for x ≥ 1, 3x² − 2x³ between."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def velocity_gate(speed_m_s: float, on_m_s: float, full_m_s: float) -> float:
    """The thesis' no-force-below-1 mm/s rule without a step at the threshold."""
    return smoothstep((speed_m_s - on_m_s) / (full_m_s - on_m_s))


def staleness_fade(age_s: float, stale_s: float, fade_s: float) -> float:
    """1 while parameters are fresh, smoothly to 0 over ``fade_s`` once older than ``stale_s``."""
    if not math.isfinite(age_s):
        return 0.0
    return 1.0 - smoothstep((age_s - stale_s) / fade_s)


def limit_norm(force_n: np.ndarray, max_force_n: float) -> np.ndarray:
    """Scale the force down (direction kept) so that |f| ≤ max_force_n; non-finite → zero."""
    force_n = np.asarray(force_n, dtype=float)
    norm = math.sqrt(float(np.dot(force_n, force_n)))
    if not math.isfinite(norm):
        return np.zeros_like(force_n)
    return force_n * (max_force_n / norm) if norm > max_force_n else force_n


def limit_rate(previous_n: np.ndarray, target_n: np.ndarray, dt_s: float, rise_n_s: float, fall_n_s: float) -> np.ndarray:
    """Move from previous toward target by at most rate·dt; shrinking may use the faster rate."""
    step = target_n - previous_n
    rate = fall_n_s if float(np.dot(target_n, target_n)) < float(np.dot(previous_n, previous_n)) else rise_n_s
    max_step = rate * max(dt_s, 0.0)
    size = math.sqrt(float(np.dot(step, step)))
    return target_n if size <= max_step else previous_n + step * (max_step / size)


class ForceRenderer:
    """The leader's rendering law: f_d = rate_limit(gate · fade · clamp(M · X(t))).

    Call ``step`` once per haptic tick. The result is finite, |f| ≤ ``max_force_n``, and
    changes by at most ``max_rise_n_s`` (growing) / ``max_fall_n_s`` (shrinking) per second.
    """

    def __init__(self, config: RenderConfig | None = None) -> None:
        self.config = config or RenderConfig()
        self._force = np.zeros(N_AXES)
        self._t: float | None = None

    @property
    def force_n(self) -> np.ndarray:
        return self._force.copy()

    def gate_value(self, speed_m_s: float, held: bool) -> float:
        cfg = self.config
        if cfg.gate is Gate.VELOCITY:
            return velocity_gate(speed_m_s, cfg.velocity_gate_on_m_s, cfg.velocity_gate_full_m_s)
        return 1.0 if held else 0.0

    def target(self, model: ImpedanceModel | None, model_age_s: float, basis: np.ndarray, speed_m_s: float, held: bool) -> np.ndarray:
        """The force this tick aims at, before rate limiting."""
        if model is None:
            return np.zeros(N_AXES)
        cfg = self.config
        weight = self.gate_value(speed_m_s, held) * staleness_fade(model_age_s, cfg.stale_s, cfg.fade_s)
        if weight <= 0.0:
            return np.zeros(N_AXES)
        return limit_norm(weight * evaluate(model, basis), cfg.max_force_n)

    def step(self, t_s: float, model: ImpedanceModel | None, model_age_s: float, basis: np.ndarray, speed_m_s: float, held: bool = True) -> np.ndarray:
        return self._apply(t_s, self.target(model, model_age_s, basis, speed_m_s, held))

    def step_direct(self, t_s: float, measured_n: np.ndarray | None, measured_age_s: float) -> np.ndarray:
        """Direct force reflection (DFR), the baseline: render the last measured force received.

        The same force bound, rate limits and staleness fade apply; there is no gate, which is
        the baseline's point: DFR pushes whatever the follower last measured.
        """
        cfg = self.config
        if measured_n is None:
            return self._apply(t_s, np.zeros(N_AXES))
        weight = staleness_fade(measured_age_s, cfg.stale_s, cfg.fade_s)
        return self._apply(t_s, limit_norm(weight * np.asarray(measured_n, dtype=float), cfg.max_force_n))

    def _apply(self, t_s: float, target: np.ndarray) -> np.ndarray:
        cfg = self.config
        dt = 0.0 if self._t is None else max(t_s - self._t, 0.0)
        self._t = t_s
        self._force = limit_norm(limit_rate(self._force, target, dt, cfg.max_rise_n_s, cfg.max_fall_n_s), cfg.max_force_n)
        return self._force.copy()

    def reset(self) -> None:
        """Zero the output at once (mode change, estop)."""
        self._force = np.zeros(N_AXES)


@dataclass(frozen=True)
class ReleaseConfig:
    handle_mass_kg: float = 0.3
    """Moving mass of the handle alone (Omega.7-class devices: a few hundred grams)."""
    free_fraction: float = 0.5
    """Released when the acceleration along the force reaches this share of f/m."""
    min_force_n: float = 0.3
    """Below this rendered force free motion is too small to tell from the hand."""
    confirm_s: float = 0.003
    """Free motion must last this long: 3 ms of a 0.3 kg handle under 3 N moves it 0.05 mm."""
    still_m_s: float = 1e-3
    rearm_still_s: float = 0.2


class ReleaseDetector:
    """Infers that the hand let go from the handle moving freely under the rendered force.

    A held handle is slowed by the hand's mass and grip stiffness; a released one accelerates
    along the force at about f/m_handle. Once released the gate stays closed until the handle
    has been still for ``rearm_still_s`` and the hand moves it again.
    """

    def __init__(self, config: ReleaseConfig | None = None) -> None:
        self.config = config or ReleaseConfig()
        self.held = True
        self._free_since: float | None = None
        self._still_since: float | None = None
        self._rearmed = False

    def update(self, t_s: float, force_n: np.ndarray, accel_m_s2: np.ndarray, speed_m_s: float) -> bool:
        cfg = self.config
        if self.held:
            magnitude = float(np.linalg.norm(force_n))
            free = False
            if magnitude >= cfg.min_force_n:
                along = float(np.dot(accel_m_s2, force_n)) / magnitude
                free = along >= cfg.free_fraction * magnitude / cfg.handle_mass_kg
            if free:
                self._free_since = t_s if self._free_since is None else self._free_since
                if t_s - self._free_since >= cfg.confirm_s:
                    self.held, self._still_since, self._rearmed = False, None, False
            else:
                self._free_since = None
            return self.held
        if speed_m_s < cfg.still_m_s:
            self._still_since = t_s if self._still_since is None else self._still_since
            self._rearmed = self._rearmed or t_s - self._still_since >= cfg.rearm_still_s
        else:
            self._still_since = None
            if self._rearmed:
                self.held, self._free_since = True, None
        return self.held
