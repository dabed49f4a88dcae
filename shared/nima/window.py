"""Rolling-window NIMA identification (thesis §2.3.3): N = 1…5 over the last ``window_s``.

**Order selection.** The models are nested, so the window's own residual always prefers N = 5.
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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from shared.motion import MotionDefinition
from shared.nima.contact import ContactDetector
from shared.nima.features import DEFAULT_FEATURE_SCALE, MAX_ORDER, N_AXES, N_FEATURES, N_QUANTITIES, PARAM_LIMIT
from shared.nima.memory import MemoryConfig
from shared.nima.least_squares import SufficientStats, polynomial_ranges, residual_sse, solve_all_orders
from shared.nima.model import AxisModel, ImpedanceModel

class ModelKind(str, Enum):
    NIMA = "nima"
    MEMORY = "memory"
    NIMA_MEMORY = "nima+memory"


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
    model: ModelKind = ModelKind.NIMA_MEMORY
    """What is identified and sent: the window's polynomial (``nima``, the thesis), the
    long-memory law alone (``memory``), or the law with the window on its residual
    (``nima+memory``); see ``shared.nima.layers``."""
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    """The long-memory layer's knots, forgetting and bounds (its contact thresholds are these)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "selection", Selection(self.selection))
        object.__setattr__(self, "model", ModelKind(self.model))
        object.__setattr__(self, "memory", replace(self.memory, contact_on_n=self.contact_on_n, contact_off_n=self.contact_off_n))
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


