"""Where a contact begins and ends: a hysteresis detector on the measured force's magnitude.

Both model layers anchor at the contact it finds: the window's u = p − p_ref and the
long-memory law's indentation are measured from the commanded position at the sample whose
force first reached ``contact_on_n``. The contact ends once the force has stayed below
``contact_off_n`` for ``off_dwell_s``: a light touch held still (0.2 N under 0.03 N of
sensor noise per axis) dips below the threshold for a sample now and then, and must not end
the contact each time — that would drop the lateral drag and re-anchor the window.
"""

from __future__ import annotations

import math

import numpy as np

OFF_DWELL_S = 0.01
"""How long the force must stay below the off threshold before a contact ends: 20 samples at
2 kHz, far longer than a noise dip, far shorter than any lift-off a hand makes."""


class ContactDetector:
    """The detector's state across batches: in contact or not, and since when the force has
    been below the off threshold."""

    def __init__(self, on_n: float, off_n: float, off_dwell_s: float = OFF_DWELL_S) -> None:
        self.on_n, self.off_n, self.off_dwell_s = on_n, off_n, off_dwell_s
        self.in_contact = False
        self._below_since_s = math.inf

    def transitions(self, t_s: np.ndarray, force_n: np.ndarray) -> list[tuple[int, bool]]:
        """(sample index, in contact after it) wherever the state changes in this batch of
        samples at times ``t_s`` (m,) with forces ``force_n`` (m, 3)."""
        magnitudes = np.sqrt(np.einsum("ij,ij->i", force_n, force_n)).tolist()
        times = np.asarray(t_s, dtype=float).tolist()
        out = []
        for i, magnitude in enumerate(magnitudes):
            if not self.in_contact:
                if magnitude >= self.on_n:
                    self.in_contact, self._below_since_s = True, math.inf
                    out.append((i, True))
            elif magnitude >= self.off_n:
                self._below_since_s = math.inf
            elif self._below_since_s == math.inf:
                self._below_since_s = times[i]
            if self.in_contact and times[i] - self._below_since_s >= self.off_dwell_s:
                self.in_contact, self._below_since_s = False, math.inf
                out.append((i, False))
        return out
