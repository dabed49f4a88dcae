"""The temporal TFE's inputs: the current sample, a tapped history and hysteresis states.

A seal grips the shaft with a force that depends on how the shaft has moved, not only on how it
moves now (``follower.trocar``): it deflects before it slides, and it goes on holding the shaft
after the shaft has stopped. An extractor that sees one sample cannot tell a stopped shaft held
by the seal from a tip pressing on tissue. The temporal TFE sees, at every sensor sample, in the
sensor's frame (z along the shaft, where the seal's friction acts):

* the sample: the sensor force (3, N), the tip velocity (3, m/s), the direction of gravity (3,
  unit; the weight's direction, which is all the orientation tells about the load) and the tip
  position (3, m, world frame: with the trocar fixed it carries the insertion depth);
* a history over the last 40 ms cut into windows at ``lags_s`` (0–2.5, 2.5–5, 5–10, 10–20,
  20–40 ms): in each window the mean sensor force, less the current one, and the mean tip
  velocity — the receptive field of a small temporal convolution with average pooling, whose
  first layer is the network's first layer. The means average the sensor's noise away where the
  force does not change, which the current sample alone cannot;
* play (backlash) operators on the tip's displacement, one per width in ``play_widths_m``,
  each scaled to −1 … 1. A play operator's output is the displacement since the last reversal,
  saturated at its width: rate-independent memory that lasts through any rest. Sums of plays are
  the Prandtl–Ishlinskii model of hysteresis (Brokate and Sprekels, *Hysteresis and Phase
  Transitions*, 1996); here the network weighs them. Along the shaft (sensor z) the play is a
  scalar. Across it (sensor x, y) it is, with ``vector_plays``, one isotropic vector play per
  width: the displacement vector since the motion last turned back, its length saturated at the
  width (a vector play operator, as in Bergqvist, "Magnetic vector hysteresis model with dry
  friction-like pinning", Physica B 233 (1997) 342–347). The seal is a ring around the shaft,
  so a shaft that moved diagonally and stopped is held diagonally; two scalar plays along x and
  y both saturate and say 45° whatever the direction was. Without ``vector_plays`` (files
  written before it) x and y have a scalar play each.

The network gives the tip force in the sensor frame too; ``TemporalFeatures.to_world`` turns it
into the world frame with the sample's rotation. In that frame the load is nearly linear in the
inputs (f_tip = F − offset − m g − friction), which a network learns from few samples.

``TemporalFeatures.push`` makes one sample's vector from the previous ones' state; it is the same
code offline (``features_of_stream``, for training) and in the follower (``TFEExtractor``), so the
network sees at run time exactly what it was trained on. Before the first sample the history is
the first sample held still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from follower.tfe.kernels import push_sample

SAMPLE_WIDTH = 12
"""Force (3), velocity (3), gravity's direction (3), position (3)."""
FEATURE_LAYOUT = "sample12+window-means+plays/1"
"""The name of this module's feature layout: the order and meaning of a feature vector's entries
given a ``HistorySpec``. A model file records the layout it was trained on
(``inference.load_params`` refuses one made for another); change the name with the layout."""


