"""The tip-force extractor network as a follower extractor (same interface as the nominal one).

The network was trained on readings of a particular rig, offset included, so there is nothing
to tare; quaternion signs are kept continuous sample to sample, as in training.
"""

from __future__ import annotations

import numpy as np

from follower.tfe.inference import NumpyTFE


class TFEExtractor:
    tared = True

    def __init__(self, model: NumpyTFE) -> None:
        self.model = model
        self._last_quat: np.ndarray | None = None
        self._x = np.zeros(model.n_inputs)

    @classmethod
    def load(cls, path) -> "TFEExtractor":
        return cls(NumpyTFE.load(path))

    def add_tare_sample(self, raw_n: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Nothing to tare: the network has learnt the rig's offset."""

    def finish_tare(self) -> None:
        """Nothing to tare: the network has learnt the rig's offset."""

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray) -> np.ndarray:
        q = np.asarray(quat_wxyz, dtype=float)
        if self._last_quat is not None and float(np.dot(q, self._last_quat)) < 0.0:
            q = -q
        self._last_quat = q
        self._x[:3] = raw_n
        self._x[3:7] = q
        if len(self._x) == 10:  # a network trained with the tip velocity
            self._x[7:] = tip_vel_m_s
        return np.asarray(self.model.predict(self._x), dtype=float).copy()
