"""The exported tip-force extractor and its forward pass in numpy (no torch at run time).

Export format: one ``.npz`` archive (read with ``allow_pickle=False``) holding

    format          "nima-tfe"
    format_version  1
    n_layers        number of affine layers L (hidden layers + 1)
    W0 … W{L-1}     layer weights, shape (out, in), torch's ``nn.Linear`` layout, float64
    b0 … b{L-1}     layer biases, shape (out,)
    x_mean, x_std   input normalisation, shape (7,):   x_n = (x − x_mean) / x_std
    y_mean, y_std   output normalisation, shape (3,):  y = y_n · y_std + y_mean
    skip            (version 2, optional) S, shape (3, inputs): a linear path, y_n += S · x_n
    config_json     the training configuration (``TFEConfig`` as JSON), for the record
    history_json    (version 2) ``null`` for a network of the current sample, or the temporal
                    TFE's ``HistorySpec`` (``follower.tfe.features``): the inputs are then its
                    feature vectors, made from the samples before, and the outputs the tip
                    force in the sensor frame
    tare_json       (version 3, optional) ``null`` for a network that learnt its rig's offset,
                    or ``{"kind": "nominal-weight", "tool_mass_kg": m}``: it reads tared
                    readings, the follower tares its sensor at rest first (``NominalTare``), so
                    it serves any rig of its kind, whatever its offset
    provenance_json (version 3, optional) how the file was made: the command, its
                    configuration, the data's seeds, the code version, the feature layout
                    (``features.FEATURE_LAYOUT``), the rig kind (``"simulated"`` or a real
                    rig's) and ``content_sha256``, the hash of every other entry
                    (``content_sha256``), which ``load_params`` checks

The archive is written with fixed member times: the same model gives the same bytes.

The network is y_n = W{L-1} · relu(… relu(W0 · x_n + b0) …) + b{L-1} (+ S · x_n). ``NumpyTFE`` folds the
normalisations into the first and the last layer and the biases into the matrices once, at
load, so that a single-sample prediction is two numpy calls per layer into preallocated
buffers; a linear path is a block of the last layer's matrix. An ensemble's hidden layers are
block-diagonal (``ensemble_params``); the single-sample path multiplies their blocks alone, one
stacked product per layer, instead of a matrix that is mostly zeros.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from shared.files import save_npz

FORMAT_NAME = "nima-tfe"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
"""Version 1 files have no ``history_json``: memoryless networks; version 2 none of
``tare_json`` and ``provenance_json``."""
TARE_KINDS = ("nominal-weight",)
N_INPUTS = 7
"""The thesis' inputs: sensor force (3) and quaternion (4)."""
INPUT_WIDTHS = (7, 10)
"""7, or 10 with the tool-tip velocity (3) appended: trocar friction depends on it."""
"""F_robot (3, N, sensor frame) and the end-effector quaternion (w, x, y, z)."""
N_OUTPUTS = 3
"""F_tip (3, N)."""


