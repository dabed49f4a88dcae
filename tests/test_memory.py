"""The long-memory layer (shared/nima/memory.py) and its two-layer model: bounds, extrapolation,
contacts by place, holding still, and its wire form."""

from __future__ import annotations

import numpy as np
import pytest

from shared import protocol
from shared.nima import IdentifyConfig, MemoryConfig, evaluate
from shared.nima.layers import ContactModelIdentifier
from shared.nima.memory import MemoryIdentifier, law_force_batch
from tests.wire_tools import element, repack, tamper, wire


def press(depths_m: np.ndarray, stiffness_n_m: float = 400.0, rate_hz: float = 2000.0, x_m: float = 0.0):
    """A tool pressing a linear spring surface at z = 0 down to each depth in turn, back, and
    resting on the surface for 50 ms (the contact's end is confirmed after 10 ms)."""
    z = -np.concatenate([np.linspace(0, d, 400) for d in depths_m] + [np.linspace(d, 0, 400) for d in depths_m[-1:]] + [np.zeros(100)])
    n = len(z)
    t = np.arange(n) / rate_hz
    pos = np.column_stack([np.full(n, x_m), np.zeros(n), z])
    vel = np.gradient(pos, t, axis=0)
    kin = np.stack([pos, vel, np.zeros_like(pos)], axis=1)
    force = np.column_stack([np.zeros(n), np.zeros(n), stiffness_n_m * np.maximum(-z, 0.0)])
    return t, kin, force


def test_the_law_is_restoring_bounded_and_continues_past_the_deepest_indentation() -> None:
    # Two seconds of pressing between 0 and 4 mm at a varying speed (a hand, not a ramp), on a
    # 400 N/m spring: 1.6 N at the deepest point.
    t = np.arange(4000) / 2000.0
    z = -0.002 * (1 - np.cos(2 * np.pi * (0.7 * t + 0.3 * t**2)))
    pos = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    kin = np.stack([pos, np.gradient(pos, t, axis=0), np.zeros_like(pos)], axis=1)
    force = np.column_stack([np.zeros_like(z), np.zeros_like(z), 400.0 * -z])
    ident = MemoryIdentifier()
    ident.add_batch(t, kin, force)
    law = ident.law()
    axis = law.axes[2]
    slopes = np.diff(axis.force_n) / axis.spacing_m
    assert np.all(slopes <= 1e-9) and np.all(slopes >= -MemoryConfig().max_stiffness_n_m - 1e-9)
    assert np.all(np.asarray(axis.damping_n_s_m) >= 0.0)
    deeper = law_force_batch(law, np.array([[0.0, 0.0, -0.006]]), np.zeros((1, 3)))[0, 2]
    assert deeper == pytest.approx(400.0 * 0.006, rel=0.1), "past the deepest point the curve goes on straight"
    above = law_force_batch(law, np.array([[0.0, 0.0, 0.004]]), np.zeros((1, 3)))[0, 2]
    assert abs(above) < 0.1, "above the surface it does not pull"


def test_the_stiffness_cap_holds_on_a_stiffer_tissue() -> None:
    t, kin, force = press(np.array([0.004]), stiffness_n_m=20000.0)
    ident = MemoryIdentifier(MemoryConfig(max_stiffness_n_m=3000.0))
    ident.add_batch(t, kin, np.minimum(force, 50.0))
    slopes = np.diff(ident.law().axes[2].force_n) / 1e-3
    assert slopes.min() >= -3000.0 - 1e-6


def _contact(ident: MemoryIdentifier, x_m: float, t0_s: float) -> None:
    """Touch the surface at x, drag laterally against a lateral spring, and lift off."""
    t, kin, force = press(np.array([0.005]), x_m=x_m)
    force[:, 0] = -300.0 * (kin[:, 0, 2] < 0) * np.sin(np.linspace(0, 6, len(t))) * 0.002
    ident.add_batch(t + t0_s, kin, force)


def test_a_contact_elsewhere_keeps_the_surface_but_not_the_lateral_law() -> None:
    ident = MemoryIdentifier()
    _contact(ident, 0.0, 0.0)
    after_first = ident.law()
    assert not after_first.in_contact
    assert np.any(np.abs(after_first.axes[2].force_n) > 0.5), "the normal law stays: the surface map"
    assert np.allclose(after_first.axes[0].force_n, 0.0), "out of contact no lateral law is sent"
    # The surface map renders the next touch at once, 30 mm away, before any new sample.
    at_b = law_force_batch(after_first, np.array([[0.03, 0.0, -0.003]]), np.zeros((1, 3)))[0]
    assert at_b[2] == pytest.approx(1.2, rel=0.15) and abs(at_b[0]) < 1e-9
    anchor_before = np.array(after_first.anchor_m)
    _contact(ident, 0.03, 1.0)  # somewhere else
    assert ident.anchor_m[0] != pytest.approx(anchor_before[0]), "a lateral axis is re-anchored where it entered"
    assert ident.anchor_m[2] == pytest.approx(anchor_before[2]), "the normal axis keeps its surface"


