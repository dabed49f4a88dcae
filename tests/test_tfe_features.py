"""The temporal TFE's features: the same online and offline, window means, plays, the format."""

from __future__ import annotations

import math

import numpy as np
import pytest

from follower.tfe.features import SAMPLE_WIDTH, HistorySpec, TemporalFeatures, features_of_stream
from follower.tfe.inference import NumpyTFE, TFEParams, load_params, save_model
from shared.geometry import matrix_from_quat

SPEC = HistorySpec()


def _stream(n: int = 600, seed: int = 0):
    rng = np.random.default_rng(seed)
    raw = rng.normal(0, 2, (n, 3))
    quat = rng.normal(size=(n, 4)) * 0.05 + np.array([1.0, 0.0, 0.0, 0.0])
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    vel = np.cumsum(rng.normal(0, 0.002, (n, 3)), axis=0)
    pos = np.cumsum(vel, axis=0) / SPEC.rate_hz
    return raw, quat, vel, pos


def test_offline_features_are_the_online_ones() -> None:
    raw, quat, vel, pos = _stream()
    rows = np.arange(7, 600, 16)
    offline, rotations = features_of_stream(SPEC, raw, quat, vel, pos, rows=rows)
    online = TemporalFeatures(SPEC)
    got = {}
    for k in range(600):
        f = online.push(raw[k], quat[k], vel[k], pos[k])
        if k in rows:
            got[k] = (f.copy(), online.rotation.copy())
    for i, k in enumerate(rows):
        np.testing.assert_array_equal(offline[i], got[k][0])
        np.testing.assert_array_equal(rotations[i], got[k][1])
        np.testing.assert_allclose(rotations[i], matrix_from_quat(quat[k]), atol=1e-12)


def test_the_sample_and_the_window_means_are_what_they_say() -> None:
    raw, quat, vel, pos = _stream()
    feats = TemporalFeatures(SPEC)
    for k in range(400):
        f = feats.push(raw[k], quat[k], vel[k], pos[k])
    k = 399
    rot = matrix_from_quat(quat[k])
    np.testing.assert_allclose(f[0:3], raw[k])
    np.testing.assert_allclose(f[3:6], rot.T @ vel[k], atol=1e-15)
    np.testing.assert_allclose(f[6:9], rot.T @ np.array([0.0, 0.0, -1.0]), atol=1e-15)
    np.testing.assert_allclose(f[9:12], pos[k])
    bounds = (0,) + SPEC.lag_samples
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        window = slice(k - b + 1, k - a + 1)  # samples k−b+1 … k−a
        block = f[SAMPLE_WIDTH + 6 * i:SAMPLE_WIDTH + 6 * i + 6]
        np.testing.assert_allclose(block[:3], raw[window].mean(axis=0) - raw[k], atol=1e-9)
        velocities_then = np.array([matrix_from_quat(quat[j]).T @ vel[j] for j in range(k - b + 1, k - a + 1)])
        np.testing.assert_allclose(block[3:], velocities_then.mean(axis=0), atol=1e-12)


def test_before_the_first_sample_the_history_is_that_sample_held_still() -> None:
    raw, quat, vel, pos = _stream()
    feats = TemporalFeatures(SPEC)
    f = feats.push(raw[0], quat[0], vel[0], pos[0]).copy()
    windows = f[SAMPLE_WIDTH:SAMPLE_WIDTH + 6 * len(SPEC.lags_s)].reshape(-1, 6)
    np.testing.assert_allclose(windows[:, :3], 0.0, atol=1e-12)
    np.testing.assert_allclose(windows[:, 3:], np.tile(f[3:6], (len(SPEC.lags_s), 1)), atol=1e-12)
    assert np.all(f[SAMPLE_WIDTH + 6 * len(SPEC.lags_s):] == 0.0)  # no displacement yet
    feats.reset()
    np.testing.assert_array_equal(feats.push(raw[0], quat[0], vel[0], pos[0]), f)


