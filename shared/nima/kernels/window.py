"""The window's hot loops, compiled (``shared.jit``).

``solve_orders``: ``least_squares.solve_all_orders`` for a stack of statistics, every axis and
order: the equilibrated normal equations, one shifted Cholesky factor per axis whose leading
blocks serve the lower orders, and refinement against the unshifted equations. Triangular
solves with the factor, where numpy multiplied by its inverse.

``polynomial_bounds``: ``least_squares.polynomial_ranges``, each quantity's polynomial sampled on
the grid over its support, by Horner's rule.

``window_pass``: one pass over the window's rows for ``Identifier.support`` and
``Identifier._with_offset``: the motion's and the residual force's box, and the statistics of
f − offset over the window and over its holdout.
"""

from __future__ import annotations

import math

import numpy as np

from shared.jit import kernel

_A1, _A2, _A3, _A4 = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]", "float64[:, :, :, ::1]"


def _cholesky(a, shift, lower) -> bool:
    """lower ← the Cholesky factor of a + shift·I; False when a pivot is zero or negative."""
    n = a.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j] + (shift if i == j else 0.0)
            for k in range(j):
                s -= lower[i, k] * lower[j, k]
            if i > j:
                lower[i, j] = s / lower[j, j]
            elif s <= 0.0:
                return False
            else:  # NaN goes on, as in LAPACK's factor: its parameters are zeroed at the end
                lower[i, i] = math.sqrt(s)
    return True


def _approx_solve(lower, r, k, out) -> None:
    """out[:k] ← (L Lᵀ)⁻¹ r[:k] with the leading k×k block of L; out[k:] ← 0."""
    n = lower.shape[0]
    for i in range(k):
        s = r[i]
        for j in range(i):
            s -= lower[i, j] * out[j]
        out[i] = s / lower[i, i]
    for i in range(k - 1, -1, -1):
        s = out[i]
        for j in range(i + 1, k):
            s -= lower[j, i] * out[j]
        out[i] = s / lower[i, i]
    for i in range(k, n):
        out[i] = 0.0


_cholesky_c = kernel(f"boolean({_A2}, float64, {_A2})")(_cholesky)
_approx_solve_c = kernel(f"void({_A2}, {_A1}, int64, {_A1})")(_approx_solve)


@kernel(f"void({_A4}, {_A3}, {_A1}, {_A2}, float64, float64, int64, int64, {_A4})")
def solve_orders(gram, cross, n, ridge, motion_floor, jitter, refinements, n_quantities, params):
    """params (b, axes, orders, p) ← the least-squares parameters of every order for the
    statistics gram (b, axes, p, p), cross (b, axes, p), n (b,) samples; ``ridge`` (b, axes) on
    the equilibrated equations. The order-N model uses the leading N·``n_quantities``
    features. One shift serves every system, as numpy factors the stack at once: it grows
    from ``jitter`` by 10³ until every system has a factor, and past 1 none is solved."""
    n_b, n_axes, p = gram.shape[0], gram.shape[1], gram.shape[2]
    n_orders = params.shape[2]
    d = np.zeros((n_b, n_axes, p))
    a_eq = np.zeros((n_b, n_axes, p, p))
    a = np.zeros((n_b, n_axes, p, p))
    for b in range(n_b):
        count = max(n[b], 1.0)
        for ax in range(n_axes):
            excited = np.zeros(p, np.bool_)
            for f in range(p):
                diag = gram[b, ax, f, f]
                base = gram[b, ax, f % n_quantities, f % n_quantities]
                excited[f] = math.sqrt(max(base, 0.0) / count) >= motion_floor and diag > 0.0
                d[b, ax, f] = 1.0 / math.sqrt(diag) if excited[f] else 0.0
            for i in range(p):
                for j in range(p):
                    a_eq[b, ax, i, j] = gram[b, ax, i, j] * d[b, ax, i] * d[b, ax, j]
                if excited[i]:
                    a_eq[b, ax, i, i] += ridge[b, ax]
                for j in range(p):
                    a[b, ax, i, j] = a_eq[b, ax, i, j]
                if not excited[i]:
                    a[b, ax, i, i] += 1.0
    lower = np.zeros((n_b, n_axes, p, p))
    shift = jitter
    while True:
        ok = True
        for b in range(n_b):
            for ax in range(n_axes):
                if not _cholesky_c(a[b, ax], shift, lower[b, ax]):
                    ok = False
                    break
            if not ok:
                break
        if ok:
            break
        if shift >= 1.0:
            params[:] = 0.0
            return
        shift *= 1e3
    rhs = np.empty(p)
    y = np.empty(p)
    step = np.empty(p)
    residual = np.empty(p)
    for b in range(n_b):
        for ax in range(n_axes):
            for o in range(n_orders):
                k = n_quantities * (o + 1)
                for f in range(p):
                    rhs[f] = cross[b, ax, f] * d[b, ax, f] if f < k else 0.0
                _approx_solve_c(lower[b, ax], rhs, k, y)
                for _ in range(refinements):
                    for i in range(k):
                        s = rhs[i]
                        for j in range(k):
                            s -= a_eq[b, ax, i, j] * y[j]
                        residual[i] = s
                    _approx_solve_c(lower[b, ax], residual, k, step)
                    for i in range(k):
                        y[i] += step[i]
                for f in range(p):
                    v = y[f] * d[b, ax, f] if f < k else 0.0
                    params[b, ax, o, f] = v if math.isfinite(v) else 0.0