def test_a_touch_at_the_same_place_goes_on_with_the_same_law() -> None:
    ident = MemoryIdentifier()
    _contact(ident, 0.0, 0.0)
    anchor = ident.anchor_m
    _contact(ident, 0.001, 1.0)
    assert np.allclose(ident.anchor_m, anchor)


@pytest.mark.parametrize("seed", [0, 1, 3, 5])
def test_holding_still_in_contact_keeps_the_force_with_the_memory(seed: int) -> None:
    """Seeds whose hold is shallower than the window's anchor too (3, 5), and a light touch
    (1: 0.20 N held, whose noisy magnitude dips below the contact's off threshold)."""
    from follower.world import PHASES, synthesize
    from nima_app.offline import OfflineConfig, run_offline

    sim = synthesize(seed=seed)
    result = run_offline(sim.t_s, sim.pos_m, sim.force_n, sim.held, OfflineConfig(identify=IdentifyConfig(model="nima+memory")))
    hold = sim.phase == PHASES.index("hold")
    hold[np.flatnonzero(hold)[:200]] = False
    err = np.linalg.norm(result.force_n[hold] - sim.true_force_n[hold], axis=1)
    true = np.linalg.norm(sim.true_force_n[hold], axis=1)
    assert np.all(err <= 0.1 * true + 0.05), f"worst {err.max():.3f} N off a held force of {true.mean():.2f} N"


def _identified(kind: str):
    from follower.world import synthesize
    from shared.motion import kinematics

    sim = synthesize(seed=3)
    kin = kinematics(sim.t_s, sim.pos_m, 30.0)
    ident = ContactModelIdentifier(IdentifyConfig(model=kind))
    for j in range(0, 12000, 20):
        ident.add_batch(sim.t_s[j : j + 20], kin[j : j + 20], sim.force_n[j : j + 20])
    return ident.identify()[0]


def test_a_model_with_a_law_survives_the_wire_and_renders_the_same() -> None:
    model = _identified("nima+memory")
    assert model.memory is not None and model.memory.in_contact
    msg = protocol.decode(protocol.encode(protocol.impedance_msg(model, 1, 10, 10)), protocol.ImpedanceMsg)
    back = protocol.impedance_model(msg)
    rng = np.random.default_rng(0)
    for _ in range(50):
        basis = rng.normal(0, [[0.004], [0.02], [0.2]], (3, 3))
        # float32 knots and parameters, float16 damping (2^-11 relative: b·v of 2 N moves by 0.5 mN) and
        # ranges (rounded outward): within 1 mN, a fiftieth of the smallest difference a hand can feel.
        assert np.allclose(evaluate(back, basis), evaluate(model, basis), rtol=0, atol=1e-3)


def test_a_model_without_a_law_is_the_message_it_always_was() -> None:
    data = protocol.encode(protocol.impedance_msg(_identified("nima"), 1, 10, 10))
    assert len(wire(protocol.decode(data))) == len(protocol.HEADER) + len(protocol.IMPEDANCE_ELEMENTS)  # no law element


def test_a_bad_law_is_refused_with_its_place_named() -> None:
    msg = protocol.impedance_msg(_identified("memory"), 1, 10, 10)
    with pytest.raises(protocol.ProtocolError, match=r"^memory\.axes\[2\]\.force_n\[1\]"):
        protocol.decode(tamper(msg, ("memory", "axes", 2, "force_n", 1), float("nan")), protocol.ImpedanceMsg)
    with pytest.raises(protocol.ProtocolError, match=r"^memory\.axes\[0\]\.damping_n_s_m\[0\]"):
        protocol.decode(tamper(msg, ("memory", "axes", 0, "damping_n_s_m", 0), -1.0), protocol.ImpedanceMsg)
    obj = wire(msg)
    obj[element(protocol.ImpedanceMsg, "motion_def")] = protocol.MOTION_DEFS.index("increment")
    with pytest.raises(protocol.ProtocolError, match="contact_onset"):
        protocol.decode(repack(obj), protocol.ImpedanceMsg)


def test_the_memory_needs_the_contact_onset_definition() -> None:
    from shared.motion import MotionDefinition

    with pytest.raises(ValueError, match="contact_onset"):
        ContactModelIdentifier(IdentifyConfig(model="memory"), MotionDefinition.INCREMENT)


def test_without_the_surface_map_nothing_is_rendered_between_contacts() -> None:
    ident = MemoryIdentifier(MemoryConfig(surface_map=False))
    _contact(ident, 0.0, 0.0)
    law = ident.law()
    assert not law.in_contact
    assert all(np.allclose(axis.force_n, 0.0) for axis in law.axes)
    assert np.allclose(law_force_batch(law, np.array([[0.03, 0.0, -0.003]]), np.zeros((1, 3))), 0.0)