def test_plays_remember_the_last_reversal_through_a_rest() -> None:
    feats = TemporalFeatures(SPEC)
    q = np.array([1.0, 0.0, 0.0, 0.0])  # sensor frame = world frame
    n = len(SPEC.play_widths_m)
    plays = slice(SAMPLE_WIDTH + 6 * len(SPEC.lags_s), SAMPLE_WIDTH + 6 * len(SPEC.lags_s) + 3 * n)
    z = 0.0
    feats.push(np.zeros(3), q, np.zeros(3), np.zeros(3))
    for _ in range(200):  # 100 µm out along the shaft (+z), then a rest
        z += 0.5e-6
        f = feats.push(np.zeros(3), q, np.array([0.0, 0.0, 0.001]), np.array([0.0, 0.0, z]))
    moved = f[plays].reshape(3, n).copy()
    for _ in range(4000):
        f = feats.push(np.zeros(3), q, np.zeros(3), np.array([0.0, 0.0, z]))
    np.testing.assert_array_equal(f[plays].reshape(3, n), moved)  # two seconds still: nothing forgotten
    widths = np.array(SPEC.play_widths_m)
    np.testing.assert_allclose(moved[2], np.minimum(100e-6, widths) / widths, rtol=1e-6)
    assert np.all(moved[:2] == 0.0)
    for _ in range(10):  # 5 µm back: the narrowest play turns, the wide ones barely move
        z -= 0.5e-6
        f = feats.push(np.zeros(3), q, np.array([0.0, 0.0, -0.001]), np.array([0.0, 0.0, z]))
    back = f[plays].reshape(3, n)[2]
    np.testing.assert_allclose(back, (np.minimum(100e-6, widths) - 5e-6) / widths, rtol=1e-6, atol=1e-9)
    assert np.all(np.abs(f[plays]) <= 1.0 + 1e-12)


def _diagonal_then_rest(spec: HistorySpec, angle_rad: float, travel_m: float = 2e-4, speed_m_s: float = 0.002):
    """The features after the tip moved ``travel_m`` across the shaft at ``angle_rad`` from
    sensor x (before the rest), and after it then rested a second."""
    feats = TemporalFeatures(spec)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    direction = np.array([np.cos(angle_rad), np.sin(angle_rad), 0.0])
    steps = int(round(travel_m / speed_m_s * spec.rate_hz))
    for k in range(steps + 1):
        pos = direction * travel_m * k / steps
        moving = feats.push(np.zeros(3), q, speed_m_s * direction, pos).copy()
    for _ in range(int(spec.rate_hz)):
        rested = feats.push(np.zeros(3), q, np.zeros(3), pos)
    return moving, rested


def test_a_vector_play_remembers_which_way_the_shaft_was_pushed_across() -> None:
    plays = slice(SAMPLE_WIDTH + 6 * len(SPEC.lags_s), SAMPLE_WIDTH + 6 * len(SPEC.lags_s) + 3 * len(SPEC.play_widths_m))
    n = len(SPEC.play_widths_m)
    widths = np.array(SPEC.play_widths_m)
    for angle in (0.3, 1.0, 2.5):
        _, rested = _diagonal_then_rest(SPEC, angle)
        xyz = rested[plays].reshape(3, n)
        saturated = widths < 2e-4
        # the narrow plays point the way the tip went, at full length; the wide ones hold the travel
        np.testing.assert_allclose(np.arctan2(xyz[1], xyz[0])[saturated], angle, atol=1e-9)
        np.testing.assert_allclose(np.hypot(xyz[0], xyz[1])[saturated], 1.0, atol=1e-9)
        np.testing.assert_allclose(np.hypot(xyz[0], xyz[1])[~saturated], 2e-4 / widths[~saturated], rtol=1e-6)
        assert np.all(xyz[2] == 0.0)
    # Scalar plays along x and y (files written before vector plays) both saturate: 45°, whatever it was.
    old = HistorySpec(vector_plays=False)
    _, rested = _diagonal_then_rest(old, 0.3)
    xyz = rested[SAMPLE_WIDTH + 6 * len(old.lags_s):].reshape(3, n)
    np.testing.assert_allclose(np.arctan2(xyz[1], xyz[0])[widths < 5e-5], np.pi / 4, atol=1e-9)


def test_history_spec_validates_and_round_trips() -> None:
    assert HistorySpec.from_dict(SPEC.to_dict()) == SPEC
    assert SPEC.width == SAMPLE_WIDTH + 6 * 5 + 3 * 7 == 63
    # a file written before vector plays: scalar plays
    before = HistorySpec.from_dict({"rate_hz": 2000.0, "lags_s": [0.0025, 0.005], "play_widths_m": [1e-5]})
    assert before == HistorySpec(2000.0, (0.0025, 0.005), (1e-5,), vector_plays=False)
    assert before.width == SAMPLE_WIDTH + 6 * 2 + 3
    for bad in (dict(rate_hz=0.0), dict(lags_s=(0.01, 0.01)), dict(lags_s=(-0.01,)), dict(play_widths_m=(0.0,)),
                dict(vector_plays=1)):
        with pytest.raises(ValueError, match="history"):
            HistorySpec(**bad)
    with pytest.raises(ValueError, match="expected rate_hz"):
        HistorySpec.from_dict({"rate_hz": 2000.0})


def _temporal_params(rng, skip: bool = True) -> TFEParams:
    sizes = [SPEC.width, 16, 3]
    return TFEParams(weights=[rng.normal(size=(sizes[i + 1], sizes[i])) * 0.1 for i in range(2)],
                     biases=[rng.normal(size=sizes[i + 1]) for i in range(2)],
                     x_mean=rng.normal(size=SPEC.width), x_std=np.abs(rng.normal(size=SPEC.width)) + 0.5,
                     y_mean=rng.normal(size=3), y_std=np.ones(3) * 2.0, config={}, history=SPEC.to_dict(),
                     skip=rng.normal(size=(3, SPEC.width)) if skip else None)