_TIME_TOL_S = 1e-9
_CANCELLATION = 1e-8
"""Smallest share of its added mass a Gram diagonal entry may keep before it is recomputed."""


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
        self._contact = ContactDetector(self.config.contact_on_n, self.config.contact_off_n)
        self._have_reference = False
        self._removed_since_rebuild = 0
        self._added_diag = np.zeros((N_AXES, N_FEATURES))
        """Σ of the Gram diagonal's increments since the last rebuild: the scale of its rounding."""
        self._t_last: float | None = None
        self._ridge = np.zeros(N_AXES)
        self._samples_added = 0

    # -- state

    @property
    def reference_pos_m(self) -> np.ndarray:
        return self._reference.copy()

    @property
    def in_contact(self) -> bool:
        return self._contact.in_contact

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
        """(n, 3 q, 3 axes) motion → (n, 3 axes, 15) scaled features (``augmented_state`` of the
        basis, compiled: ``shared.nima.kernels.window.features``)."""
        from shared.nima.kernels.window import features

        reference = self._reference if self.motion_def is MotionDefinition.CONTACT_ONSET else np.zeros(N_AXES)
        phi = np.empty((len(motion), N_AXES, N_FEATURES))
        features(np.ascontiguousarray(motion, dtype=float), np.ascontiguousarray(reference, dtype=float), self._scale, phi)
        return phi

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
        anchor_moved = self.motion_def is MotionDefinition.CONTACT_ONSET and self._update_contact(t_s, motion, force_n)
        phi = self._features(motion)
        ring = self._ring
        ring.push(t_s, motion, force_n, phi)
        self._samples_added += len(t_s)
        if not anchor_moved:
            terms = SufficientStats.batch_terms(phi, force_n)
            self._added_diag += np.einsum("...ii->...i", terms[0])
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
        if anchor_moved or self._removed_since_rebuild >= max(ring.count, 1) or self._cancelled():
            self._rebuild()

    def _update_contact(self, t_s: np.ndarray, motion: np.ndarray, force_n: np.ndarray) -> bool:
        """Hysteresis contact detector over a batch; True when the anchor moved (rebuild)."""
        moved = False
        if not self._have_reference:
            self._reference = motion[0, 0].copy()
            self._have_reference = moved = True
        for i, touching in self._contact.transitions(t_s, force_n):
            if touching:
                moved = True
                self._reference = motion[i, 0].copy()
        return moved

    def _cancelled(self) -> bool:
        """Whether down-dating has left a Gram diagonal entry mostly rounding error.

        When the hand stops, the samples of the motion leave the window and Σü^10 falls from
        ~1e-7 per sample to ~1e-30: what remains of the running sum is then the rounding of the
        large terms subtracted, which can make the equilibrated matrix indefinite and the solve
        fail (all-zero parameters while the hand holds still in contact). A diagonal entry below
        ``_CANCELLATION`` of what was added to it since the last rebuild has lost more than half
        of its float64 digits: rebuild from the stored rows.
        """
        diag = np.einsum("...ii->...i", self._stats.gram)
        return bool(np.any(diag < _CANCELLATION * self._added_diag))

    def _rebuild(self) -> None:
        """Recompute features and statistics of every stored sample from scratch."""
        ring = self._ring
        _, motion, force, _ = ring.window()
        phi = self._features(motion)
        ring.set_phi(phi)
        self._stats = SufficientStats.from_rows(phi, force)
        self._hold_stats = SufficientStats.from_rows(phi[self._holdout_first :], force[self._holdout_first :])
        self._removed_since_rebuild = 0
        self._added_diag = np.einsum("...ii->...i", self._stats.gram).copy()

    # -- the model

    def support(self, offset_n: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per axis: basis lo/hi (3 axes, 3 quantities) SI, always containing 0; force lo/hi
        (of the force less ``offset_n``, one row per window sample, when given)."""
        return self._window_pass(offset_n)[2:]

    def window_motion(self) -> np.ndarray:
        """(n, 3 quantities, 3 axes) motion of the window's samples, oldest first (a view)."""
        return self._ring.window()[1]

    @property
    def first_sample_index(self) -> int:
        """The index, counted over every sample ever added, of the window's oldest one: a row
        of ``window_motion`` is the same sample as long as its index is."""
        return self._samples_added - self._ring.count

    def _window_pass(self, offset_n: np.ndarray | None) -> tuple[SufficientStats, SufficientStats, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The window's and the holdout's statistics of f − offset instead of f, and the support
        (``support``), in one pass over the stored rows (``kernels.window.window_pass``).

        Σφφᵀ does not depend on the force; Σφf and Σf² are corrected from the stored rows, so
        the residual of a layer that changes with every identification is fitted exactly.
        """
        from shared.nima.kernels.window import window_pass

        if not self._ring.count:
            z = np.zeros((N_AXES, N_QUANTITIES))
            return self._stats, self._hold_stats, z, z.copy(), np.zeros(N_AXES), np.zeros(N_AXES)
        _, motion, force, phi = self._ring.window()
        offset = np.zeros_like(force) if offset_n is None else np.ascontiguousarray(offset_n, dtype=float)
        if offset.shape != force.shape:
            raise ValueError(f"offset_n: one row per window sample ({force.shape}), got {offset.shape}")
        out = []
        for stats in (self._stats, self._hold_stats):
            adjusted = SufficientStats()
            adjusted.gram, adjusted.n = stats.gram, stats.n
            adjusted.cross, adjusted.ff = stats.cross.copy(), stats.ff.copy()
            out.append(adjusted)
        lo, hi = np.empty((N_QUANTITIES, N_AXES)), np.empty((N_QUANTITIES, N_AXES))
        f_lo, f_hi = np.empty(N_AXES), np.empty(N_AXES)
        reference = self._reference if self.motion_def is MotionDefinition.CONTACT_ONSET else np.zeros(N_AXES)  # u = p - anchor
        window_pass(np.ascontiguousarray(motion), np.ascontiguousarray(force), offset, np.ascontiguousarray(phi),
                    self._holdout_first, np.ascontiguousarray(reference, dtype=float), lo, hi, f_lo, f_hi,
                    out[0].cross, out[0].ff, out[1].cross, out[1].ff)
        if offset_n is None:  # the statistics as they are: f − 0 is f, but Σ(2f − 0)·0 is no rounding
            out = [self._stats, self._hold_stats]
        else:
            for adjusted in out:
                np.maximum(adjusted.ff, 0.0, out=adjusted.ff)
        return (out[0], out[1], np.minimum(lo, 0.0).T, np.maximum(hi, 0.0).T,
                np.minimum(f_lo, 0.0), np.maximum(f_hi, 0.0))

    def identify(self, offset_n: np.ndarray | None = None) -> tuple[ImpedanceModel, dict]:
        """The model of the current window and the per-order scores behind its choice.

        ``offset_n`` (one row per window sample, oldest first, as ``window_motion``): a force
        another layer already explains; the window then fits the residual f − offset.

        Returns (model, info) with info = {"scores": (3, 5) selection score per axis and order
        (inf where not eligible), "rmse_n": (3, 5) window fit RMSE}.
        """
        cfg = self.config
        stats, hold_stats, lo, hi, f_lo, f_hi = self._window_pass(offset_n)
        n = stats.n
        ridge = self._ridge
        if cfg.selection is Selection.HOLDOUT:
            # The whole window (the model to send) and its training part (to score) in one batch.
            both = SufficientStats.stack([stats, stats.minus(hold_stats)])
            full, trained = solve_all_orders(both, cfg, ridge)
            scores = residual_sse(hold_stats, trained)
        else:
            full = solve_all_orders(stats, cfg, ridge)
        sse_full = residual_sse(stats, full)
        rmse = np.sqrt(sse_full / max(n, 1))
        # The next window's ridge from this one's noise-to-signal ratio: the noise level changes
        # slowly, and estimating it from the model just solved saves a second factorisation.
        ff = stats.ff
        ratio = np.where(ff > 0, sse_full[:, MAX_ORDER - 1] / np.where(ff > 0, ff, 1.0), 0.0)
        self._ridge = cfg.ridge_scale * np.clip(ratio, 0.0, 1.0)
        if cfg.selection is Selection.BIC:
            k = N_QUANTITIES * np.arange(1, MAX_ORDER + 1)
            scores = max(n, 1) * np.log(sse_full / max(n, 1) + 1e-300) + k[None, :] * math.log(max(n, 2))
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
        return self._model(tuple(axes)), {"scores": scores, "rmse_n": rmse}

    def zero_model(self) -> ImpedanceModel:
        """A model of this window's anchor and timing with no polynomial, without solving."""
        return self._model((AxisModel.zero(), AxisModel.zero(), AxisModel.zero()))

    def _model(self, axes: tuple[AxisModel, AxisModel, AxisModel]) -> ImpedanceModel:
        return ImpedanceModel(
            axes=axes,
            window_end_s=self._t_last if self._t_last is not None else 0.0,
            window_s=self.config.window_s,
            motion_def=self.motion_def,
            increment_s=self.increment_s,
            reference_pos_m=self._reference.copy(),
            feature_scale=self._scale.copy(),
        )

    def _choose(self, scores: np.ndarray) -> int:
        finite = [(scores[o - 1], o) for o in self.config.orders if np.isfinite(scores[o - 1])]
        if not finite:
            return self.config.orders[0]
        best = min(s for s, _ in finite)
        if self.config.selection is Selection.BIC:
            return min(o for s, o in finite if s == best)
        bound = best * (1.0 + self.config.selection_tolerance) + 1e-12
        return min(o for s, o in finite if s <= bound)
