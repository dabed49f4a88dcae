"""What every device class shares, on either side: a context-manager base and frozen readings.

A device is ``connect``/``close`` plus its own reads and commands (lerobot's and CHAI3D's shape).
``with Device(cfg) as dev:`` connects, and closes however the block ends — the ``finally:`` every
loop needs, whatever closing means for the device (zero force, torque off, the arm stopped, the
port released). Readings are frozen snapshots: their arrays are copies, checked and read-only.
"""

from __future__ import annotations

from types import TracebackType
from typing import Self

import numpy as np

from shared.small import all_finite


class DeviceBase:
    def connect(self) -> None:  # pragma: no cover - every device overrides it
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - every device overrides it
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def frozen_array(value: object, shape: tuple[int, ...], name: str, dtype: type = float) -> np.ndarray:
    """A read-only copy of ``value`` (so the caller's buffer may change freely) with ``shape``;
    ValueError otherwise, or if a float array holds a non-finite number."""
    array = np.array(value, dtype=dtype)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if dtype is float and not all_finite(array):
        raise ValueError(f"{name} must be finite, got {array}")
    array.flags.writeable = False
    return array