def test_the_batch_law_is_the_one_the_leader_renders() -> None:
    """``law_force_batch`` (the follower's residual) and ``evaluate`` (the leader's 1 kHz tick)
    are two codings of one law: they must agree everywhere, inside the knots and beyond."""
    from shared.nima.model import evaluate_layers

    model = _identified("memory")
    rng = np.random.default_rng(1)
    reference = np.asarray(model.reference_pos_m)
    for _ in range(200):
        basis = rng.normal(0, [[0.01], [0.03], [0.2]], (3, 3))
        _, law = evaluate_layers(model, basis)
        batch = law_force_batch(model.memory, (basis[0] + reference)[None], basis[1][None])[0]
        assert np.allclose(law, batch, atol=1e-12)


def test_a_lateral_drag_is_not_carried_to_another_place() -> None:
    """Mid-contact, the hand already over the next pad (the leader is a round trip ahead of the
    follower's news): the surface still pushes there, the drag learned here does not."""
    from dataclasses import replace

    t = np.arange(3000) / 2000.0
    z = -0.005 * np.minimum(t / 0.5, 1.0)
    x = 0.002 * np.sin(2 * np.pi * 1.3 * t)
    pos = np.column_stack([x, np.zeros_like(t), z])
    kin = np.stack([pos, np.gradient(pos, t, axis=0), np.zeros_like(pos)], axis=1)
    force = np.column_stack([-300.0 * x * (z < 0), np.zeros_like(t), 400.0 * -z])
    ident = MemoryIdentifier()
    ident.add_batch(t, kin, force)
    law = ident.law()
    assert law.in_contact and law.normal_axis == 2
    y0 = law.anchor_m[1]
    here, away = law_force_batch(law, np.array([[0.0015, y0, -0.004], [0.03, y0, -0.004]]), np.zeros((2, 3)))
    assert here[0] == pytest.approx(-300.0 * 0.0015, abs=0.15), "where it was learned the drag is rendered"
    assert away[2] == pytest.approx(here[2], rel=0.05), "the surface map goes on"
    assert away[0] == 0.0 and away[1] == 0.0, "30 mm away the drag is another place's"
    axis_x = law.axes[0]
    end = law.anchor_m[0] + axis_x.first_knot_m + (len(axis_x.force_n) - 1) * axis_x.spacing_m
    p_half = np.array([[end + law.place_m / 2, y0, -0.004]])
    gated = law_force_batch(law, p_half, np.zeros((1, 3)))[0, 0]
    ungated = law_force_batch(replace(law, place_m=1.0), p_half, np.zeros((1, 3)))[0, 0]
    assert abs(ungated) > 0.1 and gated / ungated == pytest.approx(0.5 / (1 - 0.5 * law.place_m / 1.0), rel=1e-6), "it fades over place_m"


def test_publishing_on_change_sees_a_change_of_the_law_alone() -> None:
    """With ``publish="change"`` the follower sends a model the leader would feel: a change of
    the long-memory law counts, even where the window's polynomial is the same."""
    from dataclasses import replace

    from shared.nima import perceptibly_different

    model = _identified("nima+memory")
    law = model.memory

    def scaled(factor: float):
        axes = tuple(replace(a, force_n=tuple(factor * f for f in a.force_n), force_lo_n=factor * a.force_lo_n,
                             force_hi_n=factor * a.force_hi_n) for a in law.axes)
        return replace(model, memory=replace(law, axes=axes))

    assert not perceptibly_different(scaled(1.03), model), "3 %: below the 8 % JND"
    assert perceptibly_different(scaled(1.25), model), "25 %: felt"
    assert perceptibly_different(replace(model, memory=replace(law, in_contact=False)), model)
    assert perceptibly_different(replace(model, memory=replace(law, anchor_m=(law.anchor_m[0] + 1e-3, *law.anchor_m[1:]))), model)
    assert perceptibly_different(replace(model, memory=None), model)
    assert not perceptibly_different(replace(model), model)


def test_the_law_is_solved_at_its_cadence_and_at_once_when_a_contact_begins_or_ends() -> None:
    """Fed 10 ms at a time (an identification each), the law is solved again every 20 ms of
    samples while a contact goes on, the same object in between; the contact's start and end
    are solved within the batch they happen in; 0 solves at every identification."""
    t, kin, force = press(np.array([0.004]))
    for every_s, solves_between in ((0.02, 2), (0.0, 1)):
        ident = MemoryIdentifier(MemoryConfig(solve_every_s=every_s))
        laws, contact = [], []
        for start in range(0, len(t), 20):
            ident.add_batch(t[start:start + 20], kin[start:start + 20], force[start:start + 20])
            laws.append(ident.law())
            contact.append(ident.in_contact)
        changes = [k for k in range(1, len(laws)) if laws[k] is not laws[k - 1]]
        began, ended = contact.index(True), len(contact) - contact[::-1].index(True)
        assert began in changes and ended in changes  # at once, whatever the cadence
        assert laws[began].in_contact and not laws[ended].in_contact
        during = [k for k in changes if began < k < ended]
        assert during and all(b - a == solves_between for a, b in zip(during, during[1:]))