def _array(name: str, value: Any, ndim: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"TFE model: {name} is not numeric") from None
    if arr.ndim != ndim:
        raise ValueError(f"TFE model: {name} has {arr.ndim} dimension(s), expected {ndim}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"TFE model: {name} has non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class TFEParams:
    """The exported network: what ``save_model`` writes and ``NumpyTFE`` runs.

    Validated on construction (ValueError naming the offending array)."""

    weights: tuple[np.ndarray, ...]
    """(out, in) per affine layer; the first takes 7 inputs, the last gives 3 outputs."""
    biases: tuple[np.ndarray, ...]
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    config: Mapping[str, Any] = field(default_factory=dict)
    history: Mapping[str, Any] | None = None
    """The temporal TFE's ``HistorySpec.to_dict()``; None for a network of the current sample."""
    skip: np.ndarray | None = None
    """(3, inputs) a linear path from the normalised inputs to the normalised outputs, added to
    the last layer's (None: none, as in the thesis' network)."""
    tare: Mapping[str, Any] | None = None
    """How the inputs' force readings are tared (``tare_json``); None: raw, the rig's offset learnt."""
    provenance: Mapping[str, Any] | None = None
    """How the file was made (``provenance_json``); None: not recorded."""

    def __post_init__(self) -> None:
        if self.tare is not None:
            tare = dict(self.tare)
            mass = tare.get("tool_mass_kg")
            if tare.get("kind") not in TARE_KINDS or isinstance(mass, bool) or not isinstance(mass, (int, float)) \
                    or not (math.isfinite(mass) and mass > 0):
                raise ValueError(f"TFE model: tare must be {{'kind': 'nominal-weight', 'tool_mass_kg': > 0}}, got {self.tare!r}")
            object.__setattr__(self, "tare", tare)
        if self.provenance is not None:
            object.__setattr__(self, "provenance", dict(self.provenance))
        if len(self.weights) == 0:
            raise ValueError("TFE model: no layers")
        if len(self.weights) != len(self.biases):
            raise ValueError(f"TFE model: {len(self.weights)} weight matrices but {len(self.biases)} bias vectors")
        ws = tuple(_array(f"W{i}", w, 2) for i, w in enumerate(self.weights))
        bs = tuple(_array(f"b{i}", b, 1) for i, b in enumerate(self.biases))
        n_inputs = int(np.asarray(self.x_mean).reshape(-1).shape[0])
        if self.history is None:
            if n_inputs not in INPUT_WIDTHS:
                raise ValueError(f"TFE model: {n_inputs} inputs, expected one of {INPUT_WIDTHS}")
        else:
            from follower.tfe.features import HistorySpec

            spec = HistorySpec.from_dict(self.history)
            if n_inputs != spec.width:
                raise ValueError(f"TFE model: {n_inputs} inputs, but its history makes feature vectors of {spec.width}")
            object.__setattr__(self, "history", spec.to_dict())
        width = n_inputs
        for i, (w, b) in enumerate(zip(ws, bs)):
            if w.shape[1] != width:
                raise ValueError(f"TFE model: W{i} has shape {w.shape}, expected ({w.shape[0]}, {width}) "
                                 f"to take the previous layer's {width} outputs")
            if b.shape != (w.shape[0],):
                raise ValueError(f"TFE model: b{i} has shape {b.shape}, expected ({w.shape[0]},)")
            width = w.shape[0]
        if width != N_OUTPUTS:
            raise ValueError(f"TFE model: the last layer gives {width} outputs, expected {N_OUTPUTS}")
        object.__setattr__(self, "weights", ws)
        object.__setattr__(self, "biases", bs)
        for name, n in (("x_mean", n_inputs), ("x_std", n_inputs), ("y_mean", N_OUTPUTS), ("y_std", N_OUTPUTS)):
            arr = _array(name, getattr(self, name), 1)
            if arr.shape != (n,):
                raise ValueError(f"TFE model: {name} has shape {arr.shape}, expected ({n},)")
            if name.endswith("std") and not np.all(arr > 0):
                raise ValueError(f"TFE model: {name} must be positive")
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "config", dict(self.config))
        if self.skip is not None:
            skip = _array("skip", self.skip, 2)
            if skip.shape != (N_OUTPUTS, n_inputs):
                raise ValueError(f"TFE model: skip has shape {skip.shape}, expected ({N_OUTPUTS}, {n_inputs})")
            object.__setattr__(self, "skip", skip)

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(w.shape[0] for w in self.weights[:-1])