@kernel(f"void({_A3}, {_A2}, {_A2}, {_A1}, int64, {_A2}, {_A2})")
def polynomial_bounds(params, lo, hi, grid, n_quantities, low, high):
    """low, high (axes, orders) ← the bounds of every axis' and order's separable polynomial
    params (axes, orders, p) over the box lo, hi (axes, quantities): per quantity, the least
    and the greatest of its polynomial on ``grid`` (0 … 1 across its side), summed."""
    n_axes, n_orders = params.shape[0], params.shape[1]
    max_power = params.shape[2] // n_quantities
    for ax in range(n_axes):
        for o in range(n_orders):
            low[ax, o] = 0.0
            high[ax, o] = 0.0
            for q in range(n_quantities):
                least = math.inf
                greatest = -math.inf
                for g in range(grid.shape[0]):
                    s = lo[ax, q] + grid[g] * (hi[ax, q] - lo[ax, q])
                    value = 0.0
                    power = 1.0
                    for k in range(max_power):
                        power *= s
                        value += params[ax, o, k * n_quantities + q] * power
                    least = min(least, value)
                    greatest = max(greatest, value)
                low[ax, o] += least
                high[ax, o] += greatest


@kernel(f"void({_A3}, {_A2}, {_A2}, {_A3}, int64, {_A1}, {_A2}, {_A2}, {_A1}, {_A1}, {_A2}, {_A1}, {_A2}, {_A1})")
def window_pass(motion, force, offset, phi, hold_first, reference, box_lo, box_hi, force_lo, force_hi,
                cross_window, ff_window, cross_hold, ff_hold):
    """Over the window's rows, oldest first: motion (n, quantities, axes), force and offset
    (n, axes), features phi (n, axes, p); the holdout is the rows from ``hold_first`` on.

    box_lo, box_hi (quantities, axes) ← the motion's range, the position's less ``reference``;
    force_lo, force_hi (axes,) ← the range of force − offset; cross_* (axes, p) −= Σ φ·offset
    and ff_* (axes,) −= Σ (2f − offset)·offset over the window's and the holdout's rows."""
    n, n_q, n_axes = motion.shape[0], motion.shape[1], motion.shape[2]
    p = phi.shape[2]
    for q in range(n_q):
        for ax in range(n_axes):
            box_lo[q, ax] = math.inf
            box_hi[q, ax] = -math.inf
    for ax in range(n_axes):
        force_lo[ax] = math.inf
        force_hi[ax] = -math.inf
    for m in range(n):
        for q in range(n_q):
            for ax in range(n_axes):
                v = motion[m, q, ax]
                box_lo[q, ax] = min(box_lo[q, ax], v)
                box_hi[q, ax] = max(box_hi[q, ax], v)
        for ax in range(n_axes):
            o = offset[m, ax]
            r = force[m, ax] - o
            force_lo[ax] = min(force_lo[ax], r)
            force_hi[ax] = max(force_hi[ax], r)
            e = (2.0 * force[m, ax] - o) * o
            ff_window[ax] -= e
            if m >= hold_first:
                ff_hold[ax] -= e
            for f in range(p):
                c = phi[m, ax, f] * o
                cross_window[ax, f] -= c
                if m >= hold_first:
                    cross_hold[ax, f] -= c
    for ax in range(n_axes):
        box_lo[0, ax] -= reference[ax]
        box_hi[0, ax] -= reference[ax]