def test_a_temporal_model_file_round_trips_and_its_skip_is_applied(tmp_path) -> None:
    rng = np.random.default_rng(5)
    params = _temporal_params(rng)
    save_model(tmp_path / "t.npz", params)
    back = load_params(tmp_path / "t.npz")
    assert back.history == SPEC.to_dict()
    np.testing.assert_array_equal(back.skip, params.skip)
    x = rng.normal(size=(20, SPEC.width))
    xn = (x - params.x_mean) / params.x_std
    hidden = np.maximum(xn @ params.weights[0].T + params.biases[0], 0.0)
    expected = (hidden @ params.weights[1].T + params.biases[1] + xn @ params.skip.T) * params.y_std + params.y_mean
    model = NumpyTFE(back)
    np.testing.assert_allclose(model.predict(x), expected, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.array([model.predict(xi) for xi in x]), expected, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="its history makes feature vectors of"):
        TFEParams(weights=params.weights, biases=params.biases, x_mean=np.zeros(7), x_std=np.ones(7),
                  y_mean=np.zeros(3), y_std=np.ones(3), history=SPEC.to_dict())


def test_the_temporal_extractor_is_the_offline_model_in_the_world_frame(tmp_path) -> None:
    from follower.tfe.extractor import TFEExtractor, load_extractor

    rng = np.random.default_rng(6)
    save_model(tmp_path / "t.npz", _temporal_params(rng))
    extractor = load_extractor(tmp_path / "t.npz")
    assert isinstance(extractor, TFEExtractor) and extractor.temporal and extractor.tared
    raw, quat, vel, pos = _stream(300)
    online = np.array([extractor.extract(raw[k], quat[k], vel[k], pos[k]) for k in range(300)])
    feats, rotations = features_of_stream(SPEC, raw, quat, vel, pos)
    offline = np.einsum("nij,nj->ni", rotations, extractor.model.predict(feats))
    np.testing.assert_allclose(online, offline, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="needs the tip position"):
        extractor.extract(raw[0], quat[0], vel[0])


# ---------------------------------------------------------------------------------- the compiled push

class PlainFloatFeatures(TemporalFeatures):
    """``TemporalFeatures.push`` as it was in plain floats before it was compiled: the reference
    the compiled push must equal bit for bit."""

    def reset(self) -> None:
        self._ring = np.zeros((self._depth, 6))
        self._ring_flat = self._ring.reshape(-1)
        self._head = -1
        self._last_pos = (0.0, 0.0, 0.0)
        self._plays = [[0.0, 0.0, 0.0] for _ in self._widths]
        self._r = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

    @property
    def rotation_rows(self) -> list[float]:
        return list(self._r)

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
        np.take(self._ring_flat, self._tap_index[head], out=self._taps[: self._tap_index.shape[1]])
        taps[-3:] = (f0, f1, f2)
        np.dot(self._history_matrix, taps, out=self._history_out)
        # The tip's displacement since the last sample, in the sensor frame (Rᵀ Δp).
        q0, q1, q2 = self._last_pos
        d0, d1, d2 = p0 - q0, p1 - q1, p2 - q2
        self._last_pos = (p0, p1, p2)
        s0, s1, s2 = r00 * d0 + r10 * d1 + r20 * d2, r01 * d0 + r11 * d1 + r21 * d2, r02 * d0 + r12 * d1 + r22 * d2
        xs, ys, zs = [], [], []
        vector = self.spec.vector_plays
        for play, width in zip(self._plays, self._widths.tolist()):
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


@pytest.mark.parametrize("vector_plays", [True, False])
def test_the_compiled_push_is_the_plain_float_one_bit_for_bit(vector_plays: bool) -> None:
    spec = HistorySpec(vector_plays=vector_plays)
    raw, quat, vel, pos = _stream(2000, seed=3)
    pos = pos * 40.0  # displacements across every play width, so that each saturates and turns back
    compiled, plain = TemporalFeatures(spec), PlainFloatFeatures(spec)
    for k in range(len(raw)):
        args = (raw[k], quat[k], vel[k], pos[k]) if k % 3 else (tuple(raw[k]), list(quat[k]), tuple(vel[k]), list(pos[k]))
        got, want = compiled.push(*args), plain.push(*args)
        assert got.tobytes() == want.tobytes(), k
        assert compiled.rotation_rows == plain.rotation_rows
    compiled.reset()
    plain.reset()
    assert compiled.push(raw[5], quat[5], vel[5], pos[5]).tobytes() == plain.push(raw[5], quat[5], vel[5], pos[5]).tobytes()
