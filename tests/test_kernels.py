"""The compiled kernels (shared/nima/kernels.py) against the numpy they replace, and the
compilation helper (shared/jit.py) where nothing can be cached."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from shared.jit import kernel
from shared.nima.kernels import accumulate_band, envelope_solve, law_force
from shared.nima.memory import _COUPLING_SCALE_M2, _VELOCITY_SCALE_M_S, MemoryConfig, MemoryIdentifier, law_force_batch, lateral_gate, place_gate, axis_force, coupling_stiffness, cross_force
from tests.test_memory import press

N_AXES = 3


def band_statistics(u, du, force, weights, u0, spacing, knots, damping):
    """The batch's Gram matrix and cross vector per axis the way numpy built them before the
    kernel: each axis' design rows on the full width, weighted, multiplied."""
    width = (2 * knots if damping else knots) + 2 * N_AXES
    gram = np.zeros((N_AXES, width, width))
    cross = np.zeros((N_AXES, width))
    for i in range(N_AXES):
        x = np.clip((u[:, i] - u0) / spacing, 0.0, knots - 1 - 1e-9)
        k = np.floor(x).astype(int)
        frac = x - k
        rows = np.zeros((len(u), width))
        idx = np.arange(len(u))
        rows[idx, k] = 1.0 - frac
        rows[idx, k + 1] = frac
        if damping:
            rows[:, knots:2 * knots] = -rows[:, :knots] * (du[:, i, None] / _VELOCITY_SCALE_M_S)
        tail = width - 2 * N_AXES
        rows[:, tail:tail + N_AXES] = (u[:, i, None] * u) / _COUPLING_SCALE_M2
        rows[:, tail + N_AXES:] = u / 1e-3
        rows[:, tail + i] = rows[:, tail + N_AXES + i] = 0.0
        wr = rows * weights[:, None]
        gram[i] = wr.T @ rows
        cross[i] = wr.T @ force[:, i]
    return gram, cross