def _content_arrays(params: TFEParams) -> dict[str, np.ndarray]:
    """Every entry of the file but ``provenance_json``."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "n_layers": np.array(len(params.weights), dtype=np.int64),
        "x_mean": params.x_mean, "x_std": params.x_std,
        "y_mean": params.y_mean, "y_std": params.y_std,
        "config_json": np.array(json.dumps(dict(params.config), sort_keys=True)),
        "history_json": np.array(json.dumps(params.history, sort_keys=True)),
    }
    for i, (w, b) in enumerate(zip(params.weights, params.biases)):
        arrays[f"W{i}"] = w
        arrays[f"b{i}"] = b
    if params.skip is not None:
        arrays["skip"] = params.skip
    if params.tare is not None:
        arrays["tare_json"] = np.array(json.dumps(params.tare, sort_keys=True))
    return arrays


def content_sha256(params: TFEParams) -> str:
    """The hash of a model's content: each entry but the provenance, by name, its dtype, shape
    and bytes (what ``provenance_json`` names as ``content_sha256``)."""
    h = hashlib.sha256()
    for name, arr in sorted(_content_arrays(params).items()):
        arr = np.ascontiguousarray(arr)
        h.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def save_model(path: str | Path, params: TFEParams) -> None:
    """Write ``params`` to ``path`` (an ``.npz`` archive, written atomically; the name is kept
    as given, no suffix is added). A provenance gets the content's hash."""
    path = Path(path)
    arrays = _content_arrays(params)
    if params.provenance is not None:
        provenance = {**params.provenance, "content_sha256": content_sha256(params)}
        arrays["provenance_json"] = np.array(json.dumps(provenance, sort_keys=True))
    save_npz(path, **arrays)


