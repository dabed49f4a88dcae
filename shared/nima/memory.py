"""The long-memory layer: a quasi-static force–position law of the current contact.

A 300 ms window sees only the stretch of the force–indentation curve the hand just travelled;
under delay the leader renders the model where the hand is *now*, outside what the window
saw. Model-mediated teleoperation keeps a persistent environment model for that reason
(Mitra & Niemeyer 2008; Song et al. 2018; Xu & Steinbach). This layer is that model: per axis
i of the leader's command frame, with u = p − anchor,

    g_i = s_i(u_i) − b_i(u_i)·u̇_i + c_i·u_i + Σ_j λ_ij·u_j,   c_i = clamp(Σ_j κ_ij·u_j, −k_max, 0)

s_i a piecewise-linear stiffness curve and b_i a piecewise-linear damping on knots
``knot_spacing_m`` apart, κ and λ (j ≠ i) the way a lateral drag stiffens and shifts with the
indentation; all identified over the whole contact by least squares with exponential
forgetting (time constant ``forgetting_s``). The windowed NIMA polynomial then fits what this
law leaves, the rate- and history-dependent residual, and the leader renders the sum.

Choices, and why:

* **Piecewise-linear, not a parametric law.** A Hunt–Crossley form k·δⁿ + b·δⁿ·δ̇ has four
  numbers per axis and extrapolates like the tissue it was written for, but it is that one
  tissue; a layered, stress-relaxing or hysteretic tissue does not follow it. Knots assume
  only smoothness: a second-difference penalty (``smoothing``) keeps the curve straight
  wherever the data do not bend it, so past the deepest indentation seen it **continues with
  the slope it had there**.
* **Bounded and passive.** After each solve every segment's slope is projected into
  [−``max_stiffness_n_m``, 0] and the damping into [0, ``max_damping_n_s_m``]: the force grows
  with indentation, the stiffness stays one the device renders stably, and the damping only
  dissipates. The force is clamped into twice the range this contact measured on each side,
  and to zero on a side where no force of that sign was measured, so above a surface the law
  never pulls. The coupling c_i is restoring only; the lateral terms λ are not a gradient
  field, so a closed path could in principle gain a little energy from them: they are bounded
  by the same force range, and by the lateral gate below.
* **The surface normal.** The axis whose force was largest and only ever pushed one way is the
  normal; it is fitted on its own indentation only (coupling terms would soak up whatever the
  hand did sideways while pressing). The other axes are a drag that exists only in contact:
  their force is scaled by clamp(f_normal / ``contact_off_n``, 0, 1), so a hand that leaves the
  surface faster than the follower can report it feels no lateral force.
* **More than one contact, indexed by place.** A contact that begins within ``same_place_m``
  of the last one's onset is the same place touched again, and its law goes on. Elsewhere, the
  lateral axes start afresh, anchored where this contact began; the normal axis keeps its
  law and anchor — the surface map — with its past weighing ``new_place_weight``. Out of
  contact only the normal law is sent, so the leader feels the first touch of the next place
  at once, at the surface height the last contact found, instead of one round trip late.
  The very first touch of a session is unknown to the leader for one round trip.
* **Memory.** ``forgetting_s`` = 5 s: long enough to remember a whole press-and-release
  cycle, short enough to follow tissue that relaxes or is cut.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.nima.contact import ContactDetector
from shared.nima.features import N_AXES
from shared.small import clip

_VELOCITY_SCALE_M_S = 0.01
"""Damping is fitted per 10 mm/s, so the unknowns are all of the order of newtons."""
_COUPLING_SCALE_M2 = 1e-6
"""Coupling is fitted per mm²."""
_MAX_KNOT_FORCE_N = 500.0
"""No knot beyond this, whatever the data: far above any tissue force, inside the wire's limit."""


