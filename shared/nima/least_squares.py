"""The least-squares machinery of the windowed identification (thesis eq. 17-20).

**Solve.** The window's normal equations are equilibrated (unit diagonal), factored once
per axis by a slightly shifted Cholesky (whose leading blocks serve the lower orders) and
refined once against the unshifted equations: the least-squares solution of eq. 17-20,
without ever inverting X̂X̂ᵀ. A quantity whose RMS over the window is below
``motion_floor`` (in scaled units) is left out altogether, so a window without motion gives
exactly zero parameters and zero force.
**Regularisation.** Over a window of smooth hand motion u, u̇ and ü are nearly collinear; an
unregularised high-order fit then follows the sensor noise along the directions the window
does not determine and predicts badly outside it (the held-out score rejects it and N = 1
wins). A ridge on the equilibrated equations, λ = ``ridge_scale`` × (residual of the
order-5 fit / Σf²) per axis, an empirical noise-to-signal ratio taken from the previous
identification, shrinks just those directions: a noise-free window is solved exactly, a
window of noise alone (free motion) shrinks to nearly zero force. ``ridge_scale`` = 0.03 was
chosen on seed 1 of both the offline recording and the closed-loop lab; on seed 0 of the
recording it takes NIMA's error in motion with contact from 0.101 N to 0.040 N against the
true force, and the share of windows choosing N > 1 from 21 % to 49 %.
**Sufficient statistics.** Gram matrix Σφφᵀ, Σφf and Σf² per axis, updated by the newest
sample and down-dated by the oldest: an update costs O(p²), p = 15. The order-N problem is the
leading 3N×3N block of the N = 5 one. To bound rounding drift the statistics are rebuilt from
the stored rows once per window length of updates (amortised O(p²) as well).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from shared.nima.features import MAX_ORDER, N_AXES, N_FEATURES, N_QUANTITIES

if TYPE_CHECKING:
    from shared.nima.window import IdentifyConfig

class SufficientStats:
    """Σφφᵀ, Σφf, Σf², n per axis for the N = 5 features; lower orders are leading blocks."""

    def __init__(self) -> None:
        self.gram = np.zeros((N_AXES, N_FEATURES, N_FEATURES))
        self.cross = np.zeros((N_AXES, N_FEATURES))
        self.ff = np.zeros(N_AXES)
        self.n = 0

    @staticmethod
    def batch_terms(phi: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Summed contribution of samples phi (m, 3, 15), f (m, 3) (compiled:
        ``shared.nima.kernels.window.batch_terms``)."""
        from shared.nima.kernels.window import batch_terms

        gram, cross, ff = np.empty((N_AXES, N_FEATURES, N_FEATURES)), np.empty((N_AXES, N_FEATURES)), np.empty(N_AXES)
        batch_terms(np.ascontiguousarray(phi, dtype=float), np.ascontiguousarray(f, dtype=float), gram, cross, ff)
        return gram, cross, ff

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


def solve_all_orders(stats: SufficientStats, config: IdentifyConfig, ridge: np.ndarray | float = 0.0) -> np.ndarray:
    """Least-squares m for every axis and order at once: (…, 3 axes, 5 orders, 15), zero-padded.

    The normal equations are equilibrated to a unit diagonal and factored once per axis by
    Cholesky with a tiny shift ``config.jitter``; the leading 3N×3N block of that factor is the
    factor of the order-N problem, so one factorisation serves all five orders. Iterative
    refinement against the unshifted equations then removes most of the shift's bias
    wherever the problem is determined (iterated Tikhonov), and leaves directions the window
    did not excite near zero. Always finite; exactly zero without excitation. Compiled
    (``shared.nima.kernels.window.solve_orders``).

    ``ridge`` (per axis, broadcastable to the leading dimensions and the axis) adds λ·I to the
    equilibrated normal equations: ridge regression on unit-norm features.

    ``stats`` may be stacked (``SufficientStats.stack``): leading dimensions are solved together,
    with one shift for all.
    """
    from shared.nima.kernels.window import solve_orders

    gram = np.asarray(stats.gram, dtype=float)
    lead = gram.shape[:-3]
    gram = np.ascontiguousarray(gram.reshape((-1, N_AXES, N_FEATURES, N_FEATURES)))
    cross = np.ascontiguousarray(np.asarray(stats.cross, dtype=float).reshape((-1, N_AXES, N_FEATURES)))
    n = np.broadcast_to(np.asarray(stats.n, dtype=float), lead).reshape(-1).copy()
    lam = np.broadcast_to(np.asarray(ridge, dtype=float), lead + (N_AXES,)).reshape((-1, N_AXES)).copy()
    params = np.empty((len(gram), N_AXES, MAX_ORDER, N_FEATURES))
    solve_orders(gram, cross, n, lam, float(config.motion_floor), float(config.jitter), int(config.refinements),
                 N_QUANTITIES, params)
    return params.reshape(lead + (N_AXES, MAX_ORDER, N_FEATURES))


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
    Returns (low, high), each (3 axes, 5 orders). Compiled
    (``shared.nima.kernels.window.polynomial_bounds``).
    """
    from shared.nima.kernels.window import polynomial_bounds

    grid = _GRIDS.get(points)
    if grid is None:
        grid = _GRIDS.setdefault(points, np.linspace(0.0, 1.0, points))
    low, high = np.empty((N_AXES, MAX_ORDER)), np.empty((N_AXES, MAX_ORDER))
    polynomial_bounds(np.ascontiguousarray(params, dtype=float), np.ascontiguousarray(lo, dtype=float),
                      np.ascontiguousarray(hi, dtype=float), grid, N_QUANTITIES, low, high)
    return low, high