def load_params(path: str | Path) -> TFEParams:
    """Read and validate a file written by ``save_model``; ValueError saying what is wrong."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            data = {key: archive[key] for key in archive.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(f"{path}: not a TFE model file (cannot read it as .npz: {exc})") from None
    if not isinstance(data, dict):  # np.load gives an ndarray for a bare .npy file
        raise ValueError(f"{path}: not a TFE model file")

    def scalar(key: str) -> Any:
        if key not in data:
            raise ValueError(f"{path}: not a TFE model file (no '{key}' entry)")
        if data[key].shape != ():
            raise ValueError(f"{path}: '{key}' is not a scalar")
        return data[key].item()

    if scalar("format") != FORMAT_NAME:
        raise ValueError(f"{path}: not a TFE model file (format {scalar('format')!r})")
    version = scalar("format_version")
    if version not in READABLE_VERSIONS:
        raise ValueError(f"{path}: TFE format version {version}, this code reads versions "
                         f"{', '.join(str(v) for v in READABLE_VERSIONS)}")
    n_layers = scalar("n_layers")
    if not isinstance(n_layers, int) or n_layers < 1:
        raise ValueError(f"{path}: bad layer count {n_layers!r}")
    required = [f"W{i}" for i in range(n_layers)] + [f"b{i}" for i in range(n_layers)]
    required += ["x_mean", "x_std", "y_mean", "y_std"]
    missing = [key for key in required if key not in data]
    if missing:
        raise ValueError(f"{path}: TFE model file lacks {', '.join(missing)}")
    try:
        config = json.loads(scalar("config_json"))
    except (TypeError, json.JSONDecodeError):
        raise ValueError(f"{path}: config_json is not valid JSON") from None
    if not isinstance(config, dict):
        raise ValueError(f"{path}: config_json is not a JSON object")
    history = None
    if version >= 2:
        try:
            history = json.loads(scalar("history_json"))
        except (TypeError, json.JSONDecodeError):
            raise ValueError(f"{path}: history_json is not valid JSON") from None
    tare = provenance = None
    if version >= 3:
        tare = _json_entry(path, data, "tare_json", scalar)
        provenance = _json_entry(path, data, "provenance_json", scalar)
    try:
        params = TFEParams(
            weights=tuple(data[f"W{i}"] for i in range(n_layers)),
            biases=tuple(data[f"b{i}"] for i in range(n_layers)),
            x_mean=data["x_mean"], x_std=data["x_std"], y_mean=data["y_mean"], y_std=data["y_std"],
            config=config, history=history, skip=data.get("skip") if version >= 2 else None,
            tare=tare, provenance=provenance,
        )
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if provenance is not None:
        _check_provenance(path, params)
    return params


def _json_entry(path: Path, data: dict, key: str, scalar) -> Any:
    """An optional JSON entry: None when absent or ``null``; a JSON object otherwise."""
    if key not in data:
        return None
    try:
        value = json.loads(scalar(key))
    except (TypeError, json.JSONDecodeError):
        raise ValueError(f"{path}: {key} is not valid JSON") from None
    if value is not None and not isinstance(value, dict):
        raise ValueError(f"{path}: {key} is not a JSON object")
    return value


def _check_provenance(path: Path, params: TFEParams) -> None:
    """A file that says how it was made must be what it says: its content hash, and for a
    temporal TFE the feature layout this code makes (one line naming what differs)."""
    from follower.tfe.features import FEATURE_LAYOUT

    prov = params.provenance
    recorded = prov.get("content_sha256")
    if recorded is not None and recorded != content_sha256(params):
        raise ValueError(f"{path}: its content does not match its content_sha256 {str(recorded)[:12]}…: the file was altered")
    if params.history is not None:
        layout = prov.get("feature_layout")
        if layout != FEATURE_LAYOUT:
            raise ValueError(f"{path}: made for feature layout {layout!r}, this code makes {FEATURE_LAYOUT!r} "
                             f"(remake it with the command in its provenance)")


def _folded(params: TFEParams) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray | None]:
    """A network's layers with its input and output normalisation folded in (raw units in and
    out), and its linear path likewise: (weights, biases, skip)."""
    ws = [np.array(w) for w in params.weights]
    bs = [np.array(b) for b in params.biases]
    inv = 1.0 / params.x_std
    bs[0] = bs[0] - ws[0] @ (params.x_mean * inv)
    ws[0] = ws[0] * inv[None, :]
    ws[-1] = ws[-1] * params.y_std[:, None]
    bs[-1] = bs[-1] * params.y_std + params.y_mean
    skip = None
    if params.skip is not None:
        skip = params.skip * params.y_std[:, None] * inv[None, :]
        bs[-1] = bs[-1] - skip @ params.x_mean
    return ws, bs, skip


def _diagonal_blocks(w: np.ndarray, k: int) -> np.ndarray | None:
    """(k, rows / k, cols / k): the k diagonal blocks of ``w`` when it is block-diagonal with
    k equal blocks (the hidden layers of an ensemble of k members), else None."""
    rows, cols = w.shape
    if k < 2 or rows % k or cols % k:
        return None
    r, c = rows // k, cols // k
    blocks = np.stack([w[j * r:(j + 1) * r, j * c:(j + 1) * c] for j in range(k)])
    off = w.copy()
    for j in range(k):
        off[j * r:(j + 1) * r, j * c:(j + 1) * c] = 0.0
    return np.ascontiguousarray(blocks) if not np.any(off) else None


def _compiled_layers(ws: list[np.ndarray], bs: list[np.ndarray], skip: np.ndarray | None, members: int) -> tuple | None:
    """The folded layers as ``kernels.forward`` takes them, transposed: (first, its bias,
    hidden blocks (layers, members, width, width), their biases, last, its bias, skip); None
    without a hidden layer or when the hidden layers are not all one width."""
    if len(ws) < 2 or any(w.shape != (ws[0].shape[0], ws[0].shape[0]) for w in ws[1:-1]):
        return None
    n_h = ws[0].shape[0]
    k = members if members > 1 and all(_diagonal_blocks(w, members) is not None for w in ws[1:-1]) else 1
    width = n_h // k
    hidden = np.zeros((len(ws) - 2, k, width, width))
    for layer, w in enumerate(ws[1:-1]):
        for m in range(k):
            hidden[layer, m] = w[m * width:(m + 1) * width, m * width:(m + 1) * width].T
    hidden_b = np.array(bs[1:-1]).reshape(len(ws) - 2, n_h) if len(ws) > 2 else np.zeros((0, n_h))
    skip_t = np.zeros((ws[0].shape[1], ws[-1].shape[0])) if skip is None else skip.T
    c = np.ascontiguousarray
    return (c(ws[0].T), c(bs[0], dtype=float), c(hidden), c(hidden_b, dtype=float), c(ws[-1].T), c(bs[-1], dtype=float), c(skip_t))


class NumpyTFE:
    """The TFE forward pass in numpy.

    ``predict`` takes one sample (7,) → (3,) or a batch (n, 7) → (n, 3), raw units in and out
    (N and quaternion; N). The single-sample path reuses buffers owned by the instance, so one
    instance must not be shared between threads calling ``predict`` concurrently.
    """

    def __init__(self, params: TFEParams) -> None:
        self.params = params
        # Fold x_n = (x − μx)/σx into the first layer, y = y_n σy + μy into the last one.
        ws, bs, skip = _folded(params)
        self._skip = None if skip is None else np.ascontiguousarray(skip)
        self._w = [np.ascontiguousarray(w) for w in ws]
        self._b = bs
        self.n_inputs = n_in = len(params.x_mean)
        members = params.config.get("members", 1) if isinstance(params.config, Mapping) else 1
        self.members = members if isinstance(members, int) and not isinstance(members, bool) and members > 1 else 1
        """Networks averaged in this one (``ensemble_params``; 1: a single network)."""
        # The single-sample path: augmented matrices [W | b] on buffers [h, 1]. The inputs live in
        # the last layer's buffer, [x, 1, h], so that a linear path is a block of its matrix.
        widths = [w.shape[0] for w in ws[:-1]]
        last_in = np.zeros(n_in + 1 + (widths[-1] if widths else 0))
        last_in[n_in] = 1.0
        self._in_view = last_in[:n_in]
        bufs = [last_in[:n_in + 1]]
        for width in widths[:-1]:
            buf = np.zeros(width + 1)
            buf[-1] = 1.0
            bufs.append(buf)
        if widths:
            bufs.append(last_in)
        self._out = np.zeros(N_OUTPUTS)
        skip_block = self._skip if self._skip is not None else np.zeros((N_OUTPUTS, n_in))
        # (matrix, input buffer, output view, relu?) per layer
        self._steps = []
        for i, (w, b) in enumerate(zip(ws, bs)):
            last = i == len(ws) - 1
            if last and widths:
                wb = np.hstack([skip_block, b[:, None], w])
            elif last:  # no hidden layer: the inputs are the last layer's own
                wb = np.hstack([w + skip_block, b[:, None]])
            else:
                wb = np.hstack([w, b[:, None]])
            if last:
                dest = self._out
            elif i == len(ws) - 2:
                dest = last_in[n_in + 1:]
            else:
                dest = bufs[i + 1][: w.shape[0]]
            blocks = _diagonal_blocks(w, self.members) if 0 < i < len(ws) - 1 else None
            if blocks is not None:  # (members, out, in) @ (members, in, 1) and the bias
                k = self.members
                src = bufs[i][: w.shape[1]].reshape(k, -1, 1)
                self._steps.append((blocks, b.reshape(k, -1, 1), src, dest.reshape(k, -1, 1), True))
                continue
            self._steps.append((np.ascontiguousarray(wb), None, bufs[i] if not (last and widths) else last_in, dest, not last))

        self._compiled = _compiled_layers(ws, bs, self._skip, self.members)
        """The single-sample path's arrays for ``follower.tfe.kernels.forward`` (None: a network
        whose hidden layers differ in width, which the numpy steps above serve)."""
        self._scratch = self._forward = None
        if self._compiled is not None:
            from follower.tfe.kernels import forward

            self._scratch, self._forward = np.zeros((2, ws[0].shape[0])), forward

    @classmethod
    def load(cls, path: str | Path) -> "NumpyTFE":
        return cls(load_params(path))

    @property
    def blocked_layers(self) -> int:
        """Hidden layers the single-sample path multiplies block by block (an ensemble's)."""
        return sum(bias is not None for _, bias, _, _, _ in self._steps)

    @property
    def input(self) -> np.ndarray:
        """The single-sample path's input buffer (n_inputs,): a caller may write a sample into
        it and call ``predict_input``, saving the copy ``predict`` makes."""
        return self._in_view

    def predict_input(self) -> np.ndarray:
        """The output (3,) for the sample in ``input`` (a new array): one compiled call
        (``follower.tfe.kernels.forward``) where the network's shape allows, else the numpy
        steps. The two agree to rounding (numpy's BLAS orders its sums its own way)."""
        if self._forward is not None:
            self._forward(self._in_view, *self._compiled, self._scratch, self._out)
            return self._out.copy()
        return self.predict_input_numpy()

    def predict_input_numpy(self) -> np.ndarray:
        """``predict_input`` by numpy's products, layer by layer."""
        dot, matmul, add, maximum = np.dot, np.matmul, np.add, np.maximum
        for wb, bias, src, dest, relu in self._steps:
            if bias is None:
                dot(wb, src, out=dest)
            else:
                matmul(wb, src, out=dest)
                add(dest, bias, out=dest)
            if relu:
                maximum(dest, 0.0, out=dest)
        return self._out.copy()

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape == (self.n_inputs,):
            self._in_view[:] = x
            return self.predict_input()
        if x.ndim == 2 and x.shape[1] == self.n_inputs:
            h = x
            last = len(self._w) - 1
            for i, (w, b) in enumerate(zip(self._w, self._b)):
                h = h @ w.T
                h += b
                if i < last:
                    np.maximum(h, 0.0, out=h)
            if self._skip is not None:
                h += x @ self._skip.T
            return h
        raise ValueError(f"TFE input must have shape ({self.n_inputs},) or (n, {self.n_inputs}), got {x.shape}")


def ensemble_params(members: list[TFEParams]) -> TFEParams:
    """One network whose output is the mean of the members' outputs, exactly: their first
    layers side by side, their hidden layers block-diagonal, their last layers averaged. The
    members must take the same inputs and have the same number of layers (one hidden at least)."""
    if not members:
        raise ValueError("TFE ensemble: no members")
    first = members[0]
    for m in members[1:]:
        if m.history != first.history or len(m.x_mean) != len(first.x_mean):
            raise ValueError("TFE ensemble: the members take different inputs")
        if len(m.weights) != len(first.weights):
            raise ValueError("TFE ensemble: the members have different numbers of layers")
    if len(first.weights) < 2:
        raise ValueError("TFE ensemble: the members need a hidden layer")
    folded = [_folded(m) for m in members]
    k = float(len(members))
    weights: list[np.ndarray] = [np.vstack([f[0][0] for f in folded])]
    biases: list[np.ndarray] = [np.concatenate([f[1][0] for f in folded])]
    for i in range(1, len(first.weights) - 1):
        blocks = [f[0][i] for f in folded]
        rows, cols = sum(b.shape[0] for b in blocks), sum(b.shape[1] for b in blocks)
        w = np.zeros((rows, cols))
        r = c = 0
        for b in blocks:
            w[r:r + b.shape[0], c:c + b.shape[1]] = b
            r, c = r + b.shape[0], c + b.shape[1]
        weights.append(w)
        biases.append(np.concatenate([f[1][i] for f in folded]))
    weights.append(np.hstack([f[0][-1] for f in folded]) / k)
    biases.append(np.mean([f[1][-1] for f in folded], axis=0))
    skips = [f[2] if f[2] is not None else np.zeros((N_OUTPUTS, len(first.x_mean))) for f in folded]
    skip = np.mean(skips, axis=0) if any(f[2] is not None for f in folded) else None
    n_in = len(first.x_mean)
    config = dict(first.config)
    config["members"] = len(members)
    return TFEParams(weights=tuple(weights), biases=tuple(biases), x_mean=np.zeros(n_in), x_std=np.ones(n_in),
                     y_mean=np.zeros(N_OUTPUTS), y_std=np.ones(N_OUTPUTS), config=config, history=first.history, skip=skip)
