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

SHIPPED_SIM_MODEL = Path(__file__).resolve().parent / "models" / "sim_temporal.npz"
"""The temporal TFE the package ships for the simulated rig: four networks trained across 16 rig
draws, each tared at rest (``nima train-tfe --rigs``; its provenance names the command that
remakes it). The simulated rig's default extractor; a real rig needs its own."""


class _NothingToTare:
    tared = True

    def add_tare_sample(self, raw_n: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Nothing to tare: the extractor has learnt the rig's offset."""

    def finish_tare(self) -> None:
        """Nothing to tare: the extractor has learnt the rig's offset."""


class TFEExtractor(_NothingToTare):
    def __init__(self, model: NumpyTFE, weight_tracking=None) -> None:
        """``weight_tracking``: for a rig-independent network, how the tool's weight is learnt
        while free (``follower.zeroing.WeightTrackingConfig``; None: its defaults)."""
        self.model = model
        tare = model.params.tare
        self._tare = self.weight = None
        if tare is not None:
            from follower.tip_force import NominalTare
            from follower.zeroing import WeightTracking, WeightTrackingConfig

            self._tare = NominalTare(float(tare["tool_mass_kg"]))
            config = weight_tracking or WeightTrackingConfig()
            rate_hz = (model.params.history or {}).get("rate_hz", 2000.0)
            self.weight = WeightTracking(float(tare["tool_mass_kg"]), config, 1.0 / rate_hz) if config.enabled else None
            self._tare_gravity = np.zeros(3)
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
            self._tare_gravity += _gravity_direction(quat_wxyz)  # a tuple, added elementwise

    def finish_tare(self) -> None:
        if self._tare is not None:
            self._tare.finish_tare()
            self._offset_n = self._tare.offset_n
            if self.weight is not None:
                g = self._tare_gravity / max(self._tare.samples, 1)
                self.weight.set_tare_pose(tuple((g / np.linalg.norm(g)).tolist()))

    @property
    def offset_n(self) -> np.ndarray:
        """The offset subtracted from every reading (zero for a network that learnt its rig's)."""
        return self._offset_n

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                tip_pos_m: np.ndarray | None = None) -> np.ndarray:
        if not self.tared:
            raise RuntimeError("tare the sensor before extracting forces")
        weight = self.weight
        if self._tare is not None:
            raw_n = raw_n - self._offset_n
            if weight is not None:
                gravity = _gravity_direction(quat_wxyz)
                applied = weight.correction_n(gravity)
                raw_n = raw_n - applied
        if self.features is not None:
            if tip_pos_m is None:
                raise ValueError("the temporal TFE needs the tip position of every sample")
            features = self.features
            features.push(raw_n, quat_wxyz, tip_vel_m_s, tip_pos_m)
            force = features.to_world(self.model.predict_input())
            if weight is not None:
                weight.observe(force.tolist(), features.rotation_rows, gravity, applied)
            return force
        q = np.asarray(quat_wxyz, dtype=float)
        if self._last_quat is not None and float(np.dot(q, self._last_quat)) < 0.0:
            q = -q
        self._last_quat = q
        self._x[:3] = raw_n
        self._x[3:7] = q
        if len(self._x) == 10:  # a network trained with the tip velocity
            self._x[7:] = tip_vel_m_s
        return np.asarray(self.model.predict(self._x), dtype=float).copy()


def _gravity_direction(quat_wxyz) -> tuple[float, float, float]:
    """Rᵀ (0, 0, −1): gravity's direction in the sensor frame (the quaternion's sign does not
    matter); plain floats, once per sample (``follower.tfe.dataset.gravity_directions`` is the
    same for a whole recording)."""
    w, x, y, z = (float(c) for c in quat_wxyz)
    n = w * w + x * x + y * y + z * z
    return (-(2.0 * (x * z - w * y) / n), -(2.0 * (y * z + w * x) / n), -(1.0 - 2.0 * (x * x + y * y) / n))


class PhysicsExtractor(_NothingToTare):
    """The physics baseline (offset, weight, Coulomb + viscous trocar friction) fitted by
    ``nima train-tfe``: what a careful lab would write down instead of a network."""

    def __init__(self, baseline) -> None:
        self.baseline = baseline

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                tip_pos_m: np.ndarray | None = None) -> np.ndarray:
        x = np.concatenate([np.asarray(raw_n, dtype=float), np.asarray(quat_wxyz, dtype=float)])[None, :]
        return self.baseline.predict(x, np.asarray(tip_vel_m_s, dtype=float)[None, :])[0]


def trained_on_simulated_rig(extractor) -> bool:
    """The extractor's file says it was made on the simulated rig (its provenance)."""
    model = getattr(extractor, "model", None)
    provenance = getattr(getattr(model, "params", None), "provenance", None) or {}
    return provenance.get("rig") == "simulated"


def load_extractor(path: str | Path | None = None):
    """The extractor in a file written by ``nima train-tfe``: a network (``save_model``) or a
    physics baseline (``PhysicsBaseline.save``); ValueError saying what is wrong. None: the
    shipped simulated-rig TFE (``SHIPPED_SIM_MODEL``)."""
    from follower.tfe.baseline import BASELINE_FORMAT, PhysicsBaseline

    if path is None:
        if not SHIPPED_SIM_MODEL.is_file():
            raise ValueError(f"the shipped TFE {SHIPPED_SIM_MODEL} is missing: reinstall the package, or remake it with "
                             "the command in docs (nima train-tfe --rigs 1000-1015 --out "
                             "follower/tfe/models/sim_temporal.npz)")
        path = SHIPPED_SIM_MODEL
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
