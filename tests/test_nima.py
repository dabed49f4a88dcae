"""Identification and rendering math of the shared.nima package: known answers and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import protocol
from shared.motion import MotionDefinition
from shared.nima import (
    MAX_ORDER,
    N_FEATURES,
    AxisModel,
    ForceRenderer,
    Gate,
    IdentifyConfig,
    Identifier,
    ImpedanceModel,
    ReleaseDetector,
    RenderConfig,
    Selection,
    SufficientStats,
    augmented_state,
    block_diagonal_m,
    evaluate,
    limit_norm,
    limit_rate,
    polynomial_ranges,
    residual_sse,
    solve_all_orders,
    staleness_fade,
    velocity_gate,
)

RATE_HZ = 2000.0
SCALE = np.array([1e-3, 1e-2, 1e-1])


def excitation(rng: np.random.Generator, n: int) -> np.ndarray:
    """Scaled (u, u̇, ü) per axis, (n, 3 axes, 3 quantities): a rich random excitation."""
    return rng.uniform(-2.0, 2.0, size=(n, 3, 3))


def relative_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.max(np.abs(estimate - truth)) / np.max(np.abs(truth)))


# --------------------------------------------------------------------------- features


def test_augmented_state_follows_eq_15_ordering() -> None:
    s = np.array([2.0, 3.0, 5.0])
    assert augmented_state(s, 1).tolist() == [2, 3, 5]
    assert augmented_state(s, 3).tolist() == [2, 3, 5, 4, 9, 25, 8, 27, 125]


def test_block_diagonal_m_has_no_cross_talk() -> None:
    m = block_diagonal_m([np.ones(6), 2 * np.ones(6), 3 * np.ones(6)])
    assert m.shape == (3, 18)
    x = np.arange(18.0)
    assert m @ x == pytest.approx([x[:6].sum(), 2 * x[6:12].sum(), 3 * x[12:].sum()])
    with pytest.raises(ValueError):
        block_diagonal_m([np.ones(3), np.ones(6), np.ones(6)])


# --------------------------------------------------------------------------- solving


@settings(max_examples=40, deadline=None)
@given(order=st.integers(1, MAX_ORDER), seed=st.integers(0, 2**32 - 1))
def test_noise_free_parameters_are_recovered(order: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    scaled = excitation(rng, 600)
    truth = rng.normal(size=(3, 3 * order)) * rng.uniform(0.1, 10.0)
    phi = augmented_state(scaled, MAX_ORDER)
    force = np.einsum("nai,ai->na", phi[:, :, : 3 * order], truth)
    params = solve_all_orders(SufficientStats.from_rows(phi, force), IdentifyConfig())
    assert relative_error(params[:, order - 1, : 3 * order], truth) <= 1e-6
    # Every order at or above the true one fits exactly; its extra coefficients vanish.
    for higher in range(order + 1, MAX_ORDER + 1):
        assert np.max(np.abs(params[:, higher - 1, 3 * order :])) <= 1e-6 * np.max(np.abs(truth))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(order=st.integers(1, MAX_ORDER), seed=st.integers(0, 2**32 - 1))
def test_identifier_recovers_parameters_through_the_sliding_window(order: int, seed: int) -> None:
    """The real add/identify path: basis in SI, features scaled inside the identifier."""
    rng = np.random.default_rng(seed)
    n = 900  # > one window: samples are also removed
    scaled = excitation(rng, n)
    truth = rng.normal(size=(3, 3 * order))
    force = np.einsum("nai,ai->na", augmented_state(scaled, order), truth)
    idf = Identifier(IdentifyConfig(orders=(order,)), motion_def=MotionDefinition.INCREMENT)
    for k in range(n):
        idf.add(k / RATE_HZ, (scaled[k] * SCALE).T, force[k])
    model, _ = idf.identify()
    for i in range(3):
        assert model.axes[i].order == order
        assert relative_error(model.axes[i].params, truth[i]) <= 1e-6


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), spikes=st.booleans())
def test_sliding_statistics_match_a_refit_after_thousands_of_updates(seed: int, spikes: bool) -> None:
    rng = np.random.default_rng(seed)
    n = 4000
    scaled = excitation(rng, n)
    if spikes:  # rare large excursions are what rounding drift feeds on
        scaled[rng.integers(0, n, 40)] *= 5.0
    force = rng.normal(size=(n, 3)) * 3.0
    idf = Identifier(IdentifyConfig(), motion_def=MotionDefinition.INCREMENT)
    for k in range(n):
        idf.add(k / RATE_HZ, (scaled[k] * SCALE).T, force[k])
        if k in (1234, 2711, n - 1):
            _, phi, f = idf.window_rows()
            ref = SufficientStats.from_rows(phi, f)
            for mine, theirs in ((idf.stats.gram, ref.gram), (idf.stats.cross, ref.cross), (idf.stats.ff, ref.ff)):
                denom = float(np.max(np.abs(theirs.astype(float))))
                assert float(np.max(np.abs((mine - theirs).astype(float)))) <= 1e-9 * denom
            assert idf.stats.n == ref.n == int(round(0.3 * RATE_HZ))
            # The solve amplifies a 1e-9 difference by the window's condition number; what reaches
            # the leader must still agree to the precision parameters are recovered with.
            params_sliding = solve_all_orders(idf.stats, idf.config)
            params_refit = solve_all_orders(ref, idf.config)
            assert np.max(np.abs(params_sliding - params_refit)) <= 1e-6 * max(1.0, np.max(np.abs(params_refit)))


def test_holdout_statistics_cover_the_newest_samples() -> None:
    rng = np.random.default_rng(3)
    idf = Identifier(IdentifyConfig(holdout_s=0.05), motion_def=MotionDefinition.INCREMENT)
    for k in range(1500):
        idf.add(k / RATE_HZ, rng.normal(size=(3, 3)) * 1e-3, rng.normal(size=3))
    t, phi, f = idf.window_rows()
    newest = t > t[-1] - 0.05
    ref = SufficientStats.from_rows(phi[newest], f[newest])
    assert idf.holdout_stats.n == ref.n == 100
    assert np.allclose(idf.holdout_stats.gram.astype(float), ref.gram.astype(float), rtol=1e-12, atol=1e-12)


def test_window_without_motion_gives_zero_parameters_and_force() -> None:
    idf = Identifier(motion_def=MotionDefinition.INCREMENT)
    for k in range(800):  # force present (e.g. resting on tissue) but no motion at all
        idf.add(k / RATE_HZ, np.zeros((3, 3)), np.array([0.1, -0.2, 2.0]))
    model, _ = idf.identify()
    for axis in model.axes:
        assert np.all(axis.params == 0.0)
    assert np.all(evaluate(model, np.full((3, 3), 0.01)) == 0.0)


def test_all_zero_window_is_finite() -> None:
    params = solve_all_orders(SufficientStats(), IdentifyConfig())
    assert params.shape == (3, MAX_ORDER, N_FEATURES)
    assert np.all(params == 0.0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), active=st.lists(st.booleans(), min_size=3, max_size=3),
       duplicate=st.booleans(), tiny=st.booleans())
def test_rank_deficient_windows_give_finite_parameters(seed, active, duplicate, tiny) -> None:
    """Quantities missing, one quantity a copy of another, or motion at the resolution limit."""
    rng = np.random.default_rng(seed)
    scaled = excitation(rng, 600) * np.array(active, dtype=float)[None, None, :]
    if duplicate:
        scaled[:, :, 1] = scaled[:, :, 0]
    if tiny:
        scaled *= 1e-4
    force = rng.normal(size=(600, 3))
    params = solve_all_orders(SufficientStats.from_rows(augmented_state(scaled, MAX_ORDER), force), IdentifyConfig())
    assert np.all(np.isfinite(params))
    for q in range(3):
        if not active[q] and not (duplicate and q == 1):
            assert np.all(params[:, :, q::3] == 0.0)


def test_residual_sse_matches_direct_computation() -> None:
    rng = np.random.default_rng(5)
    phi = augmented_state(excitation(rng, 300), MAX_ORDER)
    f = rng.normal(size=(300, 3))
    stats = SufficientStats.from_rows(phi, f)
    params = rng.normal(size=(3, MAX_ORDER, N_FEATURES))
    direct = ((f[:, :, None] - np.einsum("nai,aoi->nao", phi, params)) ** 2).sum(axis=0)
    assert residual_sse(stats, params) == pytest.approx(direct, rel=1e-10)


# --------------------------------------------------------------------------- order selection


def _selection_run(true_order: int, selection: Selection, seed: int, noise_n: float = 0.02) -> np.ndarray:
    """Orders chosen on a smooth trajectory whose force is a polynomial of known order."""
    rng = np.random.default_rng(seed)
    n = 4000
    t = np.arange(n) / RATE_HZ
    u = 3e-3 * np.sin(2 * np.pi * 1.3 * t) + 1e-3 * np.sin(2 * np.pi * 3.1 * t + 1)
    ud = np.gradient(u, t)
    udd = np.gradient(ud, t)
    basis = np.stack([u, ud, udd], axis=1)  # (n, 3 q)
    coeffs = np.zeros(3 * MAX_ORDER)
    coeffs[0], coeffs[1] = 0.4, 0.1  # stiffness and damping
    if true_order >= 3:
        coeffs[6] = 0.05  # a cubic stiffening term
    force_axis = augmented_state(basis / SCALE, MAX_ORDER) @ coeffs
    motion = np.repeat(basis[:, :, None], 3, axis=2)
    idf = Identifier(IdentifyConfig(selection=selection), motion_def=MotionDefinition.INCREMENT)
    chosen = []
    for k in range(n):
        idf.add(t[k], motion[k], np.full(3, force_axis[k]) + rng.normal(0, noise_n, 3))
        if k > 700 and k % 20 == 0:
            chosen.append(idf.identify()[0].orders)
    return np.array(chosen)


@pytest.mark.parametrize("selection", list(Selection))
def test_selection_keeps_a_linear_tissue_linear(selection: Selection) -> None:
    chosen = _selection_run(1, selection, seed=1)
    assert np.mean(chosen == 1) >= 0.7
    assert np.mean(chosen == MAX_ORDER) <= 0.1


@pytest.mark.parametrize("selection", list(Selection))
def test_selection_finds_a_cubic_tissue_without_defaulting_to_five(selection: Selection) -> None:
    chosen = _selection_run(3, selection, seed=2)
    assert np.mean(chosen >= 3) >= 0.7
    assert np.mean(chosen == MAX_ORDER) <= 0.5


def test_orders_restricted_to_one_is_ima() -> None:
    rng = np.random.default_rng(0)
    idf = Identifier(IdentifyConfig(orders=(1,)), motion_def=MotionDefinition.INCREMENT)
    for k in range(700):
        idf.add(k / RATE_HZ, rng.normal(size=(3, 3)) * 1e-3, rng.normal(size=3))
    model, info = idf.identify()
    assert model.orders == (1, 1, 1)
    assert np.all(np.isinf(info["scores"][:, 1:]))


def test_polynomial_ranges_bound_the_model_on_its_box() -> None:
    rng = np.random.default_rng(4)
    params = rng.normal(size=(3, MAX_ORDER, N_FEATURES)) * (np.arange(N_FEATURES) < 3 * np.arange(1, 6)[:, None])
    lo, hi = -rng.uniform(0, 2, (3, 3)), rng.uniform(0, 2, (3, 3))
    r_lo, r_hi = polynomial_ranges(params, lo, hi, points=65)
    samples = lo[None] + rng.uniform(size=(5000, 3, 3)) * (hi - lo)[None]
    values = np.einsum("nai,aoi->nao", augmented_state(samples, MAX_ORDER), params)
    tol = 0.05 * (r_hi - r_lo) + 1e-9  # a grid bound: exact at the ends, near-exact inside
    assert np.all(values.min(axis=0) >= r_lo - tol)
    assert np.all(values.max(axis=0) <= r_hi + tol)


# --------------------------------------------------------------------------- the model and the wire


def _random_model(rng: np.random.Generator, magnitude: float = 1.0) -> ImpedanceModel:
    axes = []
    for _ in range(3):
        order = int(rng.integers(1, MAX_ORDER + 1))
        axes.append(AxisModel(order, rng.normal(size=3 * order) * magnitude, -rng.uniform(0, 1, 3) * SCALE * 5,
                              rng.uniform(0, 1, 3) * SCALE * 5, -float(rng.uniform(0, 5)), float(rng.uniform(0, 5)), 0.1))
    return ImpedanceModel(axes=tuple(axes), motion_def=MotionDefinition.CONTACT_ONSET)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_zero_motion_renders_exactly_zero_force(seed: int) -> None:
    model = _random_model(np.random.default_rng(seed), magnitude=1e6)
    assert np.all(evaluate(model, np.zeros((3, 3))) == 0.0)


def test_evaluate_matches_eq_14_inside_the_support() -> None:
    rng = np.random.default_rng(7)
    model = _random_model(rng)
    basis = np.zeros((3, 3))
    for i, axis in enumerate(model.axes):
        basis[:, i] = 0.5 * (axis.support_lo + axis.support_hi)
    expected = [np.clip(augmented_state(basis[:, i] / SCALE, a.order) @ a.params, a.force_lo_n, a.force_hi_n)
                for i, a in enumerate(model.axes)]
    assert evaluate(model, basis) == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_evaluate_clamps_the_basis_to_the_support() -> None:
    axis = AxisModel(5, np.array([1.0] * 15), np.zeros(3), np.array([1e-3, 1e-2, 1e-1]), 0.0, 100.0, 0.0)
    model = ImpedanceModel(axes=(axis, axis, axis))
    far = np.full((3, 3), 10.0)  # 10 m, 10 m/s, 10 m/s²: thousands of scale units
    # Clamped to (1, 1, 1) scaled: each of the 15 features is 1.
    assert evaluate(model, far) == pytest.approx([15.0, 15.0, 15.0])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), age=st.floats(0, 10), speed=st.floats(0, 1), held=st.booleans(),
       gate=st.sampled_from(list(Gate)))
def test_rendered_force_is_bounded_for_any_model_and_motion(seed, age, speed, held, gate) -> None:
    rng = np.random.default_rng(seed)
    cfg = RenderConfig(max_force_n=4.0, gate=gate)
    renderer = ForceRenderer(cfg)
    model = _random_model(rng, magnitude=1e6)
    prev = np.zeros(3)
    for k in range(200):
        basis = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-6, 3)  # inside and far outside support
        f = renderer.step(k * 1e-3, model, age + k * 1e-3, basis, speed, held)
        assert np.all(np.isfinite(f))
        assert np.linalg.norm(f) <= cfg.max_force_n + 1e-9
        step = np.linalg.norm(f - prev)
        assert step <= cfg.max_fall_n_s * 1e-3 + 1e-9
        if np.linalg.norm(f) > np.linalg.norm(prev):
            assert step <= cfg.max_rise_n_s * 1e-3 + 1e-9
        prev = f


def test_stale_parameters_fade_to_zero_without_a_step() -> None:
    cfg = RenderConfig(stale_s=0.1, fade_s=0.05)
    axis = AxisModel(1, np.array([1.0, 0.0, 0.0]), np.zeros(3), np.array([1.0, 1.0, 1.0]), 0.0, 10.0, 0.0)
    model = ImpedanceModel(axes=(axis, axis, axis))
    renderer = ForceRenderer(cfg)
    basis = np.zeros((3, 3))
    basis[0] = 2e-3  # u = 2 mm on every axis → 2 N per axis
    forces = [np.linalg.norm(renderer.step(k * 1e-3, model, k * 1e-3, basis, 0.01, True)) for k in range(300)]
    forces = np.array(forces)
    assert forces[90] == pytest.approx(2.0 * math.sqrt(3), rel=1e-6)
    assert np.all(forces[160:] == 0.0)
    assert np.max(np.abs(np.diff(forces[20:]))) < 0.2  # smooth: no single-tick step
    assert staleness_fade(float("inf"), 0.1, 0.05) == 0.0
    assert staleness_fade(float("nan"), 0.1, 0.05) == 0.0


def test_velocity_gate_is_smooth_and_zero_below_one_mm_per_s() -> None:
    speeds = np.linspace(0, 3e-3, 3001)
    gate = np.array([velocity_gate(v, 1e-3, 2e-3) for v in speeds])
    assert np.all(gate[speeds <= 1e-3] == 0.0)
    assert np.all(gate[speeds >= 2e-3] == 1.0)
    assert np.max(np.abs(np.diff(gate))) < 2e-3  # no step: 1 µm/s changes the gate by < 0.2 %
    assert np.all(np.diff(gate) >= 0)


def test_presence_gate_zeroes_force_within_a_tick_of_release() -> None:
    axis = AxisModel(1, np.array([1.0, 0.0, 0.0]), np.zeros(3), np.array([1.0, 1.0, 1.0]), 0.0, 10.0, 0.0)
    model = ImpedanceModel(axes=(axis, axis, axis))
    renderer = ForceRenderer(RenderConfig(gate=Gate.PRESENCE))
    basis = np.zeros((3, 3))
    basis[0] = 3e-3
    for k in range(200):  # held and still: the force is kept (the velocity gate would drop it)
        f = renderer.step(k * 1e-3, model, 0.0, basis, 0.0, True)
    assert np.linalg.norm(f) == pytest.approx(3 * math.sqrt(3))
    f = renderer.step(0.2, model, 0.0, basis, 0.0, False)
    assert np.linalg.norm(f) == 0.0


def test_limit_helpers() -> None:
    assert limit_norm(np.array([3.0, 4.0, 0.0]), 2.5) == pytest.approx([1.5, 2.0, 0.0])
    assert np.all(limit_norm(np.array([np.nan, 1.0, 0.0]), 2.5) == 0.0)
    assert np.all(limit_norm(np.array([np.inf, 1.0, 0.0]), 2.5) == 0.0)
    out = limit_rate(np.zeros(3), np.array([10.0, 0, 0]), 1e-3, 200.0, 8000.0)
    assert out == pytest.approx([0.2, 0, 0])
    out = limit_rate(np.array([10.0, 0, 0]), np.zeros(3), 1e-3, 200.0, 8000.0)
    assert out == pytest.approx([2.0, 0, 0])


def test_release_detector_sees_free_motion_under_force_and_rearms() -> None:
    det = ReleaseDetector()
    force = np.array([0.0, 0.0, 2.0])
    # Held: the hand absorbs the force, the handle barely accelerates.
    for k in range(50):
        assert det.update(k * 1e-3, force, np.array([0.0, 0.0, 0.3]), 0.01)
    # Let go: a 0.3 kg handle under 2 N accelerates at ~6.7 m/s² along the force.
    for k in range(50, 70):
        held = det.update(k * 1e-3, force, np.array([0.0, 0.0, 6.0]), 0.02)
    assert not held
    # Still for 0.2 s, then moved again by the hand: held again.
    t = 0.07
    for _ in range(250):
        t += 1e-3
        det.update(t, np.zeros(3), np.zeros(3), 0.0)
    assert not det.held
    assert det.update(t + 1e-3, np.zeros(3), np.zeros(3), 0.005)


def test_identified_models_are_valid_on_the_wire() -> None:
    from follower.world import synthesize
    from shared.motion import kinematics

    rec = synthesize(seed=1, durations_s=(0.5, 1.5, 0.3, 0.2))
    kin = kinematics(rec.t_s, rec.pos_m, 30.0)
    idf = Identifier()
    for k in range(len(rec.t_s)):
        idf.add(rec.t_s[k], kin[k], rec.force_n[k])
        if k % 50 == 0:
            model, _ = idf.identify()
            msg = protocol.impedance_msg(model, seq=k, stamp_ns=10**18, window_end_ns=10**18)
            back = protocol.impedance_model(protocol.decode(protocol.encode(msg), protocol.ImpedanceMsg))
            basis = np.stack([kin[k, 0] - model.reference_pos_m, kin[k, 1], kin[k, 2]])
            # The wire carries float32 parameters and float16 ranges rounded outward (2^-11 relative).
            assert evaluate(back, basis) == pytest.approx(evaluate(model, basis), rel=1e-3, abs=1e-4)
            assert back.orders == model.orders


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        IdentifyConfig(orders=(0, 1))
    with pytest.raises(ValueError):
        IdentifyConfig(orders=(6,))
    with pytest.raises(ValueError):
        IdentifyConfig(window_s=0.1, holdout_s=0.2)
    with pytest.raises(ValueError):
        RenderConfig(max_force_n=-1)
    with pytest.raises(ValueError):
        RenderConfig(gate="sometimes")
    idf = Identifier()
    with pytest.raises(ValueError):
        idf.add(0.0, np.full((3, 3), np.nan), np.zeros(3))
    idf.add(1.0, np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError):
        idf.add(0.5, np.zeros((3, 3)), np.zeros(3))


def test_direct_force_reflection_renders_the_measured_force_within_limits() -> None:
    renderer = ForceRenderer(RenderConfig(max_force_n=5.0, stale_s=0.1, fade_s=0.05))
    for k in range(100):
        f = renderer.step_direct(k * 1e-3, np.array([0.0, 0.0, 1.0]), 0.0)
    assert f == pytest.approx([0.0, 0.0, 1.0])
    for k in range(100, 400):
        f = renderer.step_direct(k * 1e-3, np.array([0.0, 0.0, 50.0]), 0.0)
    assert np.linalg.norm(f) == pytest.approx(5.0)
    assert np.all(renderer.step_direct(0.5, np.array([0.0, 0.0, 50.0]), 1.0) <= 5.0)
    for k in range(600, 700):  # stale measurements fade out; no measurement renders nothing
        f = renderer.step_direct(k * 1e-3, None, np.inf)
    assert np.all(f == 0.0)


@pytest.mark.parametrize("seed", [0, 2, 6, 7])
def test_holding_still_in_contact_keeps_the_force(seed: int) -> None:
    """The hand stops in contact: the motion's samples leave the window, and the down-dated
    statistics of ü^k cancel to rounding error. The identifier must still publish the
    indentation's stiffness, and the force rendered while the hand holds still must stay with
    the tissue's, tick after tick (it once dropped to 0 N for 20 ms, seed 0, at 8.34 s).

    The seeds are those of the first eight whose hold presses harder than 1 N. In the others
    the hand rests shallower than where the window's contact onset (0.3 N) was anchored, and
    a model without intercept renders nothing there: what the long-memory layer is for."""
    from follower.world import PHASES, synthesize
    from nima_app.offline import OfflineConfig, run_offline

    sim = synthesize(seed=seed)
    result = run_offline(sim.t_s, sim.pos_m, sim.force_n, sim.held, OfflineConfig())
    hold = sim.phase == PHASES.index("hold")
    hold[np.flatnonzero(hold)[:200]] = False  # the first 0.1 s: the hand is still settling
    rendered = np.linalg.norm(result.force_n[hold], axis=1)
    true = np.linalg.norm(sim.true_force_n[hold], axis=1)
    assert np.all(np.abs(rendered - true) <= 0.1 * true + 0.05), \
        f"worst {np.max(np.abs(rendered - true)):.3f} N off a held force of {true.mean():.2f} N"


def test_a_new_long_memory_law_takes_over_without_a_step() -> None:
    """A law update that moves the force at the hand by 2 N is spread over ``blend_s``; a
    released handle still drops to zero at once; the window's polynomial is taken at once."""
    from shared.nima.memory import MemoryAxis, MemoryLaw

    cfg = RenderConfig(blend_s=0.005, max_rise_n_s=1e6, max_fall_n_s=1e6)
    basis = np.zeros((3, 3))

    def pushing(force_n: float, window_n_per_mm: float = 0.0) -> ImpedanceModel:
        flat = MemoryAxis(-0.01, 0.01, (force_n, force_n), (0.0, 0.0), -10.0, 10.0)
        law = MemoryLaw((MemoryAxis.zero(), MemoryAxis.zero(), flat), normal_axis=-1)
        axis = AxisModel(1, np.array([-window_n_per_mm, 0.0, 0.0]), np.array([-0.01, -1.0, -10.0]), np.array([0.01, 1.0, 10.0]), -20.0, 20.0, 0.0)
        return ImpedanceModel(axes=(axis, AxisModel.zero(), AxisModel.zero()), memory=law)

    renderer = ForceRenderer(cfg)
    old, new, newer = pushing(2.0), pushing(4.0), pushing(6.0)
    forces = [renderer.step(k * 1e-3, old, 0.0, basis, 0.01, True)[2] for k in range(10)]
    forces += [renderer.step(k * 1e-3, new, 0.0, basis, 0.01, True)[2] for k in range(10, 20)]
    steps = np.abs(np.diff(forces[9:]))  # from the last tick of the old law on
    assert forces[9] == pytest.approx(2.0) and forces[-1] == pytest.approx(4.0)
    assert steps.max() <= 2.0 * 1e-3 / 0.005 + 1e-9
    renderer.step(0.0201, newer, 0.0, basis, 0.01, True)
    assert np.all(renderer.step(0.0211, newer, 0.0, basis, 0.01, False) == 0.0)
    at_hand = np.array([[-0.002, 0.0, 0.0], [0.0] * 3, [0.0] * 3]).T.copy()
    renderer = ForceRenderer(cfg)
    renderer.step(0.0, pushing(0.0, 1.0), 0.0, at_hand, 0.01, True)
    assert renderer.step(0.001, pushing(0.0, 2.0), 0.0, at_hand, 0.01, True)[0] == pytest.approx(4.0)


def test_the_batch_window_force_is_the_one_the_leader_renders() -> None:
    """``window_force_batch`` (the change rule's probes) and ``evaluate_layers`` (the 1 kHz
    tick) are two codings of one polynomial: orders 1–5, inside the support and clamped."""
    from shared.nima import AxisModel, ImpedanceModel
    from shared.nima.model import evaluate_layers, window_force_batch

    rng = np.random.default_rng(4)
    for orders in [(1, 1, 1), (2, 3, 5), (5, 4, 1)]:
        axes = tuple(AxisModel(n, rng.normal(0, 1, 3 * n), -rng.uniform(0.001, 0.01, 3), rng.uniform(0.001, 0.01, 3),
                               -rng.uniform(0.5, 3), rng.uniform(0.5, 3), 0.0) for n in orders)
        model = ImpedanceModel(axes=axes)
        bases = rng.normal(0, 0.01, (100, 3, 3))
        batch = window_force_batch(model, bases)
        assert np.array_equal(batch, [evaluate_layers(model, b)[0] for b in bases])  # the same arithmetic
        assert np.any(batch == [a.force_hi_n for a in axes]) or np.any(batch == [a.force_lo_n for a in axes])
