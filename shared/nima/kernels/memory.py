"""The long-memory layer's hot loops, compiled (``shared.jit``).

``accumulate_band``: a batch's forgetting least-squares statistics, one axis after another
(``MemoryIdentifier._accumulate``). A sample's design row has ten non-zero entries (the two
knots around it, their damping, the coupling and cross terms), so the batch's Gram matrix is
the sum of ten-by-ten outer products placed on the columns the batch touches: the kernel
forms exactly those, where numpy built each axis' rows, multiplied them and added their
blocks back in thirty calls.

``law_force``: the law's force at many positions and velocities (``law_force_batch``), row by
row the same arithmetic as ``axis_force`` and the gates, on the flat knot arrays of
``memory._PackedLaw``.

Both kernels are compiled when this module is imported.
"""

from __future__ import annotations

import math

import numpy as np

from shared.jit import kernel

_F = "float64"
_A1, _A2, _A3 = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]"
_I1 = "int64[::1]"


@kernel(f"void({_A3}, {_A2}, {_A2}, {_A2}, {_A2}, {_A1}, {_F}, {_F}, {_F}, int64, boolean, {_F}, {_F}, {_F})")
def accumulate_band(gram, cross, u, du, force, weights, decay, u0, spacing, knots, damping,
                    velocity_scale, coupling_scale, cross_scale):
    """gram (3, w, w), cross (3, w) ← decay · them + this batch's weighted statistics.

    u (n, 3) the indentation [m], du (n, 3) the velocity [m/s], force (n, 3), weights (n,) each
    sample's forgetting weight; the design's columns: ``knots`` stiffness knots from ``u0``
    ``spacing`` apart, (with ``damping``) as many damping knots, then the coupling (u_i·u_j per
    ``coupling_scale``) and the cross terms (u_j per ``cross_scale``) of the three axes."""
    n_axes, width = gram.shape[0], gram.shape[1]
    gram *= decay
    cross *= decay
    n = u.shape[0]
    if n == 0:
        return
    tail = width - 2 * n_axes
    top = knots - 1 - 1e-9
    cols = np.empty(10, np.int64)
    vals = np.empty(10)
    for i in range(n_axes):
        # the knots the batch falls between: the batch's block of the design
        lo = knots
        hi = 0
        for s in range(n):
            x = min(max((u[s, i] - u0) / spacing, 0.0), top)
            k = int(math.floor(x))
            lo = min(lo, k)
            hi = max(hi, k)
        n_knots = hi + 2 - lo
        local = 2 * n_knots + 2 * n_axes if damping else n_knots + 2 * n_axes
        g = np.zeros((local, local))
        c = np.zeros(local)
        for s in range(n):
            x = min(max((u[s, i] - u0) / spacing, 0.0), top)
            k = int(math.floor(x))
            frac = x - k
            m = 0
            cols[m] = k - lo
            vals[m] = 1.0 - frac
            m += 1
            cols[m] = k - lo + 1
            vals[m] = frac
            m += 1
            if damping:
                v = du[s, i] / velocity_scale
                cols[m] = n_knots + k - lo
                vals[m] = -(1.0 - frac) * v
                m += 1
                cols[m] = n_knots + k - lo + 1
                vals[m] = -frac * v
                m += 1
            at = local - 2 * n_axes
            for j in range(n_axes):
                if j != i:
                    cols[m] = at + j
                    vals[m] = (u[s, i] * u[s, j]) / coupling_scale
                    m += 1
            for j in range(n_axes):
                if j != i:
                    cols[m] = at + n_axes + j
                    vals[m] = u[s, j] / cross_scale
                    m += 1
            w = weights[s]
            f = force[s, i]
            for a in range(m):
                wa = vals[a] * w
                c[cols[a]] += wa * f
                for b in range(m):
                    g[cols[a], cols[b]] += wa * vals[b]
        # the local block's columns in the full design
        where = np.empty(local, np.int64)
        for q in range(n_knots):
            where[q] = lo + q
            if damping:
                where[n_knots + q] = knots + lo + q
        for q in range(2 * n_axes):
            where[local - 2 * n_axes + q] = tail + q
        for a in range(local):
            cross[i, where[a]] += c[a]
            for b in range(local):
                gram[i, where[a], where[b]] += g[a, b]


