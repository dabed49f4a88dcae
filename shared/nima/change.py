"""When a new model is worth sending: the leader would feel the difference (Weber's law).

Each layer is compared where it is rendered: the window's polynomial over the window's
support box, the long-memory law over its knots (``_law_probes``).
"""

from __future__ import annotations

import numpy as np

from shared.nima.features import N_AXES, N_QUANTITIES
from shared.nima.memory import MemoryLaw, law_force_batch
from shared.nima.model import ImpedanceModel, window_force_batch

_LAW_POINTS_PER_AXIS = 5
"""Probe positions per axis across a law's knots (5³ points, each at three velocities)."""
_LAW_GRID = np.indices((_LAW_POINTS_PER_AXIS,) * N_AXES).reshape(N_AXES, -1)
"""Per axis, the index of each grid point's position along it (the grid in C order)."""
_LAW_STEPS = np.arange(_LAW_POINTS_PER_AXIS, dtype=float)[None, :]
_LAW_AXES = np.arange(N_AXES)[:, None]
_SUPPORT_PICKS = np.array(np.meshgrid(range(3), range(3), range(3), indexing="ij")).reshape(N_QUANTITIES, -1).T
"""(27, quantity): low, zero or high of each quantity, every combination."""


def _support_probes(model: ImpedanceModel) -> np.ndarray:
    """27 bases on each axis' support box (low, zero, high of each quantity), shared by the
    axes: (27, 3 quantities, 3 axes)."""
    lo = np.array([axis.support_lo for axis in model.axes]).T  # (quantity, axis)
    hi = np.array([axis.support_hi for axis in model.axes]).T
    picks = np.stack([lo, np.zeros_like(lo), hi])  # (pick, quantity, axis)
    return picks[_SUPPORT_PICKS, np.arange(N_QUANTITIES)[None, :], :]


def perceptibly_different(new: ImpedanceModel, old: ImpedanceModel | None, jnd_fraction: float = 0.08, floor_n: float = 0.05) -> bool:
    """Whether the leader would feel the change from ``old`` to ``new``.

    Both models are evaluated over the new model's support; a change is felt when some force
    differs by more than the just-noticeable difference, ``jnd_fraction`` of the old force
    (Weber fraction of force perception, 7–10 %), or ``floor_n`` near zero force. A new
    anchor or a new order always counts; so does a long-memory law that appears, goes, changes
    its anchor, its normal axis or its contact state, or whose force differs so over its knots.
    """
    return change_felt(new, old, jnd_fraction, floor_n) is not None


def change_felt(new: ImpedanceModel, old: ImpedanceModel | None, jnd_fraction: float = 0.08,
                floor_n: float = 0.05) -> str | None:
    """What of ``perceptibly_different``'s rule the change from ``old`` to ``new`` breaks first:
    "model" (no old one, a new order or anchor), "window" or "law"; None when nothing is felt.
    The law is compared only when nothing before it was felt."""
    if old is None or old.orders != new.orders or not np.array_equal(old.reference_pos_m, new.reference_pos_m):
        return "model"
    probes = _support_probes(new)
    if _felt(window_force_batch(new, probes), window_force_batch(old, probes), jnd_fraction, floor_n):
        return "window"
    return "law" if laws_differ(new, old, jnd_fraction, floor_n) else None


def _felt(f_new: np.ndarray, f_old: np.ndarray, jnd_fraction: float, floor_n: float) -> bool:
    return bool(np.any(np.abs(f_new - f_old) > np.maximum(jnd_fraction * np.abs(f_old), floor_n)))


def laws_differ(new: ImpedanceModel, old: ImpedanceModel, jnd_fraction: float = 0.08, floor_n: float = 0.05) -> bool:
    """Whether the leader would feel ``old``'s long-memory law replaced by ``new``'s (the law
    alone; ``perceptibly_different`` covers the window too)."""
    a, b = new.memory, old.memory
    if a is b:  # the same law (not solved again since): nothing to feel
        return False
    if a is None or b is None:
        return (a is None) != (b is None)
    if (a.anchor_m, a.normal_axis, a.normal_sign, a.in_contact) != (b.anchor_m, b.normal_axis, b.normal_sign, b.in_contact):
        return True
    pos, vel = _law_probes(a, new)
    return _felt(law_force_batch(a, pos, vel), law_force_batch(b, pos, vel), jnd_fraction, floor_n)


def _law_probes(law: MemoryLaw, model: ImpedanceModel) -> tuple[np.ndarray, np.ndarray]:
    """Positions on a grid over the law's knots, each at rest and at the window's lowest and
    highest velocity: where the leader will render this law."""
    start = np.array([a + axis.first_knot_m for a, axis in zip(law.anchor_m, law.axes)])
    stop = np.array([a + axis.last_knot_m for a, axis in zip(law.anchor_m, law.axes)])
    # np.linspace(start, stop, 5) per axis, its arithmetic: i·step + start, the last point stop
    spans = _LAW_STEPS * ((stop - start) / (_LAW_POINTS_PER_AXIS - 1))[:, None] + start[:, None]
    spans[:, -1] = stop
    grid = spans[_LAW_AXES, _LAW_GRID].T  # (125, 3)
    n = len(grid)
    pos = np.concatenate([grid, grid, grid])
    vel = np.zeros_like(pos)
    vel[n : 2 * n] = [ax.support_lo[1] for ax in model.axes]
    vel[2 * n :] = [ax.support_hi[1] for ax in model.axes]
    return pos, vel