@pytest.mark.parametrize("damping", [True, False])
def test_accumulate_band_is_the_weighted_design_products(damping: bool) -> None:
    rng = np.random.default_rng(3)
    knots, spacing = 51, 1e-3
    u0 = -(knots // 2) * spacing
    width = (2 * knots if damping else knots) + 2 * N_AXES
    gram = rng.normal(size=(N_AXES, width, width))
    cross = rng.normal(size=(N_AXES, width))
    start_gram, start_cross = gram.copy(), cross.copy()
    for n, span in ((20, 0.004), (1, 0.002), (300, 0.06)):  # the last one beyond both ends of the knots
        u = rng.uniform(-span, span, (n, N_AXES))
        du = rng.normal(0.0, 0.02, (n, N_AXES))
        force = rng.normal(0.0, 2.0, (n, N_AXES))
        weights = np.exp(-rng.uniform(0.0, 0.01, n) / 5.0)
        decay = 0.99
        want_gram, want_cross = band_statistics(u, du, force, weights, u0, spacing, knots, damping)
        want_gram += decay * start_gram
        want_cross += decay * start_cross
        gram[:], cross[:] = start_gram, start_cross
        accumulate_band(gram, cross, u, du, force, weights, decay, u0, spacing, knots, damping,
                        _VELOCITY_SCALE_M_S, _COUPLING_SCALE_M2, 1e-3)
        scale = np.abs(want_gram).max()
        assert np.abs(gram - want_gram).max() <= 1e-12 * scale
        assert np.abs(cross - want_cross).max() <= 1e-12 * np.abs(want_cross).max()


def test_accumulate_band_of_no_samples_only_forgets() -> None:
    gram, cross = np.ones((N_AXES, 108, 108)), np.ones((N_AXES, 108))
    empty = np.zeros((0, N_AXES))
    accumulate_band(gram, cross, empty, empty, empty, np.zeros(0), 0.5, -0.025, 1e-3, 51, True, 0.01, 1e-6, 1e-3)
    assert np.all(gram == 0.5) and np.all(cross == 0.5)


def per_row_law_force(law, pos, vel):
    """The leader's arithmetic (``axis_force``, the couplings and both gates), row by row."""
    out = np.zeros_like(pos)
    for r, (p, v) in enumerate(zip(pos, vel)):
        u = [p[i] - law.anchor_m[i] for i in range(N_AXES)]
        g = [axis_force(axis, u[i], v[i], coupling_stiffness(axis, u), cross_force(axis, u)) for i, axis in enumerate(law.axes)]
        normal = law.normal_axis
        gate = lateral_gate(law, g[normal]) * place_gate(law, u) if normal >= 0 else 1.0
        out[r] = [g[i] if i == normal else gate * g[i] for i in range(N_AXES)]
    return out


def test_law_force_is_the_per_row_law_with_its_gates() -> None:
    t, kin, force = press(np.array([0.003, 0.005]))
    lateral = 0.3 * force[:, 2] * np.sin(np.arange(len(t)) / 90.0)  # a drag while pressing
    force = force.copy()
    force[:, 0] = lateral
    kin = kin.copy()
    kin[:, 0, 0] = 0.002 * np.sin(np.arange(len(t)) / 90.0)
    ident = MemoryIdentifier()
    ident.add_batch(t[:800], kin[:800], force[:800])  # still pressing: the lateral axes too
    law = ident.law()
    assert law.in_contact and law.normal_axis == 2
    rng = np.random.default_rng(5)
    pos = np.asarray(law.anchor_m) + rng.uniform(-0.02, 0.02, (400, N_AXES))  # inside and far outside the knots
    vel = rng.normal(0.0, 0.03, (400, N_AXES))
    got = law_force_batch(law, pos, vel)
    want = per_row_law_force(law, pos, vel)
    assert np.abs(got - want).max() <= 1e-12 * max(np.abs(want).max(), 1.0)
    assert np.any(got[:, 0] != 0.0) and np.any(got[:, 0] == 0.0)  # the gates both open and close


def test_law_force_batch_refuses_mismatched_rows() -> None:
    ident = MemoryIdentifier()
    with pytest.raises(ValueError, match="3 positions and 2 velocities"):
        law_force_batch(ident.law(), np.zeros((3, 3)), np.zeros((2, 3)))
    assert law_force.__name__ == "law_force"


def arrowhead(rng, n_band: int, bandwidth: int, border: int) -> np.ndarray:
    """A symmetric positive definite matrix, banded but for ``border`` dense rows last."""
    n = n_band + border
    m = np.zeros((n, n))
    for i in range(n_band):
        for j in range(max(0, i - bandwidth), i + 1):
            m[i, j] = rng.normal()
    m[n_band:, :] = rng.normal(size=(border, n))
    a = m @ m.T + n * np.eye(n)
    a[:n_band, :n_band][np.abs(np.subtract.outer(np.arange(n_band), np.arange(n_band))) > 2 * bandwidth] = 0.0
    return a


@pytest.mark.parametrize("border", [0, 6])
def test_envelope_solve_is_the_dense_solve(border: int) -> None:
    rng = np.random.default_rng(11)
    a = arrowhead(rng, 102, 2, border)
    n = len(a)
    b = rng.normal(size=n)
    perm = rng.permutation(n)  # the matrix's rows scattered, the order that bands them given
    scattered = np.empty_like(a)
    scattered[np.ix_(perm, perm)] = a
    rhs = np.empty(n)
    rhs[perm] = b
    x = np.zeros(n)
    assert envelope_solve(scattered, rhs, perm.astype(np.int64), x)
    assert np.allclose(x, np.linalg.solve(scattered, rhs), rtol=1e-10, atol=1e-12)


def test_envelope_solve_refuses_an_indefinite_matrix_and_leaves_x() -> None:
    a = np.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3 and −1
    x = np.full(2, 7.0)
    assert not envelope_solve(a, np.ones(2), np.arange(2, dtype=np.int64), x)
    assert np.all(x == 7.0)


def test_the_laws_solve_matches_the_dense_solve_on_a_press() -> None:
    t, kin, force = press(np.array([0.002, 0.004, 0.006]))
    ident = MemoryIdentifier(MemoryConfig(solve_every_s=0.0))
    ident.add_batch(t[:-100], kin[:-100], force[:-100])
    gram = ident._gram[2] + ident._penalty
    for order in (ident._band_order, ident._arrow_order):
        x = np.zeros(len(gram))
        assert envelope_solve(gram, ident._cross[2], order, x)
        dense = np.linalg.solve(gram[np.ix_(order, order)], ident._cross[2, order])
        assert np.allclose(x[order], dense, rtol=1e-8, atol=1e-10 * np.abs(dense).max())


def test_a_kernel_with_nowhere_to_cache_is_compiled_in_the_process() -> None:
    namespace: dict = {}
    exec("def add_one(x):\n    return x + 1.0\n", namespace)  # no source file: numba has no cache location
    compiled = kernel("float64(float64)")(namespace["add_one"])
    assert compiled(1.5) == 2.5
    assert math.isfinite(compiled(0.0))


def test_the_kernels_import_in_a_fresh_process_with_an_unwritable_user_cache(tmp_path) -> None:
    """The cache beside the source is used when it can be written; the user-wide one is
    never needed for that, so an unwritable one changes nothing."""
    blocked = tmp_path / "not-a-dir"
    blocked.write_text("a file where the cache folder would be")
    code = "import shared.nima.kernels as k, numpy as np; x = np.zeros(1); print(k.envelope_solve(np.eye(1), np.ones(1), np.zeros(1, np.int64), x), x[0])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={"NUMBA_CACHE_DIR": str(blocked / "cache"), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "1.0"]