@kernel(f"void({_A2}, {_A2}, {_A1}, {_A1}, {_A1}, {_I1}, {_I1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A2}, {_A2}, "
        f"{_A1}, {_A1}, {_A1}, int64, {_F}, {_F}, {_A1}, {_F}, {_A2})")
def law_force(pos, vel, anchor, first, spacing, last_segment, start, values, steps, damping, damping_steps,
              coupling, cross, max_stiffness, force_lo, force_hi, normal, normal_sign, contact_n,
              last_knot, place_m, out):
    """out (n, 3) ← the law's force at positions pos (n, 3) [m] and velocities vel (n, 3) [m/s];
    the arguments are ``memory._PackedLaw``'s arrays (``first``: each axis' first knot, where
    the lateral place gate also starts) and the law's gates (``normal`` −1: none)."""
    n_axes = anchor.shape[0]
    u = np.empty(n_axes)
    g = np.empty(n_axes)
    for s in range(pos.shape[0]):
        for i in range(n_axes):
            u[i] = pos[s, i] - anchor[i]
        for i in range(n_axes):
            x = (u[i] - first[i]) / spacing[i]
            k = min(max(int(math.floor(x)), 0), last_segment[i])
            frac = x - k
            at = k + start[i]
            stiffness = values[at] + frac * steps[at]
            fb = min(max(frac, 0.0), 1.0)
            b = damping[at] + fb * damping_steps[at]
            kc = coupling[i, 0] * u[0] + coupling[i, 1] * u[1] + coupling[i, 2] * u[2]
            kx = cross[i, 0] * u[0] + cross[i, 1] * u[1] + cross[i, 2] * u[2]
            c = min(max(kc, -max_stiffness[i]), 0.0)
            g[i] = min(max(stiffness - b * vel[s, i] + c * u[i] + kx, force_lo[i]), force_hi[i])
        if normal >= 0:
            gate = min(max(normal_sign * g[normal] / contact_n, 0.0), 1.0)
            for j in range(n_axes):
                if j != normal:
                    outside = max(max(first[j] - u[j], u[j] - last_knot[j]), 0.0)
                    gate = gate * max(1.0 - outside / place_m, 0.0)
            for j in range(n_axes):
                if j != normal:
                    g[j] *= gate
        for i in range(n_axes):
            out[s, i] = g[i]


@kernel(f"boolean({_A2}, {_A1}, {_I1}, {_A1})")
def envelope_solve(a, b, order, x):
    """x ← a⁻¹ b for a symmetric positive definite ``a`` whose rows, taken in ``order``, are
    zero left of a short envelope (a banded matrix with a few dense rows last, say): Cholesky
    on the envelope only, which its factor never leaves. False (x untouched) when a pivot is
    not positive: the matrix is not positive definite to working precision."""
    n = order.shape[0]
    lower = np.zeros((n, n))
    first = np.empty(n, np.int64)
    for i in range(n):
        first[i] = i
        row = order[i]
        for j in range(i):
            if a[row, order[j]] != 0.0:
                first[i] = j
                break
    for i in range(n):
        row = order[i]
        for j in range(first[i], i + 1):
            s = a[row, order[j]]
            for k in range(max(first[i], first[j]), j):
                s -= lower[i, k] * lower[j, k]
            if j < i:
                lower[i, j] = s / lower[j, j]
            elif s > 0.0:
                lower[i, i] = math.sqrt(s)
            else:
                return False
    y = np.empty(n)
    for i in range(n):  # L y = b (in order)
        s = b[order[i]]
        for k in range(first[i], i):
            s -= lower[i, k] * y[k]
        y[i] = s / lower[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ z = y, column by column of L
        y[i] /= lower[i, i]
        zi = y[i]
        for k in range(first[i], i):
            y[k] -= lower[i, k] * zi
    for i in range(n):
        x[order[i]] = y[i]
    return True
