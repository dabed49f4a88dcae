"""The follower's model of the contact, in one or two layers (``IdentifyConfig.model``).

``nima``         the thesis: the window's polynomial alone (IMA is this with N = 1).
``memory``       the long-memory law alone (``shared.nima.memory``).
``nima+memory``  the law, and the window's polynomial fitted to what the law leaves: the
                 rate- and history-dependent residual. The leader renders the sum.

Both layers find contacts with the same hysteresis detector on the same samples; the law
carries its own per-axis anchor (a one-sided axis keeps the surface it found). The window fits the residual of the law *as it is now*,
recomputed over the window's stored samples at each identification, so the two halves of a
model always belong together.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from shared.motion import MotionDefinition
from shared.nima.memory import MemoryIdentifier, law_force_batch
from shared.nima.model import ImpedanceModel
from shared.nima.window import IdentifyConfig, Identifier, ModelKind


class ContactModelIdentifier:
    """Feed every sample with ``add_batch``; ``identify()`` returns (model, info) like
    ``Identifier.identify``, the model carrying the long-memory law when configured."""

    def __init__(self, config: IdentifyConfig | None = None,
                 motion_def: MotionDefinition = MotionDefinition.CONTACT_ONSET, increment_s: float = 0.3) -> None:
        self.config = config or IdentifyConfig()
        self.kind = self.config.model
        self.motion_def = MotionDefinition(motion_def)
        if self.kind is not ModelKind.NIMA and self.motion_def is not MotionDefinition.CONTACT_ONSET:
            raise ValueError(f"model {self.kind.value!r} needs the contact_onset motion definition: "
                             "the long-memory law is a function of the indentation since contact onset")
        self.window = Identifier(self.config, self.motion_def, increment_s)
        self.memory = MemoryIdentifier(self.config.memory) if self.kind is not ModelKind.NIMA else None
        self._offset: tuple[object, int, np.ndarray] | None = None
        """(law, index of the first row, the law's force on the window's rows) of the last
        identification: while the law is the same object, only the rows added since are new."""

    @property
    def reference_pos_m(self) -> np.ndarray:
        return self.window.reference_pos_m

    @property
    def in_contact(self) -> bool:
        return self.window.in_contact

    def add(self, t_s: float, motion: np.ndarray, force_n: np.ndarray) -> None:
        self.add_batch(np.array([t_s], dtype=float), np.asarray(motion, dtype=float)[None], np.asarray(force_n, dtype=float)[None])

    def add_batch(self, t_s: np.ndarray, motion: np.ndarray, force_n: np.ndarray) -> None:
        """m samples in time order: t (m,), motion (m, 3, 3) as ``Identifier.add_batch``, force (m, 3)."""
        self.window.add_batch(t_s, motion, force_n)
        if self.memory is not None:
            self.memory.add_batch(t_s, motion, force_n)

    def identify(self) -> tuple[ImpedanceModel, dict]:
        """(model, info); info is the window's (``Identifier.identify``), empty for ``memory``."""
        if self.memory is None:
            return self.window.identify()
        law = self.memory.law()
        if self.kind is ModelKind.MEMORY:  # the window only keeps the anchor and the time
            return replace(self.window.zero_model(), memory=law), {}
        model, info = self.window.identify(offset_n=self._law_offset(law))
        return replace(model, memory=law), info

    def _law_offset(self, law) -> np.ndarray:
        """The law's force on every window row, oldest first. ``law_force_batch`` computes a
        row the same whatever rows are beside it, so rows the last identification already
        computed with this same law are taken from it: a law is solved every 20 ms, a model
        made every 10 ms, and the window's 600 rows gain only 20 between two models."""
        motion = self.window.window_motion()
        first = self.window.first_sample_index
        cached = self._offset
        if cached is not None and cached[0] is law and cached[1] <= first:
            old = cached[2][first - cached[1]:]
            if len(old) <= len(motion):
                new = motion[len(old):]
                offset = np.concatenate([old, law_force_batch(law, new[:, 0, :], new[:, 1, :])])
                self._offset = (law, first, offset)
                return offset
        offset = law_force_batch(law, motion[:, 0, :], motion[:, 1, :])
        self._offset = (law, first, offset)
        return offset
