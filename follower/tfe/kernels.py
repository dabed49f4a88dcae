"""The temporal TFE's per-sample features, compiled (``shared.jit``): ``TemporalFeatures.push``'s
arithmetic on its state arrays, in the order the plain-float code did it, so the features are
the same bit for bit. The history's window means (a matrix product) stay numpy's."""

from __future__ import annotations

import math

import numpy as np

from shared.jit import kernel

_A1, _A2, _I1, _I2 = "float64[::1]", "float64[:, ::1]", "int64[::1]", "int64[:, ::1]"


@kernel(f"void({_A1}, {_A1}, {_A1}, {_A1}, {_A2}, {_I2}, {_A1}, {_A2}, {_A1}, {_A1}, {_I1}, boolean, {_A1}, {_A1}, int64)")
def push_sample(raw, quat, vel, pos, ring, tap_index, taps, plays, widths, last_pos, head, vector, rot, out, plays_at):
    """One sensor sample into the features' state; writes the sample's part of ``out`` (force,
    velocity in the sensor frame, gravity's direction, position), the plays' part from
    ``plays_at`` on, the rotation (world ← sensor, row by row) into ``rot``, and into ``taps``
    the running sums at the history's taps followed by the current force (the history is
    ``M · taps``, left to the caller). ``head`` [0]: the ring's newest row, −1 before the first
    sample."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    r00, r01, r02 = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)
    r10, r11, r12 = 2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)
    r20, r21, r22 = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
    rot[0], rot[1], rot[2], rot[3], rot[4], rot[5], rot[6], rot[7], rot[8] = r00, r01, r02, r10, r11, r12, r20, r21, r22
    f0, f1, f2 = raw[0], raw[1], raw[2]
    v0, v1, v2 = vel[0], vel[1], vel[2]
    p0, p1, p2 = pos[0], pos[1], pos[2]
    u0, u1, u2 = r00 * v0 + r10 * v1 + r20 * v2, r01 * v0 + r11 * v1 + r21 * v2, r02 * v0 + r12 * v1 + r22 * v2
    out[0], out[1], out[2], out[3], out[4], out[5] = f0, f1, f2, u0, u1, u2
    out[6], out[7], out[8], out[9], out[10], out[11] = -r20, -r21, -r22, p0, p1, p2
    depth = ring.shape[0]
    if head[0] < 0:  # the first sample: a history of it held still, j samples back in row −j
        for j in range(depth):
            row = (depth - j) % depth
            back = float(1 - j)
            ring[row, 0], ring[row, 1], ring[row, 2] = back * f0, back * f1, back * f2
            ring[row, 3], ring[row, 4], ring[row, 5] = back * u0, back * u1, back * u2
        head[0] = 0
        last_pos[0], last_pos[1], last_pos[2] = p0, p1, p2
    else:
        new = (head[0] + 1) % depth
        old = head[0]
        ring[new, 0], ring[new, 1], ring[new, 2] = ring[old, 0] + f0, ring[old, 1] + f1, ring[old, 2] + f2
        ring[new, 3], ring[new, 4], ring[new, 5] = ring[old, 3] + u0, ring[old, 4] + u1, ring[old, 5] + u2
        head[0] = new
    index = tap_index[head[0]]
    for i in range(index.shape[0]):
        taps[i] = ring[index[i] // 6, index[i] % 6]
    n = taps.shape[0]
    taps[n - 3], taps[n - 2], taps[n - 1] = f0, f1, f2
    # the tip's displacement since the last sample, in the sensor frame (Rᵀ Δp)
    d0, d1, d2 = p0 - last_pos[0], p1 - last_pos[1], p2 - last_pos[2]
    last_pos[0], last_pos[1], last_pos[2] = p0, p1, p2
    s0, s1, s2 = r00 * d0 + r10 * d1 + r20 * d2, r01 * d0 + r11 * d1 + r21 * d2, r02 * d0 + r12 * d1 + r22 * d2
    k = widths.shape[0]
    for i in range(k):
        width = widths[i]
        a0, a1, a2 = plays[i, 0] + s0, plays[i, 1] + s1, plays[i, 2] + s2
        if vector:  # one play in the plane across the shaft: its length saturates at the width
            length = math.sqrt(a0 * a0 + a1 * a1)
            if length > width:
                a0, a1 = a0 * (width / length), a1 * (width / length)
        else:
            a0 = width if a0 > width else (-width if a0 < -width else a0)
            a1 = width if a1 > width else (-width if a1 < -width else a1)
        a2 = width if a2 > width else (-width if a2 < -width else a2)
        plays[i, 0], plays[i, 1], plays[i, 2] = a0, a1, a2
        out[plays_at + i] = a0 / width
        out[plays_at + k + i] = a1 / width
        out[plays_at + 2 * k + i] = a2 / width


@kernel("void(float64[::1], float64[:, ::1], float64[::1], float64[:, :, :, ::1], float64[:, ::1], float64[:, ::1], "
        "float64[::1], float64[:, ::1], float64[:, ::1], float64[::1])")
def forward(x, first_t, first_b, hidden_t, hidden_b, last_t, last_b, skip_t, h, out):
    """out ← the network at x: ReLU(W₀x + b₀), then each hidden layer ReLU(W h + b) with W
    block-diagonal (``hidden_t`` (layers, members, width, width), each block transposed), then
    W_last h + b_last + S x. Every matrix comes transposed, so that each input's column is
    added across the outputs in one contiguous pass. ``h`` (2, hidden): scratch."""
    n_in, n_h = first_t.shape[0], first_t.shape[1]
    a = h[0]
    for i in range(n_h):
        a[i] = first_b[i]
    for j in range(n_in):
        xj = x[j]
        row = first_t[j]
        for i in range(n_h):
            a[i] += row[i] * xj
    for i in range(n_h):
        if a[i] < 0.0:
            a[i] = 0.0
    layers, members, width = hidden_t.shape[0], hidden_t.shape[1], hidden_t.shape[2]
    for layer in range(layers):
        src, dst = h[layer % 2], h[(layer + 1) % 2]
        for i in range(n_h):
            dst[i] = hidden_b[layer, i]
        for member in range(members):
            at = member * width
            for j in range(width):
                s = src[at + j]
                row = hidden_t[layer, member, j]
                for i in range(width):
                    dst[at + i] += row[i] * s
        for i in range(n_h):
            if dst[i] < 0.0:
                dst[i] = 0.0
    src = h[layers % 2]
    n_out = out.shape[0]
    for i in range(n_out):
        out[i] = last_b[i]
    for j in range(n_h):
        s = src[j]
        for i in range(n_out):
            out[i] += last_t[j, i] * s
    for j in range(n_in):
        s = x[j]
        for i in range(n_out):
            out[i] += skip_t[j, i] * s