@dataclass(frozen=True)
class MemoryConfig:
    knot_spacing_m: float = 1e-3
    span_m: float = 0.025
    """Knots cover ±span around the anchor; the curve continues straight beyond them."""
    forgetting_s: float = 5.0
    smoothing: float = 20.0
    """Weight of the second-difference penalty, in samples' worth (2 kHz) per knot."""
    slope_ridge: float = 1.0
    """Weight pulling undetermined slopes toward 0 (a hand that never moved in contact)."""
    damping: bool = True
    """Identify the position-dependent damping b(u) as well."""
    max_stiffness_n_m: float = 3000.0
    max_damping_n_s_m: float = 30.0
    same_place_m: float = 0.005
    """A new contact whose onset is farther than this from the last one's is somewhere else."""
    surface_map: bool = True
    """Keep the normal axis' law between contacts and send it out of contact, so the first touch
    of the next place is felt at once; False: every contact elsewhere starts from nothing and
    nothing is rendered out of contact (what the leader feels then lags a round trip)."""
    new_place_weight: float = 0.1
    """What a one-sided law's past still weighs when a contact begins somewhere else."""
    one_sided_fraction: float = 0.15
    """An axis is one-sided when its force's smaller excursion is below this share of the larger."""
    one_sided_min_n: float = 0.5
    """… and the larger reached at least this."""
    contact_on_n: float = 0.3
    contact_off_n: float = 0.15
    solve_every_s: float = 0.02
    """While samples only accumulate, the law is solved again at most this often (of sample
    time); a contact's start or end is solved at once. 0: at every identification. The law
    forgets over ``forgetting_s`` (5 s), so 50 ms of new samples move it little, and each solve
    (three K-by-K systems) is about a third of an identification's time."""

    def __post_init__(self) -> None:
        if not (self.solve_every_s >= 0 and math.isfinite(self.solve_every_s)):
            raise ValueError(f"solve_every_s must be >= 0, got {self.solve_every_s}")
        for name in ("knot_spacing_m", "span_m", "forgetting_s", "max_stiffness_n_m", "same_place_m"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not (0 <= self.new_place_weight <= 1):
            raise ValueError(f"new_place_weight must be in [0, 1], got {self.new_place_weight}")
        for name in ("smoothing", "slope_ridge", "max_damping_n_s_m", "one_sided_min_n"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be >= 0, got {value}")
        if self.span_m < 2 * self.knot_spacing_m:
            raise ValueError("span_m must cover at least two knots each side")
        if not (0 <= self.contact_off_n <= self.contact_on_n):
            raise ValueError("need 0 <= contact_off_n <= contact_on_n")

    @property
    def knots(self) -> int:
        return 2 * int(round(self.span_m / self.knot_spacing_m)) + 1


# --------------------------------------------------------------------------- the law


@dataclass(frozen=True)
class MemoryAxis:
    """One axis' law: knot values from ``first_knot_m`` (u, relative to the anchor) on."""

    first_knot_m: float
    spacing_m: float
    force_n: tuple[float, ...]
    """s(u) at the knots [N]; straight continuation beyond the first and the last."""
    damping_n_s_m: tuple[float, ...]
    """b(u) at the same knots [N·s/m]; held at the end values beyond them."""
    force_lo_n: float
    force_hi_n: float
    coupling_n_m2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """κ_ij: a stiffness along this axis that grows with the other axes' u, f_i += c·u_i with
    c = Σ_j κ_ij·u_j clamped into [−max_stiffness, 0] (restoring only). A lateral drag stiffens
    with the indentation (the contact area grows); κ_ii = 0."""
    cross_n_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """λ_ij: f_i += Σ_j λ_ij·u_j for j ≠ i, a lateral drag's offset that grows with the
    indentation when the tool entered away from where the contact was detected."""
    max_stiffness_n_m: float = 3000.0

    @property
    def last_knot_m(self) -> float:
        """u of the last knot: the law was fitted on [first_knot_m, last_knot_m]."""
        return self.first_knot_m + (len(self.force_n) - 1) * self.spacing_m

    @staticmethod
    def zero(spacing_m: float = 1e-3) -> "MemoryAxis":
        return MemoryAxis(0.0, spacing_m, (0.0, 0.0), (0.0, 0.0), 0.0, 0.0)


@dataclass(frozen=True)
class MemoryLaw:
    """g(u, u̇) per axis, u = p − ``anchor_m``, p the position in the leader's command frame."""

    axes: tuple[MemoryAxis, MemoryAxis, MemoryAxis]
    anchor_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Per axis, where its u is zero: a lateral axis' at the current contact's onset, a
    one-sided axis' at the onset of the contact that first found that surface."""
    in_contact: bool = True
    """False: the contact ended and only one-sided axes were kept, as the surface map."""
    normal_axis: int = -1
    """The surface normal: the axis whose force was largest and only ever pushed one way (−1:
    none found yet). The other axes' force is a drag that exists only in contact: it is scaled
    by how far the normal force is into contact (``lateral_gate``), so a hand that leaves the
    surface faster than the follower can report it feels no lateral force."""
    normal_sign: float = 1.0
    """The sign of the normal axis' force (+1: it pushes toward +u)."""
    contact_n: float = 0.3
    """Normal force at which the lateral gate is fully open."""
    place_m: float = 0.005
    """How far beyond the lateral knots the lateral drag fades out (``place_gate``): farther
    away it is another place, whose drag this contact says nothing about."""

    @staticmethod
    def zero() -> "MemoryLaw":
        return MemoryLaw((MemoryAxis.zero(), MemoryAxis.zero(), MemoryAxis.zero()), in_contact=False)


def axis_force(axis: MemoryAxis, u_m: float, du_m_s: float, coupling_n_m: float = 0.0, cross_n: float = 0.0) -> float:
    """s(u) − b(u)·u̇ + c·u for one axis, clamped into the axis' force range (plain floats: 1 kHz).

    ``coupling_n_m`` is Σ_j κ_ij·u_j (``coupling_stiffness``)."""
    values = axis.force_n
    last = len(values) - 1
    x = (u_m - axis.first_knot_m) / axis.spacing_m
    k = min(max(int(math.floor(x)), 0), last - 1)
    frac = x - k  # < 0 or > 1 beyond the ends: the end segment continues straight
    stiffness = values[k] + frac * (values[k + 1] - values[k])
    damping = axis.damping_n_s_m
    fb = min(max(frac, 0.0), 1.0)
    b = damping[k] + fb * (damping[k + 1] - damping[k])
    c = min(max(coupling_n_m, -axis.max_stiffness_n_m), 0.0)
    return min(max(stiffness - b * du_m_s + c * u_m + cross_n, axis.force_lo_n), axis.force_hi_n)


def coupling_stiffness(axis: MemoryAxis, u_m) -> float:
    """Σ_j κ_ij·u_j [N/m] for the axis' coupling, from the three axes' u."""
    k = axis.coupling_n_m2
    return k[0] * u_m[0] + k[1] * u_m[1] + k[2] * u_m[2]


def cross_force(axis: MemoryAxis, u_m) -> float:
    """Σ_j λ_ij·u_j [N] from the other axes' u."""
    k = axis.cross_n_m
    return k[0] * u_m[0] + k[1] * u_m[1] + k[2] * u_m[2]


def lateral_gate(law: MemoryLaw, normal_force_n: float) -> float:
    """How much of the lateral axes' force to render: 0 out of contact, 1 from ``contact_n`` on."""
    return min(max(law.normal_sign * normal_force_n / law.contact_n, 0.0), 1.0)


def place_gate(law: MemoryLaw, u_m) -> float:
    """How much of the lateral axes' force to render where the hand is: 1 inside the knots of
    every lateral axis, fading linearly to 0 over ``place_m`` beyond them. The lateral drag was
    learned at one place; at another (the next pad, say) it must not be extrapolated."""
    gate = 1.0
    for j, axis in enumerate(law.axes):
        if j == law.normal_axis:
            continue
        outside = max(axis.first_knot_m - u_m[j], u_m[j] - axis.last_knot_m, 0.0)
        gate *= max(1.0 - outside / law.place_m, 0.0)
    return gate


class _PackedLaw:
    """A law's knots as flat arrays, made once per law for ``law_force_batch``: the three axes'
    knot values end to end, so that one gather serves all three."""

    __slots__ = ("anchor", "first", "spacing", "last_segment", "start", "values", "steps", "damping",
                 "damping_steps", "coupling", "cross", "max_stiffness", "force_lo", "force_hi", "last_knot")

    def __init__(self, law: MemoryLaw) -> None:
        axes = law.axes
        values = [np.asarray(a.force_n, dtype=float) for a in axes]
        damping = [np.asarray(a.damping_n_s_m, dtype=float) for a in axes]
        self.anchor = np.asarray(law.anchor_m, dtype=float)
        self.first = np.array([a.first_knot_m for a in axes])
        self.spacing = np.array([a.spacing_m for a in axes])
        self.last_segment = np.array([len(v) - 2 for v in values], dtype=np.int64)
        self.start = np.cumsum([0] + [len(v) for v in values[:-1]]).astype(np.int64)
        self.values = np.concatenate(values)
        self.damping = np.concatenate(damping)
        # Per knot, the step to the next one (an axis' last knot gets a step never gathered).
        self.steps = np.concatenate([np.append(v[1:] - v[:-1], 0.0) for v in values])
        self.damping_steps = np.concatenate([np.append(d[1:] - d[:-1], 0.0) for d in damping])
        self.coupling = np.array([a.coupling_n_m2 for a in axes], dtype=float)
        self.cross = np.array([a.cross_n_m for a in axes], dtype=float)
        self.max_stiffness = np.array([a.max_stiffness_n_m for a in axes])
        self.force_lo = np.array([a.force_lo_n for a in axes])
        self.force_hi = np.array([a.force_hi_n for a in axes])
        self.last_knot = np.array([a.last_knot_m for a in axes])


def _packed(law: MemoryLaw) -> _PackedLaw:
    packed = law.__dict__.get("_packed")
    if packed is None:  # a frozen dataclass: the cache goes into the instance's dict directly
        packed = law.__dict__["_packed"] = _PackedLaw(law)
    return packed


def law_force_batch(law: MemoryLaw, pos_m: np.ndarray, vel_m_s: np.ndarray) -> np.ndarray:
    """g for many samples at once: p, ṗ (n, 3) → (n, 3), the same law as ``axis_force`` and
    the gates, row by row (so a row's force does not depend on the rows beside it), in a
    compiled loop (``shared.nima.kernels.memory.law_force``)."""
    from shared.nima.kernels.memory import law_force

    p = _packed(law)
    pos = np.ascontiguousarray(pos_m, dtype=float).reshape(-1, N_AXES)
    vel = np.ascontiguousarray(vel_m_s, dtype=float).reshape(-1, N_AXES)
    if len(pos) != len(vel):
        raise ValueError(f"law_force_batch: {len(pos)} positions and {len(vel)} velocities")
    out = np.empty((len(pos), N_AXES))
    law_force(pos, vel, p.anchor, p.first, p.spacing, p.last_segment, p.start, p.values, p.steps, p.damping,
              p.damping_steps, p.coupling, p.cross, p.max_stiffness, p.force_lo, p.force_hi, law.normal_axis,
              float(law.normal_sign), float(law.contact_n), p.last_knot, float(law.place_m), out)
    return out


# --------------------------------------------------------------------------- identification


def _difference_penalty(knots: int, order: int) -> np.ndarray:
    d = np.diff(np.eye(knots), n=order, axis=0)
    return d.T @ d


class MemoryIdentifier:
    """Forgetting least squares of the per-axis law over the current contact (module docstring).

    Feed every sample with ``add_batch(t, kin, force)`` (kinematics (p, ṗ, p̈) in the command
    frame); ``law()`` returns the current, projected law. O(K²) per batch, K knots.
    """

    def __init__(self, config: MemoryConfig | None = None) -> None:
        self.config = config or MemoryConfig()
        cfg = self.config
        self._k = cfg.knots
        self._u0 = -(self._k // 2) * cfg.knot_spacing_m
        self._width = (2 * self._k if cfg.damping else self._k) + 2 * N_AXES
        self._gram = np.zeros((N_AXES, self._width, self._width))
        self._cross = np.zeros((N_AXES, self._width))
        self._f_lo = np.zeros(N_AXES)
        self._f_hi = np.zeros(N_AXES)
        pen = np.zeros((self._width, self._width))
        pen[: self._k, : self._k] = cfg.smoothing * _difference_penalty(self._k, 2) + cfg.slope_ridge * _difference_penalty(self._k, 1)
        if cfg.damping:
            pen[self._k : 2 * self._k, self._k : 2 * self._k] = cfg.smoothing * _difference_penalty(self._k, 2) + cfg.slope_ridge * np.eye(self._k)
        self._penalty = pen + 1e-9 * np.eye(self._width)
        self._penalty[-2 * N_AXES:, -2 * N_AXES:] += cfg.slope_ridge * np.eye(2 * N_AXES)
        # The unknowns in the order that makes each axis' normal equations a band: a knot's
        # value beside its damping (a sample touches two neighbouring knots of each, the
        # smoothing couples a knot to the next two), then the coupling and cross terms, which
        # every sample touches: an arrowhead, solved on its envelope (``shared.nima.kernels.memory.envelope_solve``).
        knots = np.arange(self._k)
        banded = np.stack([knots, knots + self._k], axis=1).reshape(-1) if cfg.damping else knots
        self._band_order = np.ascontiguousarray(banded, dtype=np.int64)
        self._arrow_order = np.concatenate([banded, np.arange(self._width - 2 * N_AXES, self._width)]).astype(np.int64)
        self._anchor = np.zeros(3)
        self._onset = np.zeros(3)
        self._detector = ContactDetector(cfg.contact_on_n, cfg.contact_off_n)
        self._in_contact = False
        self._touched = False
        """Whether any contact began yet: the first one anchors every axis."""
        self._normal: int | None = None
        """The axis found one-sided at the last contact's end (the surface normal), if any."""
        self._t_last: float | None = None
        self._law = MemoryLaw.zero()
        self._dirty = False
        self._urgent = False
        """A contact began or ended since the last solve: solve at the next ``law()``."""
        self._solved_t: float | None = None

    @property
    def anchor_m(self) -> np.ndarray:
        return self._anchor.copy()

    @property
    def in_contact(self) -> bool:
        return self._in_contact

    def add_batch(self, t_s: np.ndarray, kin: np.ndarray, force_n: np.ndarray) -> None:
        t_s = np.asarray(t_s, dtype=float).reshape(-1)
        if not len(t_s):
            return
        kin = np.asarray(kin, dtype=float).reshape(len(t_s), 3, N_AXES)
        force_n = np.asarray(force_n, dtype=float).reshape(len(t_s), N_AXES)
        start = 0
        for i, touching in self._detector.transitions(t_s, force_n):
            self._accumulate(t_s[start:i], kin[start:i], force_n[start:i])
            start = i
            if touching:
                self._begin_contact(kin[i, 0])
            else:
                self._end_contact()
        self._accumulate(t_s[start:], kin[start:], force_n[start:])

    def _accumulate(self, t_s: np.ndarray, kin: np.ndarray, force_n: np.ndarray) -> None:
        from shared.nima.kernels.memory import accumulate_band

        if not len(t_s):
            return
        previous = self._t_last if self._t_last is not None else t_s[0]
        self._t_last = float(t_s[-1])
        if not self._touched:  # the first contact anchors and resets every axis: nothing before it counts
            return
        # Each sample weighs exp(−age/τ) at the batch's end; what was there before decays.
        decay = math.exp(-max(self._t_last - previous, 0.0) / self.config.forgetting_s)
        weights = np.exp(-(self._t_last - t_s) / self.config.forgetting_s)
        accumulate_band(self._gram, self._cross, np.ascontiguousarray(kin[:, 0, :] - self._anchor),
                        np.ascontiguousarray(kin[:, 1, :]), np.ascontiguousarray(force_n), weights, decay, self._u0,
                        self.config.knot_spacing_m, self._k, self.config.damping, _VELOCITY_SCALE_M_S,
                        _COUPLING_SCALE_M2, 1e-3)
        if self._in_contact:
            self._f_lo = np.minimum(self._f_lo, force_n.min(axis=0))
            self._f_hi = np.maximum(self._f_hi, force_n.max(axis=0))
        self._dirty = True

    def _begin_contact(self, onset_m: np.ndarray) -> None:
        """A new contact. Within ``same_place_m`` of the last onset it is the same place
        touched again: the law goes on. Elsewhere, the lateral axes start afresh from here (their
        zero is where the tool entered), and the normal axis keeps its law and anchor, the
        surface map, its past weighing ``new_place_weight`` from now on."""
        cfg = self.config
        self._in_contact = True
        first = not self._touched
        self._touched = True
        self._urgent = True
        if not first and float(np.linalg.norm(onset_m - self._onset)) <= cfg.same_place_m:
            self._dirty = True
            return
        self._onset = np.array(onset_m, dtype=float)
        for i in range(N_AXES):
            if i == self._normal and cfg.surface_map:
                self._gram[i] *= cfg.new_place_weight
                self._cross[i] *= cfg.new_place_weight
                continue
            self._gram[i] = 0.0
            self._cross[i] = 0.0
            self._f_lo[i] = self._f_hi[i] = 0.0
            self._anchor[i] = onset_m[i]
        self._dirty = True

    def _end_contact(self) -> None:
        """The contact ended: find its normal axis, the one whose force was largest and only
        ever pushed one way. Out of contact only that axis' law is published: a surface."""
        self._in_contact = False
        self._normal = self._find_normal()
        self._dirty = self._urgent = True

    def _find_normal(self) -> int | None:
        """The axis whose force was largest and only ever pushed one way, if there is one."""
        cfg = self.config
        big = np.maximum(np.abs(self._f_lo), np.abs(self._f_hi))
        small = np.minimum(np.abs(self._f_lo), np.abs(self._f_hi))
        dominant = int(np.argmax(big))
        one_sided = big[dominant] >= cfg.one_sided_min_n and small[dominant] <= cfg.one_sided_fraction * big[dominant]
        return dominant if one_sided else None

    def law(self) -> MemoryLaw:
        """The current law, projected (slopes, damping) and trimmed to the knots in use: solved
        again when a contact began or ended, or ``solve_every_s`` of samples after the last
        solve; otherwise the same object as before (which ``laws_differ`` knows at once)."""
        due = (self._urgent or self._solved_t is None or self._t_last is None
               or self._t_last - self._solved_t >= self.config.solve_every_s - 1e-6)  # sample times add up inexactly
        if self._dirty and due:
            self._law = self._solve()
            self._dirty = self._urgent = False
            self._solved_t = self._t_last
        return self._law

    def _solve(self) -> MemoryLaw:
        from shared.nima.kernels.memory import envelope_solve

        cfg = self.config
        axes = []
        normal = self._find_normal() if self._in_contact else self._normal
        for i in range(N_AXES):
            diag = np.einsum("ii->i", self._gram[i])[: self._k]
            if not (self._in_contact or (i == self._normal and cfg.surface_map)) or not np.any(diag > 1e-6):
                axes.append(MemoryAxis.zero(cfg.knot_spacing_m))
                continue
            gram = self._gram[i] + self._penalty
            # The normal force is the indentation's: the terms that couple an axis to the
            # others' motion are the lateral drag's, and on the normal axis they would only
            # soak up whatever the hand happened to do sideways while pressing.
            order = self._band_order if i == normal else self._arrow_order
            theta = np.zeros(self._width)
            if not envelope_solve(gram, self._cross[i], order, theta):  # not positive definite to rounding
                theta[order] = np.linalg.solve(gram[np.ix_(order, order)], self._cross[i, order])
            axes.append(self._project(theta, diag, self._f_lo[i], self._f_hi[i]))
        sign = 1.0 if normal is None or self._f_hi[normal] >= -self._f_lo[normal] else -1.0
        return MemoryLaw(tuple(axes), anchor_m=tuple(float(a) for a in self._anchor), in_contact=self._in_contact,  # type: ignore[arg-type]
                         normal_axis=-1 if normal is None else normal, normal_sign=sign, contact_n=cfg.contact_off_n,
                         place_m=cfg.same_place_m)

    def _project(self, theta: np.ndarray, weight: np.ndarray, f_lo: float, f_hi: float) -> MemoryAxis:
        """Slopes into [−k_max, 0] (re-integrated from the best-supported knot), damping into
        [0, b_max]; trimmed to one knot beyond the data on each side (straight beyond)."""
        cfg = self.config
        h = cfg.knot_spacing_m
        theta = np.where(np.isfinite(theta), theta, 0.0)
        values = theta[: self._k]
        slopes = clip((values[1:] - values[:-1]) / h, -cfg.max_stiffness_n_m, 0.0)
        r = int(np.argmax(weight))
        curve = np.concatenate([[0.0], np.cumsum(slopes * h)])
        curve += values[r] - curve[r]
        curve = clip(curve, -_MAX_KNOT_FORCE_N, _MAX_KNOT_FORCE_N)
        damping = (clip(theta[self._k : 2 * self._k] / _VELOCITY_SCALE_M_S, 0.0, cfg.max_damping_n_s_m)
                   if cfg.damping else np.zeros(self._k))
        # Bounded far inside the wire's limits: c is clamped to k_max when rendered anyway, and
        # a lateral force from another axis' u steeper than k_max is not a drag.
        k_max = cfg.max_stiffness_n_m
        coupling = tuple(min(max(x / _COUPLING_SCALE_M2, -1e8), 1e8) for x in theta[-2 * N_AXES : -N_AXES].tolist())
        cross = tuple(min(max(x / 1e-3, -k_max), k_max) for x in theta[-N_AXES:].tolist())
        used = np.flatnonzero(weight > 1e-3 * weight.max())
        first, last = max(int(used[0]) - 1, 0), min(int(used[-1]) + 1, self._k - 1)  # ≥ 2 knots: K ≥ 5
        sl = slice(first, last + 1)
        # Past the deepest indentation the curve continues straight, so the force may grow
        # beyond what was measured, to twice it on each side; on a side where no force of that
        # sign was measured (above a surface) it stays at zero: the law never pulls there.
        return MemoryAxis(first_knot_m=self._u0 + first * h, spacing_m=h,
                          force_n=tuple(curve[sl].tolist()), damping_n_s_m=tuple(damping[sl].tolist()),
                          force_lo_n=2.0 * float(min(f_lo, 0.0)), force_hi_n=2.0 * float(max(f_hi, 0.0)),
                          coupling_n_m2=coupling, cross_n_m=cross, max_stiffness_n_m=cfg.max_stiffness_n_m)
