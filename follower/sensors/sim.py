"""A simulated 6-axis force sensor (force part): frame rotation, strain-gauge offset, white noise."""

from __future__ import annotations

import numpy as np


class SimForceSensor:
    def __init__(self, noise_n: float, bias_n: np.ndarray, rng: np.random.Generator) -> None:
        self.noise_n = float(noise_n)
        self.bias_n = np.asarray(bias_n, dtype=float)
        self._rng = rng

    def read(self, load_world_n: np.ndarray, sensor_rotation: np.ndarray) -> np.ndarray:
        """The reading [N] in the sensor frame for a load given in the world frame."""
        clean = sensor_rotation.T @ load_world_n + self.bias_n
        return clean + self._rng.normal(0.0, self.noise_n, 3) if self.noise_n > 0 else clean
