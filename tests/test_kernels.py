"""The compiled kernels (shared/nima/kernels/) against the numpy they replace, and the
compilation helper (shared/jit.py) where nothing can be cached."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from shared.jit import kernel
from shared.nima.kernels.memory import accumulate_band, envelope_solve, law_force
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
    code = "import shared.nima.kernels as k, numpy as np; x = np.zeros(1); print(k.memory.envelope_solve(np.eye(1), np.ones(1), np.zeros(1, np.int64), x), x[0])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={"NUMBA_CACHE_DIR": str(blocked / "cache"), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "1.0"]


# --------------------------------------------------------------------------- the window's kernels

from shared.motion import kinematics  # noqa: E402
from shared.nima import IdentifyConfig, SufficientStats, polynomial_ranges, solve_all_orders  # noqa: E402
from shared.nima.features import MAX_ORDER, N_FEATURES, N_QUANTITIES, augmented_state  # noqa: E402
from shared.nima.window import Identifier  # noqa: E402

_ORDER_MASK = np.arange(N_FEATURES)[None, :] < N_QUANTITIES * np.arange(1, MAX_ORDER + 1)[:, None]


def numpy_solve_all_orders(stats, config, ridge=0.0):
    """``solve_all_orders`` as numpy computed it before the kernel: the inverse of the shifted
    Cholesky factor, masked products per order."""
    n = np.maximum(np.asarray(stats.n, dtype=float), 1.0)
    n = n.reshape(n.shape + (1, 1))
    diag = np.einsum("...ii->...i", stats.gram)
    rms = np.sqrt(np.maximum(diag[..., :N_QUANTITIES], 0.0) / n)
    excited = np.concatenate([rms >= config.motion_floor] * MAX_ORDER, axis=-1) & (diag > 0)
    d = np.where(excited, 1.0 / np.sqrt(np.where(excited, diag, 1.0)), 0.0)
    eye = np.eye(N_FEATURES)
    lam = np.asarray(ridge, dtype=float)[..., None, None]
    a_eq = stats.gram * d[..., :, None] * d[..., None, :] + lam * np.where(excited, 1.0, 0.0)[..., None] * eye
    mask = _ORDER_MASK.T
    rhs = (stats.cross * d)[..., :, None] * mask
    a = a_eq + np.where(excited, 0.0, 1.0)[..., None] * eye
    shift = config.jitter
    while True:
        try:
            linv = np.linalg.inv(np.linalg.cholesky(a + shift * eye))
            break
        except np.linalg.LinAlgError:
            if shift >= 1.0:
                linv = np.zeros_like(a)
                break
            shift *= 1e3
    linv_t = np.swapaxes(linv, -1, -2)

    def approx_solve(r):
        return (linv_t @ ((linv @ r) * mask)) * mask

    y = approx_solve(rhs)
    for _ in range(config.refinements):
        y = y + approx_solve((rhs - a_eq @ y) * mask)
    params = np.swapaxes(y, -1, -2) * d[..., None, :]
    return np.where(np.isfinite(params), params, 0.0)


def numpy_polynomial_ranges(params, lo, hi, points=9):
    grid = np.linspace(0.0, 1.0, points)
    s = lo[:, :, None] + grid[None, None, :] * (hi - lo)[:, :, None]
    powers = np.cumprod(np.broadcast_to(s[..., None], s.shape + (MAX_ORDER,)), axis=-1)
    coeffs = params.reshape(N_AXES, MAX_ORDER, MAX_ORDER, N_QUANTITIES)
    values = np.einsum("aokq,aqgk->aoqg", coeffs, powers)
    return values.min(axis=-1).sum(axis=-1), values.max(axis=-1).sum(axis=-1)


@pytest.fixture(scope="module")
def windows():
    """Identifiers fed a simulated peg transfer up to several instants: free, pressing, held."""
    from follower.world import synthesize

    rec = synthesize(seed=0)
    kin = kinematics(rec.t_s, rec.pos_m, 30.0)
    out = []
    for stop_s in (0.9, 2.6, 3.3, 5.2, 7.9):
        stop = int(np.searchsorted(rec.t_s, stop_s))
        ident = Identifier(IdentifyConfig())
        ident.add_batch(rec.t_s[:stop], kin[:stop], rec.force_n[:stop])
        out.append(ident)
    return out


def close(got, want, rtol):
    return np.abs(got - want).max() <= rtol * max(np.abs(want).max(), 1e-300)


def test_solve_orders_is_the_masked_inverse_solve(windows) -> None:
    """The same models: on the window's rows their forces agree to well under a micronewton and
    their residuals to 1e-5. The parameters of the higher orders may differ more, in the
    directions a window of smooth motion hardly determines (u, u̇ and ü nearly collinear),
    where a triangular solve and a product with the inverse round differently."""
    from shared.nima import residual_sse

    config = IdentifyConfig()
    for ident in windows:
        stats = ident.stats
        _, phi, _ = ident.window_rows()
        both = SufficientStats.stack([stats, stats.minus(ident.holdout_stats)])
        for ridge in (0.0, np.array([0.01, 0.0, 0.03])):
            got, want = solve_all_orders(both, config, ridge), numpy_solve_all_orders(both, config, ridge)
            assert got.shape == want.shape == (2, N_AXES, MAX_ORDER, N_FEATURES)
            assert close(got[:, :, 0], want[:, :, 0], 1e-9)  # order 1: well determined
            force_got, force_want = np.einsum("mai,aoi->mao", phi, got[0]), np.einsum("mai,aoi->mao", phi, want[0])
            assert np.abs(force_got - force_want).max() <= 1e-6
            sse_got, sse_want = residual_sse(stats, got[0]), residual_sse(stats, want[0])
            assert np.all(np.abs(sse_got - sse_want) <= 1e-5 * np.maximum(sse_want, 1e-9))


def test_solve_orders_gives_zero_without_excitation_and_for_a_non_finite_system() -> None:
    config = IdentifyConfig()
    still = SufficientStats()
    still.gram[:] = 1e-30 * np.eye(N_FEATURES)  # a window that barely moved: below the motion floor
    still.n = 600
    assert np.all(solve_all_orders(still, config) == 0.0)
    broken = SufficientStats()
    broken.gram[:] = np.eye(N_FEATURES)
    broken.gram[1, 0, 0] = np.nan
    broken.cross[:] = 1.0
    broken.n = 600
    got = solve_all_orders(broken, config)
    assert np.all(np.isfinite(got)) and np.array_equal(got, numpy_solve_all_orders(broken, config))


def test_polynomial_bounds_are_the_sampled_ranges(windows) -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        params = rng.normal(size=(N_AXES, MAX_ORDER, N_FEATURES))
        lo = -rng.uniform(0.0, 3.0, (N_AXES, N_QUANTITIES))
        hi = rng.uniform(0.0, 3.0, (N_AXES, N_QUANTITIES))
        for got, want in zip(polynomial_ranges(params, lo, hi), numpy_polynomial_ranges(params, lo, hi)):
            assert close(got, want, 1e-13)


def test_batch_terms_and_features_are_numpys(windows) -> None:
    for ident in windows:
        _, phi, force = ident.window_rows()
        got = SufficientStats.batch_terms(phi, force)
        want = (np.matmul(np.swapaxes(phi, 0, 1).swapaxes(1, 2), np.swapaxes(phi, 0, 1)),
                np.einsum("mai,ma->ai", phi, force), np.einsum("ma,ma->a", force, force))
        for g, w in zip(got, want):
            assert close(g, w, 1e-13)
        assert np.array_equal(got[0], np.swapaxes(got[0], 1, 2))  # symmetric, exactly
        motion = ident.window_motion()
        basis = motion.copy()
        basis[:, 0, :] -= ident.reference_pos_m
        scaled = basis / np.asarray(ident.config.feature_scale)[:, None]
        assert np.array_equal(ident._features(motion), augmented_state(np.swapaxes(scaled, -1, -2), MAX_ORDER))


def test_the_window_pass_is_the_support_and_the_offset_statistics(windows) -> None:
    rng = np.random.default_rng(4)
    for ident in windows:
        t, phi, force = ident.window_rows()
        motion = ident.window_motion()
        offset = rng.normal(0.0, 0.3, force.shape)
        lo, hi, f_lo, f_hi = ident.support(offset)
        u_lo, u_hi = motion.min(axis=0), motion.max(axis=0)  # (quantities, axes)
        u_lo[0] -= ident.reference_pos_m
        u_hi[0] -= ident.reference_pos_m
        assert np.array_equal(lo, np.minimum(u_lo, 0.0).T) and np.array_equal(hi, np.maximum(u_hi, 0.0).T)
        assert np.array_equal(f_lo, np.minimum((force - offset).min(axis=0), 0.0))
        assert np.array_equal(f_hi, np.maximum((force - offset).max(axis=0), 0.0))
        window, hold, *_ = ident._window_pass(offset)
        first = ident._holdout_first
        for stats, adjusted, rows in ((ident.stats, window, slice(0, None)), (ident.holdout_stats, hold, slice(first, None))):
            o, f, p = offset[rows], force[rows], phi[rows]
            assert close(adjusted.cross, stats.cross - np.einsum("mai,ma->ai", p, o), 1e-12)
            assert close(adjusted.ff, np.maximum(stats.ff - np.einsum("ma,ma->a", 2.0 * f - o, o), 0.0), 1e-12)
            assert adjusted.gram is stats.gram and adjusted.n == stats.n
        unchanged = ident._window_pass(None)
        assert unchanged[0] is ident.stats and unchanged[1] is ident.holdout_stats


def test_the_kernels_are_ready_before_a_follower_identifies_its_first_window() -> None:
    """Building the follower's model stream (in the loop's process for the lab, in the
    identification process for the service) loads the compiled kernels: no window, and so no
    tick, waits for a compilation."""
    code = ("import sys; from follower.pipeline import FollowerPipeline, follower_config_for; "
            "from follower.tip_force import NominalCompensation; from follower.world import WorldConfig; "
            "assert 'shared.nima.kernels' not in sys.modules; "
            "FollowerPipeline(follower_config_for('nima'), NominalCompensation(0.8, WorldConfig().trocar)); "
            "assert 'shared.nima.kernels.window' in sys.modules and 'shared.nima.kernels.memory' in sys.modules; "
            "import shared.nima.kernels.window as w, shared.nima.kernels.memory as m; "
            "print(all(len(k.signatures) == 1 for k in (w.solve_orders, w.window_pass, m.accumulate_band, m.law_force)))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True"]