@dataclass(frozen=True)
class HistorySpec:
    """What the temporal TFE remembers, and at which sensor rate it is called."""

    rate_hz: float = 2000.0
    """The sensor's rate: ``push`` is called once per sample at this rate."""
    lags_s: tuple[float, ...] = (0.0025, 0.005, 0.01, 0.02, 0.04)
    play_widths_m: tuple[float, ...] = (2.5e-6, 5e-6, 1e-5, 2e-5, 4e-5, 1.6e-4, 6.4e-4)
    """Octaves from below a seal's presliding deflection (friction over bristle stiffness: across
    the shaft 0.15–0.3 N / 2·10⁴ N/m = 7.5–15 µm, along it 25–45 µm; ``follower.trocar``), then
    two wider ones on the scale of the motions. The simulated arm's tip position is exact; on an arm, the smallest width
    should lie above the noise of its tip position (``nima train-tfe --play-widths-um``)."""
    vector_plays: bool = True
    """Across the shaft, one isotropic vector play per width instead of a scalar play per axis."""

    def __post_init__(self) -> None:
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"history: rate_hz must be > 0, got {self.rate_hz!r}")
        lags = tuple(float(v) for v in self.lags_s)
        widths = tuple(float(v) for v in self.play_widths_m)
        if not all(math.isfinite(v) and v > 0 for v in lags) or len(set(self.lag_samples_of(lags))) != len(lags):
            raise ValueError(f"history: lags_s must be distinct positive lags of at least one sample, got {self.lags_s!r}")
        if not all(math.isfinite(v) and v > 0 for v in widths):
            raise ValueError(f"history: play_widths_m must be positive, got {self.play_widths_m!r}")
        if not isinstance(self.vector_plays, bool):
            raise ValueError(f"history: vector_plays must be true or false, got {self.vector_plays!r}")
        object.__setattr__(self, "lags_s", lags)
        object.__setattr__(self, "play_widths_m", widths)

    def lag_samples_of(self, lags: tuple[float, ...]) -> tuple[int, ...]:
        return tuple(max(1, int(round(v * self.rate_hz))) for v in lags)

    @property
    def lag_samples(self) -> tuple[int, ...]:
        return self.lag_samples_of(self.lags_s)

    @property
    def width(self) -> int:
        """Length of one feature vector."""
        return SAMPLE_WIDTH + 6 * len(self.lags_s) + 3 * len(self.play_widths_m)

    def to_dict(self) -> dict:
        return {"rate_hz": float(self.rate_hz), "lags_s": list(self.lags_s), "play_widths_m": list(self.play_widths_m),
                "vector_plays": self.vector_plays}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "HistorySpec":
        """The spec a file recorded; one without ``vector_plays`` was written before it: scalar plays."""
        keys = {"rate_hz", "lags_s", "play_widths_m"}
        if not isinstance(data, Mapping) or not keys <= set(data) <= keys | {"vector_plays"}:
            raise ValueError(f"history: expected rate_hz, lags_s, play_widths_m and vector_plays, got {data!r}")
        try:
            return cls(float(data["rate_hz"]), tuple(data["lags_s"]), tuple(data["play_widths_m"]),
                       data.get("vector_plays", False))
        except TypeError:
            raise ValueError(f"history: not numbers: {data!r}") from None


