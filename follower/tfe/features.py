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

    Per sample the small vectors (rotation, velocity, displacement, plays) are plain floats, and
    the history is one gather and one product: numpy's cost is per call, and a sample has a few
    dozen numbers."""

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
        self._taps_sums = self._taps[: 6 * (k + 1)]
        self._plays_at = SAMPLE_WIDTH + 6 * k
        if out is not None and (out.shape != (spec.width,) or out.dtype != np.float64 or not out.flags.c_contiguous):
            raise ValueError(f"features: the output buffer must be {spec.width} contiguous float64, got {out.shape} {out.dtype}")
        self._out = np.zeros(spec.width) if out is None else out
        self._history_out = self._out[SAMPLE_WIDTH:self._plays_at]
        self._widths = list(spec.play_widths_m)
        self._r = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        """World ← sensor at the newest sample, row by row."""
        self.reset()

    def reset(self) -> None:
        """Forget the history: the next sample is the first."""
        self._ring = np.zeros((self._depth, 6))
        """Running sums of force (3) and velocity (3), sensor frame, up to and with each sample:
        a window's mean is the difference of two rows over its length."""
        self._ring_flat = self._ring.reshape(-1)
        self._head = -1
        self._last_pos = (0.0, 0.0, 0.0)
        self._plays = [[0.0, 0.0, 0.0] for _ in self._widths]
        """Per width, the play's state along sensor x, y, z [m]."""

    @property
    def rotation_rows(self) -> tuple[float, ...]:
        """World ← sensor at the newest sample, row by row (9 floats)."""
        return self._r

    @property
    def rotation(self) -> np.ndarray:
        """World ← sensor at the newest sample (a new array)."""
        return np.array(self._r).reshape(3, 3)

    def push(self, raw_n, quat_wxyz, tip_vel_m_s, tip_pos_m) -> np.ndarray:
        """This sample's feature vector (a buffer the next call overwrites)."""
        w, x, y, z = quat_wxyz.tolist() if isinstance(quat_wxyz, np.ndarray) else (float(c) for c in quat_wxyz)
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        # the rotation matrix of the quaternion (whose sign does not matter here)
        r00, r01, r02 = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)
        r10, r11, r12 = 2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)
        r20, r21, r22 = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
        self._r = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
        f0, f1, f2 = raw_n.tolist() if isinstance(raw_n, np.ndarray) else (float(c) for c in raw_n)
        v0, v1, v2 = tip_vel_m_s.tolist() if isinstance(tip_vel_m_s, np.ndarray) else (float(c) for c in tip_vel_m_s)
        p0, p1, p2 = tip_pos_m.tolist() if isinstance(tip_pos_m, np.ndarray) else (float(c) for c in tip_pos_m)
        u0, u1, u2 = r00 * v0 + r10 * v1 + r20 * v2, r01 * v0 + r11 * v1 + r21 * v2, r02 * v0 + r12 * v1 + r22 * v2  # Rᵀ v
        sample = (f0, f1, f2, u0, u1, u2)
        out, ring = self._out, self._ring
        # the sample; Rᵀ (0, 0, −1) is gravity's direction in the sensor frame
        out[:SAMPLE_WIDTH] = (f0, f1, f2, u0, u1, u2, -r20, -r21, -r22, p0, p1, p2)
        head = self._head
        if head < 0:  # the first sample: a history of it held still
            back = (1.0 - np.arange(self._depth))[:, None]  # the sums j samples before: (1 − j) × it
            ring[:] = (back * np.array(sample))[(-np.arange(self._depth)) % self._depth]  # j back lives in row −j
            head = self._head = 0
            self._last_pos = (p0, p1, p2)
        else:
            new = self._head = (head + 1) % self._depth
            s = ring[head].tolist()
            ring[new] = [a + b for a, b in zip(s, sample)]
            head = new
        taps = self._taps
        np.take(self._ring_flat, self._tap_index[head], out=self._taps_sums)
        taps[-3:] = (f0, f1, f2)
        np.dot(self._history_matrix, taps, out=self._history_out)
        # The tip's displacement since the last sample, in the sensor frame (Rᵀ Δp).
        q0, q1, q2 = self._last_pos
        d0, d1, d2 = p0 - q0, p1 - q1, p2 - q2
        self._last_pos = (p0, p1, p2)
        s0, s1, s2 = r00 * d0 + r10 * d1 + r20 * d2, r01 * d0 + r11 * d1 + r21 * d2, r02 * d0 + r12 * d1 + r22 * d2
        xs, ys, zs = [], [], []
        vector = self.spec.vector_plays
        for play, width in zip(self._plays, self._widths):
            a0, a1, a2 = play[0] + s0, play[1] + s1, play[2] + s2
            if vector:  # one play in the plane across the shaft: its length saturates at the width
                length = math.sqrt(a0 * a0 + a1 * a1)
                if length > width:
                    a0, a1 = a0 * (width / length), a1 * (width / length)
            else:
                a0 = width if a0 > width else (-width if a0 < -width else a0)
                a1 = width if a1 > width else (-width if a1 < -width else a1)
            a2 = width if a2 > width else (-width if a2 < -width else a2)
            play[0], play[1], play[2] = a0, a1, a2
            xs.append(a0 / width)
            ys.append(a1 / width)
            zs.append(a2 / width)
        out[self._plays_at:] = xs + ys + zs  # the plays' layout: (3, widths), scaled to −1 … 1
        return out

    def to_world(self, force_sensor_n: np.ndarray) -> np.ndarray:
        """A force the network gave in the newest sample's sensor frame, in the world frame."""
        g0, g1, g2 = force_sensor_n.tolist()
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._r
        return np.array((r00 * g0 + r01 * g1 + r02 * g2, r10 * g0 + r11 * g1 + r12 * g2, r20 * g0 + r21 * g1 + r22 * g2))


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
