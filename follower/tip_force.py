"""From a raw sensor reading to the tool-tip force: offset, gravity and trocar friction removed.

The sensor sits outside the patient, between arm and tool, so it reads the tip force plus the
trocar's friction, the tool's weight and its own offset (thesis eq. 21). ``NominalCompensation``
removes them with the tool's nominal mass and the trocar's nominal friction model, and an
offset found by taring at rest; it is what the follower uses until a fitted gravity model and
the tip-force extractor network replace it (they are chosen by configuration).
"""

from __future__ import annotations

import numpy as np

from follower.world import GRAVITY_M_S2, TrocarFriction
from shared.geometry import matrix_from_quat


class NominalTare:
    """The sensor's offset from readings at rest, out of contact: the mean of reading − the
    tool's nominal weight (sensor frame). The nominal compensation and a rig-independent TFE
    (``follower.tfe.extractor``) tare alike, and ``follower.tfe.dataset`` tares its training
    rigs the same way."""

    def __init__(self, tool_mass_kg: float) -> None:
        self.tool_mass_kg = tool_mass_kg
        self.offset_n: np.ndarray | None = None
        self._tare_sum = np.zeros(3)
        self._tare_count = 0

    @property
    def tared(self) -> bool:
        return self.offset_n is not None

    @property
    def samples(self) -> int:
        """Tare samples taken so far."""
        return self._tare_count

    def add_tare_sample(self, raw_n: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """A reading taken with the tool at rest and out of contact: offset = reading − weight."""
        rot = matrix_from_quat(quat_wxyz)
        self._tare_sum += raw_n - rot.T @ (self.tool_mass_kg * GRAVITY_M_S2)
        self._tare_count += 1

    def finish_tare(self) -> None:
        if self._tare_count == 0:
            raise RuntimeError("cannot tare without samples")
        self.offset_n = self._tare_sum / self._tare_count


class NominalCompensation(NominalTare):
    def __init__(self, tool_mass_kg: float, trocar: TrocarFriction) -> None:
        super().__init__(tool_mass_kg)
        self.trocar = trocar

    def extract(self, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                tip_pos_m: np.ndarray | None = None) -> np.ndarray:
        """Tip force [N] in the world frame (eq. 21 solved for f_tip); the position is not used."""
        if self.offset_n is None:
            raise RuntimeError("tare the sensor before extracting forces")
        rot = matrix_from_quat(quat_wxyz)
        load = rot @ (np.asarray(raw_n, dtype=float) - self.offset_n)
        return load - self.tool_mass_kg * GRAVITY_M_S2 - self.trocar.force(rot[:, 2], tip_vel_m_s)