def test_an_unchanged_law_is_not_felt_without_comparing_it() -> None:
    from shared.nima import laws_differ

    model = _identified("nima+memory")
    assert laws_differ(model, model) is False


def test_the_residual_reuses_rows_only_while_the_law_is_the_same() -> None:
    """The window fits f − g over its rows; rows computed with the same law at the last
    identification are reused. At every identification, across contacts beginning and ending
    and laws solved again, the reused offset is the full recomputation's, bit for bit, and
    ``law_force_batch`` gives a row the same alone as among others."""
    t, kin, force = press(np.array([0.002, 0.004, 0.003]))
    ident = ContactModelIdentifier(IdentifyConfig(model="nima+memory"))
    reused = 0
    for start in range(0, len(t), 20):
        ident.add_batch(t[start:start + 20], kin[start:start + 20], force[start:start + 20])
        law = ident.memory.law()
        before = ident._offset
        offset = ident._law_offset(law)
        motion = ident.window.window_motion()
        full = law_force_batch(law, motion[:, 0, :], motion[:, 1, :])
        assert offset.tobytes() == full.tobytes()
        reused += before is not None and before[0] is law
        if len(motion) > 3:
            assert law_force_batch(law, motion[-3:, 0, :], motion[-3:, 1, :]).tobytes() == full[-3:].tobytes()
        ident.window.identify(offset_n=offset)
    assert reused >= 20  # the cache was exercised, not only the full path


@pytest.mark.parametrize("damping", [True, False])
def test_the_banded_statistics_are_the_dense_designs(damping: bool) -> None:
    """The law's statistics, accumulated only on the columns each batch touches, are the dense
    design's Σ w·rowᵀrow and Σ w·row·f: hat weights of u_i on the knots, the same times −u̇_i,
    u_i·u_j in mm² and u_j in mm for j ≠ i, each sample weighed exp(−age/τ)."""
    from shared.nima.contact import ContactDetector

    t, kin, force = press(np.array([0.004]))
    kin = kin.copy()
    kin[:, 0, 0] = 0.003 * np.sin(7 * t)  # some lateral motion, so the coupling columns are not zero
    kin[:, 1, 0] = 0.021 * np.cos(7 * t)
    force[:, 0] = 0.2 * np.sin(5 * t)
    cfg = MemoryConfig(damping=damping)
    ident = MemoryIdentifier(cfg)
    for start in range(0, len(t), 20):
        ident.add_batch(t[start:start + 20], kin[start:start + 20], force[start:start + 20])
    began = next(i for i, touching in ContactDetector(cfg.contact_on_n, cfg.contact_off_n).transitions(t, force) if touching)
    k_knots, h = cfg.knots, cfg.knot_spacing_m
    width = (2 * k_knots if damping else k_knots) + 6
    u = kin[began:, 0, :] - kin[began, 0]
    du = kin[began:, 1, :] / 0.01
    w = np.exp(-(t[-1] - t[began:]) / cfg.forgetting_s)
    for i in range(3):
        rows = np.zeros((len(u), width))
        x = np.clip((u[:, i] + (k_knots // 2) * h) / h, 0.0, k_knots - 1 - 1e-9)
        k = np.floor(x).astype(int)
        rows[np.arange(len(u)), k] = 1.0 - (x - k)
        rows[np.arange(len(u)), k + 1] = x - k
        if damping:
            rows[:, k_knots:2 * k_knots] = -rows[:, :k_knots] * du[:, i, None]
        rows[:, -6:-3] = u[:, i, None] * u / 1e-6
        rows[:, -3:] = u / 1e-3
        rows[:, width - 6 + i] = rows[:, width - 3 + i] = 0.0
        ref_gram = (rows * w[:, None]).T @ rows
        ref_cross = (rows * w[:, None]).T @ force[began:, i]
        assert np.abs(ref_gram[-6:, -6:]).max() > 0 and (i == 1 or np.count_nonzero(ref_gram[:k_knots, :k_knots]) > 8)
        assert np.allclose(ident._gram[i], ref_gram, rtol=1e-9, atol=1e-12 * np.abs(ref_gram).max())
        assert np.allclose(ident._cross[i], ref_cross, rtol=1e-9, atol=1e-12 * np.abs(ref_cross).max())