class TemporalFeatures:
    """One feature vector per sensor sample (see the module docstring); not thread-safe.

    Per sample the small vectors (rotation, velocity, displacement, plays) and the gather of the
    history's taps are one compiled call (``follower.tfe.kernels``) and the history one product:
    numpy's cost is per call, and a sample has a few dozen numbers."""

    def __init__(self, spec: HistorySpec, out: np.ndarray | None = None) -> None:
        """``out``: the buffer (spec.width,) the vectors are written into (a network's input,
        say); one of its own by default."""
        self.spec = spec
        lags = spec.lag_samples
        k = len(lags)
        self._depth = max(lags) + 1
        taps = np.array((0,) + lags)
        rows = (np.arange(self._depth)[:, None] - taps[None, :]) % self._depth
        self._tap_index = (rows[:, :, None] * 6 + np.arange(6)[None, None, :]).reshape(self._depth, -1)
        """For each ring row of the newest sample, the flat indices of the newest and the lagged
        running sums (k + 1 rows of 6)."""
        # history = M · [sums at the taps (6 (k + 1)), current force (3)]: the window means, less
        # the current force for the force channels.
        counts = np.diff(taps).astype(float)
        m = np.zeros((6 * k, 6 * (k + 1) + 3))
        for w in range(k):
            for c in range(6):
                m[6 * w + c, 6 * w + c] = 1.0 / counts[w]
                m[6 * w + c, 6 * (w + 1) + c] = -1.0 / counts[w]
                if c < 3:
                    m[6 * w + c, 6 * (k + 1) + c] = -1.0
        self._history_matrix = m
        self._taps = np.zeros(m.shape[1])
        self._plays_at = SAMPLE_WIDTH + 6 * k
        if out is not None and (out.shape != (spec.width,) or out.dtype != np.float64 or not out.flags.c_contiguous):
            raise ValueError(f"features: the output buffer must be {spec.width} contiguous float64, got {out.shape} {out.dtype}")
        self._out = np.zeros(spec.width) if out is None else out
        self._history_out = self._out[SAMPLE_WIDTH:self._plays_at]
        self._widths = np.array(spec.play_widths_m, dtype=float)
        self._tap_index = np.ascontiguousarray(self._tap_index, dtype=np.int64)
        self._rot = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
        """World ← sensor at the newest sample, row by row."""
        self.reset()

    def reset(self) -> None:
        """Forget the history: the next sample is the first."""
        self._ring = np.zeros((self._depth, 6))
        """Running sums of force (3) and velocity (3), sensor frame, up to and with each sample:
        a window's mean is the difference of two rows over its length."""
        self._head = np.array([-1], dtype=np.int64)
        self._last_pos = np.zeros(3)
        self._plays = np.zeros((len(self._widths), 3))
        """Per width, the play's state along sensor x, y, z [m]."""

    @property
    def rotation_rows(self) -> list[float]:
        """World ← sensor at the newest sample, row by row (9 floats)."""
        return self._rot.tolist()

    @property
    def rotation(self) -> np.ndarray:
        """World ← sensor at the newest sample (a new array)."""
        return self._rot.reshape(3, 3).copy()

    def push(self, raw_n, quat_wxyz, tip_vel_m_s, tip_pos_m) -> np.ndarray:
        """This sample's feature vector (a buffer the next call overwrites): the sample, the
        history's taps and the plays in a compiled loop (``follower.tfe.kernels.push_sample``,
        the plain-float arithmetic it replaced, bit for bit), the window means by numpy."""
        push_sample(_floats(raw_n), _floats(quat_wxyz), _floats(tip_vel_m_s), _floats(tip_pos_m), self._ring,
                    self._tap_index, self._taps, self._plays, self._widths, self._last_pos, self._head,
                    self.spec.vector_plays, self._rot, self._out, self._plays_at)
        np.dot(self._history_matrix, self._taps, out=self._history_out)
        return self._out

    def to_world(self, force_sensor_n: np.ndarray) -> np.ndarray:
        """A force the network gave in the newest sample's sensor frame, in the world frame."""
        g0, g1, g2 = force_sensor_n.tolist()
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._rot.tolist()
        return np.array((r00 * g0 + r01 * g1 + r02 * g2, r10 * g0 + r11 * g1 + r12 * g2, r20 * g0 + r21 * g1 + r22 * g2))


def _floats(v) -> np.ndarray:
    """``v`` as the contiguous float64 vector the kernel takes (no copy when it is one)."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.flags.c_contiguous:
        return v
    return np.ascontiguousarray(v, dtype=np.float64)


def features_of_stream(spec: HistorySpec, raw_n: np.ndarray, quat_wxyz: np.ndarray, tip_vel_m_s: np.ndarray,
                       tip_pos_m: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The feature vectors of a recording at the sensor's rate, pushed in order, and each
    sample's rotation (world ← sensor); only the ``rows`` asked for (ascending; all by default)
    are kept."""
    n = len(raw_n)
    keep = np.arange(n) if rows is None else np.asarray(rows)
    wanted = np.zeros(n, dtype=bool)
    wanted[keep] = True
    out = np.zeros((len(keep), spec.width))
    rotations = np.zeros((len(keep), 3, 3))
    slot = np.cumsum(wanted) - 1
    feats = TemporalFeatures(spec)
    for k in range(n):
        f = feats.push(raw_n[k], quat_wxyz[k], tip_vel_m_s[k], tip_pos_m[k])
        if wanted[k]:
            out[slot[k]] = f
            rotations[slot[k]] = feats.rotation
    return out, rotations
