"""The identified impedance model the leader renders: per axis m_i, its order and support.

**Support.** The model carries the box of (u, u̇, ü) the window saw (always containing 0)
and the range of force it measured; the leader clamps the basis into the box and the force
into the range, so a degree-5 polynomial is never evaluated where it was not fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from shared.motion import MotionDefinition, anchored_basis
from shared.nima.memory import MemoryLaw, axis_force, coupling_stiffness, cross_force, lateral_gate, place_gate
from shared.nima.features import DEFAULT_FEATURE_SCALE, MAX_ORDER, N_AXES, N_QUANTITIES

@dataclass(frozen=True)
class AxisModel:
    """The identified impedance of one axis: m_i, its order and where it holds."""

    order: int
    params: np.ndarray
    """3·order coefficients in newtons per scaled feature, ordered as ``augmented_state``."""
    support_lo: np.ndarray
    """Lowest u [m], u̇ [m/s], ü [m/s²] seen in the window (≤ 0)."""
    support_hi: np.ndarray
    """Highest u [m], u̇ [m/s], ü [m/s²] seen in the window (≥ 0)."""
    force_lo_n: float
    force_hi_n: float
    fit_rmse_n: float

    @staticmethod
    def zero(order: int = 1) -> "AxisModel":
        return AxisModel(order, np.zeros(3 * order), np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class _PackedModel:
    """Plain-float copies of a model for the haptic loop."""

    horner: list[list[list[float]]]  # [axis][quantity] -> coefficients, highest power first
    lo_list: list[list[float]]  # [axis][quantity] SI
    hi_list: list[list[float]]
    inv_scale_list: list[float]
    force_lo_list: list[float]
    force_hi_list: list[float]
    reference_list: list[float]


@dataclass(frozen=True)
class ImpedanceModel:
    """M with everything the leader needs to render it against its own motion."""

    axes: tuple[AxisModel, AxisModel, AxisModel]
    window_end_s: float = 0.0
    window_s: float = 0.3
    motion_def: MotionDefinition = MotionDefinition.CONTACT_ONSET
    increment_s: float = 0.3
    reference_pos_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    feature_scale: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_FEATURE_SCALE))
    memory: MemoryLaw | None = None
    """The long-memory law rendered beneath the polynomial (``contact_onset`` only), or None."""

    @property
    def orders(self) -> tuple[int, int, int]:
        return tuple(a.order for a in self.axes)  # type: ignore[return-value]

    @cached_property
    def packed(self) -> "_PackedModel":
        """The model as padded arrays, for evaluation inside the 1 kHz loop."""
        horner = [
            [[float(c) for c in np.asarray(a.params, dtype=float)[j::N_QUANTITIES][::-1]] for j in range(N_QUANTITIES)]
            for a in self.axes
        ]
        return _PackedModel(
            horner=horner,
            lo_list=[[float(x) for x in a.support_lo] for a in self.axes],
            hi_list=[[float(x) for x in a.support_hi] for a in self.axes],
            inv_scale_list=[1.0 / float(x) for x in self.feature_scale],
            force_lo_list=[float(a.force_lo_n) for a in self.axes],
            force_hi_list=[float(a.force_hi_n) for a in self.axes],
            reference_list=[float(x) for x in self.reference_pos_m],
        )

    @cached_property
    def batch_arrays(self) -> tuple[np.ndarray, ...]:
        """``packed`` as arrays for ``window_force_batch``'s kernel: the Horner coefficients
        (axes, quantities, MAX_ORDER), highest power first and led by zeros, the support's lo and
        hi (axes, quantities), 1 / the feature scale and the force range (axes,)."""
        p = self.packed
        horner = np.zeros((N_AXES, N_QUANTITIES, MAX_ORDER))
        for i, axis in enumerate(p.horner):
            for j, coefficients in enumerate(axis):
                if coefficients:
                    horner[i, j, MAX_ORDER - len(coefficients):] = coefficients
        return (horner, np.array(p.lo_list), np.array(p.hi_list), np.array(p.inv_scale_list),
                np.array(p.force_lo_list), np.array(p.force_hi_list))

    @staticmethod
    def zero(**kwargs) -> "ImpedanceModel":
        return ImpedanceModel(axes=(AxisModel.zero(), AxisModel.zero(), AxisModel.zero()), **kwargs)


def evaluate(model: ImpedanceModel, basis: np.ndarray) -> np.ndarray:
    """clamp(M · X): the force [N] the model predicts for the basis (u, u̇, ü) × (x, y, z).

    ``basis`` has shape (3 quantities, 3 axes) in SI units. Each quantity is clamped into the
    window's support before the polynomial is evaluated, each axis force into the window's
    measured force range. Zero basis gives exactly zero force (the model has no intercept).
    A long-memory law adds its own force, g(u, u̇), clamped into its own range.
    """
    window, memory = evaluate_layers(model, basis)
    return np.array(window) + np.array(memory)


def window_force_batch(model: ImpedanceModel, bases: np.ndarray) -> np.ndarray:
    """The window's force for many bases at once: (n, 3 quantities, 3 axes) → (n, 3), the
    leader's own arithmetic (``evaluate_layers``' window part, bit for bit), compiled
    (``shared.nima.kernels.window.window_force``)."""
    from shared.nima.kernels.window import window_force

    bases = np.ascontiguousarray(bases, dtype=float).reshape(-1, N_QUANTITIES, N_AXES)
    out = np.empty((len(bases), N_AXES))
    window_force(bases, *model.batch_arrays, out)
    return out


def _window_force(packed: "_PackedModel", rows: list[list[float]]) -> list[float]:
    # Plain floats and Horner's rule: for 9 polynomials of degree ≤ 5 this is several times
    # faster than numpy's per-call overhead, which matters inside the 1 kHz loop.
    out = [0.0, 0.0, 0.0]
    for i in range(N_AXES):
        total = 0.0
        for j in range(N_QUANTITIES):
            x = min(max(rows[i][j], packed.lo_list[i][j]), packed.hi_list[i][j]) * packed.inv_scale_list[j]
            acc = 0.0
            for c in packed.horner[i][j]:  # highest power first
                acc = (acc + c) * x
            total += acc
        out[i] = min(max(total, packed.force_lo_list[i]), packed.force_hi_list[i])
    return out


def evaluate_layers(model: ImpedanceModel, basis: np.ndarray) -> tuple[list[float], list[float]]:
    """The window's and the long-memory law's force, each per axis (zeros without a law)."""
    rows = np.asarray(basis, dtype=float).T.tolist()
    packed = model.packed
    out = _window_force(packed, rows)
    memory = model.memory
    if memory is None:
        return out, [0.0, 0.0, 0.0]
    # u of the law = p − anchor = u + reference − anchor
    reference, anchor = packed.reference_list, memory.anchor_m
    u = [rows[i][0] + reference[i] - anchor[i] for i in range(N_AXES)]
    law = [axis_force(axis, u[i], rows[i][1], coupling_stiffness(axis, u), cross_force(axis, u))
           for i, axis in enumerate(memory.axes)]
    normal = memory.normal_axis
    gate = lateral_gate(memory, law[normal]) * place_gate(memory, u) if normal >= 0 else 1.0
    return out, [law[i] if i == normal else gate * law[i] for i in range(N_AXES)]


def leader_basis(model: ImpedanceModel, kinematics: np.ndarray, increment_basis: np.ndarray | None) -> np.ndarray:
    """The leader's (u, u̇, ü) for this model's motion definition.

    ``kinematics`` is the device's (p, ṗ, p̈) now; ``increment_basis`` its (p, ṗ, p̈) now minus
    ``increment_s`` ago. Both (3, 3); the latter is read only for an ``increment`` model.
    """
    if model.motion_def is MotionDefinition.INCREMENT:
        return np.asarray(increment_basis, dtype=float)
    return anchored_basis(kinematics, model.reference_pos_m)