@kernel(f"void({_A3}, {_A2}, {_A3}, {_A2}, {_A1})")
def batch_terms(phi, force, gram, cross, ff):
    """gram (axes, p, p), cross (axes, p), ff (axes,) ← Σφφᵀ, Σφf, Σf² over the samples phi
    (n, axes, p), force (n, axes)."""
    n, n_axes, p = phi.shape[0], phi.shape[1], phi.shape[2]
    gram[:] = 0.0
    cross[:] = 0.0
    ff[:] = 0.0
    for m in range(n):
        for ax in range(n_axes):
            f = force[m, ax]
            ff[ax] += f * f
            for i in range(p):
                v = phi[m, ax, i]
                cross[ax, i] += v * f
                for j in range(i + 1):
                    gram[ax, i, j] += v * phi[m, ax, j]
    for ax in range(n_axes):
        for i in range(p):
            for j in range(i):
                gram[ax, j, i] = gram[ax, i, j]


@kernel(f"void({_A3}, {_A1}, {_A1}, {_A3})")
def features(motion, reference, scale, phi):
    """phi (n, axes, orders · quantities) ← the augmented state of each sample's motion (n,
    quantities, axes), the position less ``reference``, each quantity divided by its ``scale``:
    u, u̇, ü, u², u̇², ü², … per axis."""
    n, n_q, n_axes = motion.shape[0], motion.shape[1], motion.shape[2]
    orders = phi.shape[2] // n_q
    for m in range(n):
        for ax in range(n_axes):
            for q in range(n_q):
                x = ((motion[m, q, ax] - reference[ax]) if q == 0 else motion[m, q, ax]) / scale[q]
                power = x
                phi[m, ax, q] = power
                for k in range(1, orders):
                    power = power * x
                    phi[m, ax, k * n_q + q] = power


@kernel(f"void({_A3}, {_A3}, {_A2}, {_A2}, {_A1}, {_A1}, {_A1}, {_A2})")
def window_force(bases, horner, lo, hi, inv_scale, force_lo, force_hi, out):
    """out (n, axes) ← the window's polynomial at each basis (n, quantities, axes): each
    quantity clamped into the support and scaled, Horner's rule on ``horner`` (axes,
    quantities, powers; highest first), the sum clamped into the force range. The arithmetic
    of ``model._window_force``, which the leader renders with."""
    n, n_q, n_axes = bases.shape[0], bases.shape[1], bases.shape[2]
    powers = horner.shape[2]
    for m in range(n):
        for i in range(n_axes):
            total = 0.0
            for j in range(n_q):
                x = min(max(bases[m, j, i], lo[i, j]), hi[i, j]) * inv_scale[j]
                acc = 0.0
                for k in range(powers):
                    acc = (acc + horner[i, j, k]) * x
                total += acc
            out[m, i] = min(max(total, force_lo[i]), force_hi[i])
