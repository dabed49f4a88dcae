"""Trained tip-force extractors as follower extractors (the interface of the nominal one).

``TFEExtractor`` runs an exported network: the thesis' network of the current sample, or the
temporal TFE, which keeps its own history (``follower.tfe.features``) and must therefore be
called once per sensor sample, in order, at the rate it was trained for. ``PhysicsExtractor``
runs a fitted physics baseline. ``load_extractor`` opens either kind of file.

A network fitted on readings of a particular rig learnt its offset, so there is nothing to tare.
A rig-independent one (a ``tare`` in its file: trained across rig draws, ``nima train-tfe
--rigs``) reads tared readings: the follower tares it at rest as it tares the nominal
compensation (``follower.tip_force.NominalTare``), and it subtracts that offset from every
reading. Quaternion signs are kept continuous sample to sample, as in training.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from follower.tfe.inference import NumpyTFE


class _NothingToTare:
    tared = True

    def add_tare_sample(self, raw_n: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Nothing to tare: the extractor has learnt the rig's offset."""

    def finish_tare(self) -> None:
        """Nothing to tare: the extractor has learnt the rig's offset."""


class TFEExtractor(_NothingToTare):
    def __init__(self, model: NumpyTFE) -> None:
        self.model = model
        tare = model.params.tare
        self._tare = None
        if tare is not None:
            from follower.tip_force import NominalTare

            self._tare = NominalTare(float(tare["tool_mass_kg"]))
        self._offset_n = np.zeros(3)
        self._last_quat: np.ndarray | None = None
        self._x = np.zeros(model.n_inputs)
        self.features = None
        if model.params.history is not None:
            from follower.tfe.features import HistorySpec, TemporalFeatures

            # the features are written straight into the network's input
            self.features = TemporalFeatures(HistorySpec.from_dict(model.params.history), out=model.input)

    @classmethod
    def load(cls, path) -> "TFEExtractor":
        return cls(NumpyTFE.load(path))

    @property
    def temporal(self) -> bool:
        return self.features is not None

    @property
    def tared(self) -> bool:
        return self._tare is None or self._tare.tared

    def add_tare_sample(self, raw_n: np.ndarray, quat_wxyz: np.ndarray) -> None:
        if self._tare is not None:
            self._tare.add_tare_sample(raw_n, quat_wxyz)

    def finish_tare(self) -> None:
        if self._tare is not None:
            self._tare.finish_tare()
            self._offset_n = self._tare.offset_n

    @property
    def offset_n(self) -> np.ndarray:
        """The offset subtracted from every reading (zero for a network that learnt its rig's)."""
        return self._offset_n

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                tip_pos_m: np.ndarray | None = None) -> np.ndarray:
        if not self.tared:
            raise RuntimeError("tare the sensor before extracting forces")
        if self._tare is not None:
            raw_n = raw_n - self._offset_n
        if self.features is not None:
            if tip_pos_m is None:
                raise ValueError("the temporal TFE needs the tip position of every sample")
            self.features.push(raw_n, quat_wxyz, tip_vel_m_s, tip_pos_m)
            return self.features.to_world(self.model.predict_input())
        q = np.asarray(quat_wxyz, dtype=float)
        if self._last_quat is not None and float(np.dot(q, self._last_quat)) < 0.0:
            q = -q
        self._last_quat = q
        self._x[:3] = raw_n
        self._x[3:7] = q
        if len(self._x) == 10:  # a network trained with the tip velocity
            self._x[7:] = tip_vel_m_s
        return np.asarray(self.model.predict(self._x), dtype=float).copy()


class PhysicsExtractor(_NothingToTare):
    """The physics baseline (offset, weight, Coulomb + viscous trocar friction) fitted by
    ``nima train-tfe``: what a careful lab would write down instead of a network."""

    def __init__(self, baseline) -> None:
        self.baseline = baseline

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                tip_pos_m: np.ndarray | None = None) -> np.ndarray:
        x = np.concatenate([np.asarray(raw_n, dtype=float), np.asarray(quat_wxyz, dtype=float)])[None, :]
        return self.baseline.predict(x, np.asarray(tip_vel_m_s, dtype=float)[None, :])[0]


def load_extractor(path: str | Path):
    """The extractor in a file written by ``nima train-tfe``: a network (``save_model``) or a
    physics baseline (``PhysicsBaseline.save``); ValueError saying what is wrong."""
    from follower.tfe.baseline import BASELINE_FORMAT, PhysicsBaseline

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            kind = archive["format"].item() if "format" in archive.files else None
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except Exception:  # noqa: BLE001 - the network loader gives the precise reason
        kind = None
    if kind == BASELINE_FORMAT:
        return PhysicsExtractor(PhysicsBaseline.load(path))
    return TFEExtractor.load(path)
