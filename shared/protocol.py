"""The wire schema: one frozen dataclass per message, msgpack encoding, strict validation.

Every message travels as a msgpack map holding ``"v"`` (``SCHEMA_VERSION``), ``"type"`` (the
message's tag), ``"seq"``, ``"stamp_ns"`` and the message's own fields, with arrays as msgpack
arrays of float64. ``docs/protocol.md`` is the full specification; this module is its reference
implementation.

Validation happens in each dataclass's ``__post_init__``, so an instance that exists is a valid
message: the sender cannot publish a NaN or an out-of-range value, and ``decode`` reuses the same
checks after verifying the map's shape. The receiver is the last line of defence in front of a
haptic device and a robot, so anything doubtful is rejected with one exception type,
``ProtocolError``, which the receive loop counts and drops — it must never crash on the wire.

The ranges below are far wider than anything physical (they are not the safety limits, which the
leader and follower apply themselves); they exist so that every accepted value keeps the downstream
arithmetic finite, e.g. the rendering of a degree-5 model from the extreme support and the
smallest feature scale stays below 1e90 N, far from float64 overflow, before the leader clamps it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Any, ClassVar, TypeVar, overload

import msgpack
import numpy as np

from shared import nima
from shared.nima import memory as nima_memory
from shared.keys import ROLES

SCHEMA_VERSION = 1
"""Bumped on any change a receiver of the previous version could misread; receivers accept only
their own version, because a silently misinterpreted impedance is worse than no force at all."""

# Value ranges, inclusive unless stated otherwise.
MAX_POS_M = 10.0  # |pos_m|, |reference_pos_m| components
MAX_VEL_M_S = 100.0  # |vel_m_s| components
MAX_FORCE_N = 1000.0  # |force_n|, |force_lo_n|, |force_hi_n|
MAX_PARAM_N = 1e9  # |params| (newtons per unit scaled feature)
MAX_SUPPORT = 1e6  # |support_lo|, |support_hi| components (m, m/s, m/s^2)
MIN_FEATURE_SCALE = 1e-9  # feature_scale components lie in [MIN, MAX]
MAX_FEATURE_SCALE = 1e6
MAX_FIT_RMSE_N = 1e6  # fit_rmse_n in [0, MAX]; a held-out error may exceed the force range
MAX_ORDER = 5  # order in [1, MAX_ORDER]
QUAT_NORM_TOL = 1e-3  # | |quat_wxyz| - 1 | <= tolerance
MAX_SEQ = 2**64 - 1  # seq is a uint64
MAX_STAMP_NS = 2**63 - 1  # stamp_ns, window_end_ns: int64 ns since the Unix epoch, >= 0
MAX_COUNT = 2**64 - 1  # order_histogram, dropped, invalid
MAX_WINDOW_S = 60.0  # window_s in (0, MAX]
MAX_INCREMENT_S = 60.0  # increment_s in [0, MAX]
MAX_RATE_HZ = 1e6  # rates_hz values in [0, MAX]
MAX_RATES = 16  # entries in rates_hz
MAX_NAME_LEN = 64  # UTF-8 bytes in any string, including rates_hz keys
MAX_KNOTS = 64  # knots per axis of a long-memory law, at least 2
MAX_KNOT_SPACING_M = 1.0  # knot_spacing_m in (0, MAX]
MAX_PLACE_M = 1.0  # a long-memory law's place_m in (0, MAX]
MAX_DAMPING_N_S_M = 1e4  # damping_n_s_m values in [0, MAX]
MAX_STIFFNESS_N_M = 1e6  # max_stiffness_n_m in (0, MAX]; |cross_n_m| components
MAX_COUPLING_N_M2 = 1e9  # |coupling_n_m2| components

MOTION_DEFS = ("increment", "contact_onset")
STATES = ("ok", "stale", "holding", "estop", "fault")

# Decoder limits: generous for the largest valid message (about 1 KiB, 15-element arrays, 16-entry
# maps) yet small enough that hostile input cannot make msgpack allocate or recurse much.
MAX_MESSAGE_BYTES = 65536
_UNPACK_LIMITS: dict[str, int] = {
    "max_str_len": MAX_NAME_LEN,
    "max_bin_len": 0,
    "max_ext_len": 0,
    "max_array_len": 64,
    "max_map_len": 32,
}


class ProtocolError(ValueError):
    """A message that must not be sent or acted on; the text starts with the offending field."""


# --- field checks: each converts an accepted value to its canonical Python type or raises --------


def _show(value: Any) -> str:
    """A short repr for error messages, since a hostile payload can make the repr large."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _at(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _integer(name: str, value: Any, lo: int, hi: int) -> int:
    # bool is an int subclass in Python and in some clients' msgpack maps; a flag where a count
    # belongs is a sender bug, not a number.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ProtocolError(f"{name}: expected an integer, got {type(value).__name__}")
    value = int(value)
    if not lo <= value <= hi:
        raise ProtocolError(f"{name}: {value} outside [{lo}, {hi}]")
    return value


def _real(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise ProtocolError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise ProtocolError(f"{name}: {_show(value)} is too large for a float64") from None
    if not math.isfinite(value):
        raise ProtocolError(f"{name}: non-finite value {value}")
    if value < lo or value > hi or (lo_open and value == lo):
        interval = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
        raise ProtocolError(f"{name}: {value} outside {interval}")
    return value


def _array(name: str, value: Any, length: int) -> Sequence[Any]:
    """Check that ``value`` is a flat array of ``length`` items (list, tuple or 1-D ndarray)."""
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise ProtocolError(f"{name}: expected a 1-D array, got shape {value.shape}")
    elif isinstance(
        value, (str, bytes, bytearray, memoryview, Mapping, msgpack.ExtType)
    ) or not isinstance(value, Sequence):
        raise ProtocolError(f"{name}: expected an array of {length}, got {type(value).__name__}")
    if len(value) != length:
        raise ProtocolError(f"{name}: expected {length} elements, got {len(value)}")
    return value


def _vector(name: str, value: Any, length: int, bound: float) -> tuple[float, ...]:
    """A tuple of ``length`` Python floats, each finite and within ``[-bound, bound]``."""
    items = _array(name, value, length)
    return tuple(_real(f"{name}[{i}]", x, -bound, bound) for i, x in enumerate(items))


def _knot_vector(name: str, value: Any, lo: float, hi: float) -> tuple[float, ...]:
    """A tuple of 2…``MAX_KNOTS`` finite floats in [lo, hi]."""
    if isinstance(value, (list, tuple, np.ndarray)) and 2 <= len(value) <= MAX_KNOTS:
        items = _array(name, value, len(value))
    else:
        size = len(value) if isinstance(value, (list, tuple, np.ndarray)) else type(value).__name__
        raise ProtocolError(f"{name}: expected an array of 2 to {MAX_KNOTS} knots, got {size}")
    return tuple(_real(f"{name}[{i}]", x, lo, hi) for i, x in enumerate(items))


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ProtocolError(f"{name}: expected a bool, got {type(value).__name__}")
    return bool(value)


def _choice(name: str, value: Any, options: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in options:
        raise ProtocolError(f"{name}: {_show(value)} is not one of {options}")
    return value


def _set(obj: object, name: str, value: Any) -> None:
    """Store the canonical value on a frozen dataclass from inside its ``__post_init__``."""
    object.__setattr__(obj, name, value)


# --- messages -------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Message:
    """Header shared by every message; concrete messages are the subclasses below.

    ``seq`` increases by one per message a sender publishes on a key, so receivers can drop
    replayed or reordered samples. ``stamp_ns`` is the sender's wall clock (ns since the Unix
    epoch) when the message was built; it is informative across hosts (clocks may differ) and
    exact for the sender's own bookkeeping. Fields are keyword-only because several are
    same-shaped 3-vectors that a positional call could silently swap.
    """

    TYPE: ClassVar[str]

    seq: int
    stamp_ns: int

    def __post_init__(self) -> None:
        _set(self, "seq", _integer("seq", self.seq, 0, MAX_SEQ))
        _set(self, "stamp_ns", _integer("stamp_ns", self.stamp_ns, 0, MAX_STAMP_NS))

    @classmethod
    def _from_wire(cls, body: dict[str, Any]) -> Message:
        """Build from a decoded map whose keys are exactly this class's fields."""
        return cls(**body)


@dataclass(frozen=True, kw_only=True)
class MotionMsg(Message):
    """Leader -> follower at 1 kHz: the handle's state in the leader command frame.

    ``clutch`` True means the clutch is engaged and the robot must not follow; ``held`` True means
    the operator holds the handle (deadman pressed). The quaternion is sent as measured, not
    renormalised, so a receiver sees what the device reported.
    """

    TYPE: ClassVar[str] = "motion"

    pos_m: tuple[float, float, float]
    vel_m_s: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    grip: float
    clutch: bool
    held: bool

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "pos_m", _vector("pos_m", self.pos_m, 3, MAX_POS_M))
        _set(self, "vel_m_s", _vector("vel_m_s", self.vel_m_s, 3, MAX_VEL_M_S))
        quat = _vector("quat_wxyz", self.quat_wxyz, 4, 1.0 + QUAT_NORM_TOL)
        norm = math.sqrt(sum(q * q for q in quat))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ProtocolError(f"quat_wxyz: norm {norm} is not within {QUAT_NORM_TOL} of 1")
        _set(self, "quat_wxyz", quat)
        _set(self, "grip", _real("grip", self.grip, 0.0, 1.0))
        _set(self, "clutch", _flag("clutch", self.clutch))
        _set(self, "held", _flag("held", self.held))


@dataclass(frozen=True, kw_only=True)
class AxisModel:
    """The impedance model of one Cartesian axis, part of an ``ImpedanceMsg``.

    ``params`` holds ``3 * order`` coefficients in newtons for the scaled features ordered
    (u, u̇, ü, u², u̇², ü², …). The supports are the min/max of u [m], u̇ [m/s], ü [m/s²] over the
    window and the force range the min/max of the measured force; the leader clamps into them so
    a polynomial is never evaluated where it was not fitted. Both ranges must contain 0: zero
    motion has to render zero force (the model has no intercept — the kick-back safety), which a
    clamp into a range excluding 0 would break, so the sender widens its min/max to include 0.
    """

    order: int
    params: tuple[float, ...]
    support_lo: tuple[float, float, float]
    support_hi: tuple[float, float, float]
    force_lo_n: float
    force_hi_n: float
    fit_rmse_n: float

    def __post_init__(self) -> None:
        order = _integer("order", self.order, 1, MAX_ORDER)
        _set(self, "order", order)
        _set(self, "params", _vector("params", self.params, 3 * order, MAX_PARAM_N))
        lo = _vector("support_lo", self.support_lo, 3, MAX_SUPPORT)
        hi = _vector("support_hi", self.support_hi, 3, MAX_SUPPORT)
        for j, (a, b) in enumerate(zip(lo, hi)):
            _check_range_holds_zero(f"support_lo[{j}]", f"support_hi[{j}]", a, b)
        _set(self, "support_lo", lo)
        _set(self, "support_hi", hi)
        force_lo = _real("force_lo_n", self.force_lo_n, -MAX_FORCE_N, MAX_FORCE_N)
        force_hi = _real("force_hi_n", self.force_hi_n, -MAX_FORCE_N, MAX_FORCE_N)
        _check_range_holds_zero("force_lo_n", "force_hi_n", force_lo, force_hi)
        _set(self, "force_lo_n", force_lo)
        _set(self, "force_hi_n", force_hi)
        _set(self, "fit_rmse_n", _real("fit_rmse_n", self.fit_rmse_n, 0.0, MAX_FIT_RMSE_N))


def _check_range_holds_zero(lo_name: str, hi_name: str, lo: float, hi: float) -> None:
    if lo > hi:
        raise ProtocolError(f"{lo_name}: {lo} > {hi_name} {hi}")
    if not lo <= 0.0 <= hi:
        raise ProtocolError(f"{lo_name}/{hi_name}: [{lo}, {hi}] does not contain 0")


@dataclass(frozen=True, kw_only=True)
class MemoryAxis:
    """One axis of the long-memory law, part of a ``MemoryLaw`` (``shared/nima/memory.py``).

    With u_j = p_j − anchor_m[j] for the leader's position p, the force on axis i is

        s(u_i) − b(u_i)·u̇_i + c·u_i + Σ_j cross_n_m[j]·u_j,   c = clamp(Σ_j coupling_n_m2[j]·u_j, −max_stiffness_n_m, 0)

    clamped into [force_lo_n, force_hi_n]. s and b are linear between knots at
    first_knot_m + k·knot_spacing_m; s continues straight beyond the end knots, b is held at its
    end values.
    """

    first_knot_m: float
    knot_spacing_m: float
    force_n: tuple[float, ...]
    damping_n_s_m: tuple[float, ...]
    force_lo_n: float
    force_hi_n: float
    coupling_n_m2: tuple[float, float, float]
    cross_n_m: tuple[float, float, float]
    max_stiffness_n_m: float

    def __post_init__(self) -> None:
        _set(self, "first_knot_m", _real("first_knot_m", self.first_knot_m, -MAX_POS_M, MAX_POS_M))
        _set(self, "knot_spacing_m", _real("knot_spacing_m", self.knot_spacing_m, 0.0, MAX_KNOT_SPACING_M, lo_open=True))
        force = _knot_vector("force_n", self.force_n, -MAX_FORCE_N, MAX_FORCE_N)
        damping = _knot_vector("damping_n_s_m", self.damping_n_s_m, 0.0, MAX_DAMPING_N_S_M)
        if len(damping) != len(force):
            raise ProtocolError(f"damping_n_s_m: {len(damping)} knots, force_n has {len(force)}")
        _set(self, "force_n", force)
        _set(self, "damping_n_s_m", damping)
        force_lo = _real("force_lo_n", self.force_lo_n, -MAX_FORCE_N, MAX_FORCE_N)
        force_hi = _real("force_hi_n", self.force_hi_n, -MAX_FORCE_N, MAX_FORCE_N)
        _check_range_holds_zero("force_lo_n", "force_hi_n", force_lo, force_hi)
        _set(self, "force_lo_n", force_lo)
        _set(self, "force_hi_n", force_hi)
        _set(self, "coupling_n_m2", _vector("coupling_n_m2", self.coupling_n_m2, 3, MAX_COUPLING_N_M2))
        _set(self, "cross_n_m", _vector("cross_n_m", self.cross_n_m, 3, MAX_STIFFNESS_N_M))
        _set(self, "max_stiffness_n_m", _real("max_stiffness_n_m", self.max_stiffness_n_m, 0.0, MAX_STIFFNESS_N_M, lo_open=True))


@dataclass(frozen=True, kw_only=True)
class MemoryLaw:
    """The long-memory law of an ``ImpedanceMsg``: per-axis anchors and one ``MemoryAxis`` each.

    ``in_contact`` false: the contact ended and only the surface normal's law is kept, so the
    leader feels the next touch of that surface at once. With ``normal_axis`` n ≥ 0 the other
    axes' force is multiplied by clamp(normal_sign · f_n / contact_n, 0, 1), f_n the normal
    axis' force from its ``MemoryAxis``: a lateral drag exists only in contact; and by a place
    gate, 1 while every other axis' u lies within its knots and falling linearly to 0 over
    ``place_m`` beyond them: a drag learned at one place is not extrapolated to another.
    """

    anchor_m: tuple[float, float, float]
    in_contact: bool
    normal_axis: int
    normal_sign: float
    contact_n: float
    place_m: float
    axes: tuple[MemoryAxis, MemoryAxis, MemoryAxis]

    def __post_init__(self) -> None:
        _set(self, "anchor_m", _vector("anchor_m", self.anchor_m, 3, MAX_POS_M))
        _set(self, "in_contact", _flag("in_contact", self.in_contact))
        _set(self, "normal_axis", _integer("normal_axis", self.normal_axis, -1, 2))
        sign = _real("normal_sign", self.normal_sign, -1.0, 1.0)
        if sign not in (-1.0, 1.0):
            raise ProtocolError(f"normal_sign: {sign} is not -1 or 1")
        _set(self, "normal_sign", sign)
        _set(self, "contact_n", _real("contact_n", self.contact_n, 0.0, MAX_FORCE_N, lo_open=True))
        _set(self, "place_m", _real("place_m", self.place_m, 0.0, MAX_PLACE_M, lo_open=True))
        axes = _array("axes", self.axes, 3)
        for i, axis in enumerate(axes):
            if not isinstance(axis, MemoryAxis):
                raise ProtocolError(f"axes[{i}]: expected a MemoryAxis, got {type(axis).__name__}")
        _set(self, "axes", tuple(axes))


def _memory_from_wire(obj: Any) -> MemoryLaw:
    _check_keys(MemoryLaw, obj, "memory")
    axes = obj["axes"]
    if isinstance(axes, list):
        decoded = []
        for i, a in enumerate(axes):
            _check_keys(MemoryAxis, a, f"memory.axes[{i}]")
            try:
                decoded.append(MemoryAxis(**a))
            except ProtocolError as exc:
                raise ProtocolError(f"memory.axes[{i}].{exc}") from None
        axes = tuple(decoded)
    try:
        return MemoryLaw(**{**obj, "axes": axes})
    except ProtocolError as exc:
        raise ProtocolError(f"memory.{exc}") from None


@dataclass(frozen=True, kw_only=True)
class ImpedanceMsg(Message):
    """Follower -> leader at ~100 Hz: the identified model, one ``AxisModel`` per axis x, y, z.

    ``window_end_ns`` is the follower time of the newest sample in the window (the leader ages
    the model from it). ``motion_def`` says how the leader must form u from its own motion:
    "increment" u(t) = p(t) - p(t - increment_s); "contact_onset"
    u(t) = p(t) - reference_pos_m. Features are (s / feature_scale)^k for s in (u, u̇, ü), which
    keeps the fitted coefficients well conditioned. All vectors are in the leader command frame.
    """

    TYPE: ClassVar[str] = "impedance"
    OPTIONAL: ClassVar[tuple[str, ...]] = ("memory",)

    window_end_ns: int
    window_s: float
    motion_def: str
    increment_s: float
    reference_pos_m: tuple[float, float, float]
    feature_scale: tuple[float, float, float]
    axes: tuple[AxisModel, AxisModel, AxisModel]
    memory: MemoryLaw | None = None
    """The long-memory law rendered beneath the polynomial, an optional key: absent when the
    model has none (the thesis' NIMA and IMA send exactly the messages they always did). With a
    law, ``motion_def`` must be "contact_onset". A receiver that does not know the key rejects
    the message as an unknown field, so no receiver renders half a model."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.memory is not None and not isinstance(self.memory, MemoryLaw):
            raise ProtocolError(f"memory: expected a MemoryLaw or nil, got {type(self.memory).__name__}")
        _set(self, "window_end_ns", _integer("window_end_ns", self.window_end_ns, 0, MAX_STAMP_NS))
        _set(self, "window_s", _real("window_s", self.window_s, 0.0, MAX_WINDOW_S, lo_open=True))
        _set(self, "motion_def", _choice("motion_def", self.motion_def, MOTION_DEFS))
        if self.memory is not None and self.motion_def != "contact_onset":
            raise ProtocolError(f"memory: a long-memory law needs motion_def 'contact_onset', got {self.motion_def!r}")
        _set(self, "increment_s", _real("increment_s", self.increment_s, 0.0, MAX_INCREMENT_S))
        reference = _vector("reference_pos_m", self.reference_pos_m, 3, MAX_POS_M)
        _set(self, "reference_pos_m", reference)
        scale = _array("feature_scale", self.feature_scale, 3)
        _set(
            self,
            "feature_scale",
            tuple(
                _real(f"feature_scale[{j}]", s, MIN_FEATURE_SCALE, MAX_FEATURE_SCALE)
                for j, s in enumerate(scale)
            ),
        )
        axes = _array("axes", self.axes, 3)
        for i, axis in enumerate(axes):
            if not isinstance(axis, AxisModel):
                raise ProtocolError(f"axes[{i}]: expected an AxisModel, got {type(axis).__name__}")
        _set(self, "axes", tuple(axes))

    @classmethod
    def _from_wire(cls, body: dict[str, Any]) -> ImpedanceMsg:
        axes = body["axes"]
        if isinstance(axes, list):  # anything else is reported by __post_init__
            decoded = tuple(_axis_from_wire(a, f"axes[{i}]") for i, a in enumerate(axes))
            body = {**body, "axes": decoded}
        if "memory" in body:  # present only with a law; nil is not a value it may take
            body = {**body, "memory": _memory_from_wire(body["memory"])}
        return cls(**body)


def _axis_from_wire(obj: Any, where: str) -> AxisModel:
    _check_keys(AxisModel, obj, where)
    try:
        return AxisModel(**obj)
    except ProtocolError as exc:
        raise ProtocolError(f"{where}.{exc}") from None


@dataclass(frozen=True, kw_only=True)
class ForceMsg(Message):
    """Follower -> any at 1 kHz: measured tip force in the leader command frame.

    Not needed for NIMA rendering; it feeds the direct-force-reflection baseline, logging and
    ground truth.
    """

    TYPE: ClassVar[str] = "force"

    force_n: tuple[float, float, float]

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "force_n", _vector("force_n", self.force_n, 3, MAX_FORCE_N))


@dataclass(frozen=True, kw_only=True)
class StatusMsg(Message):
    """Either side at 1-10 Hz: health for operators and the other side's watchdog display.

    ``order_histogram[k]`` counts windows in which order k + 1 was chosen; ``dropped`` and
    ``invalid`` are the sender's receive-side counts (out-of-order and malformed messages).
    ``rates_hz`` maps a free-form loop or stream name to its measured rate; it is stored
    read-only so the frozen message stays immutable.
    """

    TYPE: ClassVar[str] = "status"

    role: str
    state: str
    rates_hz: Mapping[str, float]
    order_histogram: tuple[int, int, int, int, int]
    dropped: int
    invalid: int

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "role", _choice("role", self.role, ROLES))
        _set(self, "state", _choice("state", self.state, STATES))
        _set(self, "rates_hz", _rates(self.rates_hz))
        histogram = _array("order_histogram", self.order_histogram, MAX_ORDER)
        counts = tuple(
            _integer(f"order_histogram[{k}]", n, 0, MAX_COUNT) for k, n in enumerate(histogram)
        )
        _set(self, "order_histogram", counts)
        _set(self, "dropped", _integer("dropped", self.dropped, 0, MAX_COUNT))
        _set(self, "invalid", _integer("invalid", self.invalid, 0, MAX_COUNT))


def _is_name(value: Any) -> bool:
    # Measured in UTF-8 bytes because that is what the decoder's max_str_len limits.
    if not isinstance(value, str):
        return False
    try:
        size = len(value.encode("utf-8"))
    except UnicodeEncodeError:  # lone surrogates: msgpack could not pack them either
        return False
    return 1 <= size <= MAX_NAME_LEN


def _rates(value: Any) -> Mapping[str, float]:
    if not isinstance(value, Mapping):
        raise ProtocolError(f"rates_hz: expected a map, got {type(value).__name__}")
    if len(value) > MAX_RATES:
        raise ProtocolError(f"rates_hz: {len(value)} entries, at most {MAX_RATES} allowed")
    rates: dict[str, float] = {}
    for name, rate in value.items():
        if not _is_name(name):
            raise ProtocolError(
                f"rates_hz: key {_show(name)} is not a UTF-8 string of 1..{MAX_NAME_LEN} bytes"
            )
        rates[name] = _real(f"rates_hz[{name!r}]", rate, 0.0, MAX_RATE_HZ)
    return MappingProxyType(rates)


MESSAGE_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {cls.TYPE: cls for cls in (MotionMsg, ImpedanceMsg, ForceMsg, StatusMsg)}
)
"""Wire type tag -> message class."""

M = TypeVar("M", bound=Message)


# --- encoding and decoding ------------------------------------------------------------------------


def _to_wire(value: Any) -> Any:
    if isinstance(value, (AxisModel, MemoryAxis, MemoryLaw)):
        return {f.name: _to_wire(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, tuple):
        return [_to_wire(v) for v in value]
    if isinstance(value, MappingProxyType):
        return dict(value)
    return value


def encode(msg: Message) -> bytes:
    """Serialise a message to its msgpack map.

    The instance was validated when it was built (and is frozen), so what is encoded is valid;
    floats are always packed as float64.
    """
    cls = type(msg)
    if MESSAGE_TYPES.get(getattr(cls, "TYPE", "")) is not cls:
        raise TypeError(f"not a wire message: {cls.__name__}")
    wire: dict[str, Any] = {"v": SCHEMA_VERSION, "type": cls.TYPE}
    for f in fields(msg):
        value = getattr(msg, f.name)
        if value is None and f.name in getattr(cls, "OPTIONAL", ()):
            continue  # an optional field a message does not carry is left out, not sent as nil
        wire[f.name] = _to_wire(value)
    return msgpack.packb(wire, use_bin_type=True)


def _check_keys(cls: type, obj: Any, where: str) -> None:
    """Require ``obj`` to be a map holding exactly the fields of dataclass ``cls``."""
    if not isinstance(obj, dict):
        raise ProtocolError(f"{where or 'message'}: expected a map, got {type(obj).__name__}")
    names = [f.name for f in fields(cls)]
    optional = getattr(cls, "OPTIONAL", ())
    for name in names:
        if name not in obj and name not in optional:
            raise ProtocolError(f"{_at(where, name)}: missing field")
    for key in obj:
        if key not in names:
            raise ProtocolError(f"{_at(where, _show(key))}: unknown field")


@overload
def decode(data: bytes, expected_type: type[M]) -> M: ...
@overload
def decode(data: bytes, expected_type: None = None) -> Message: ...
def decode(data: bytes, expected_type: type[Message] | None = None) -> Message:
    """Parse and validate one payload; raise ``ProtocolError`` and nothing else for bad input.

    With ``expected_type`` a message of another type is rejected too, which is what a subscriber
    on a single-type key wants. The version is checked before anything else so that a future
    schema with different fields is reported as a version mismatch, not as field errors.
    """
    if expected_type is not None and expected_type not in MESSAGE_TYPES.values():
        raise TypeError(f"expected_type must be a message class, got {expected_type!r}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"payload: {len(data)} bytes, at most {MAX_MESSAGE_BYTES} allowed")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    # msgpack documents ValueError subclasses but warns that "other exceptions can be raised
    # during unpacking"; whatever it raises, the payload is not a message we can read.
    except Exception as exc:
        reason = str(exc) or type(exc).__name__
        raise ProtocolError(f"payload: not msgpack within limits ({reason})") from exc
    if not isinstance(obj, dict):
        raise ProtocolError(f"message: expected a map, got {type(obj).__name__}")
    if "v" not in obj:
        raise ProtocolError("v: missing schema version")
    version = obj["v"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise ProtocolError(f"v: schema version {_show(version)} is not {SCHEMA_VERSION}")
    if "type" not in obj:
        raise ProtocolError("type: missing message type")
    tag = obj["type"]
    cls = MESSAGE_TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise ProtocolError(f"type: unknown message type {_show(tag)}")
    if expected_type is not None and cls is not expected_type:
        raise ProtocolError(f"type: got {tag!r}, expected {expected_type.TYPE!r}")
    body = {key: value for key, value in obj.items() if key not in ("v", "type")}
    _check_keys(cls, body, "")
    return cls._from_wire(body)


class SequenceFilter:
    """Receiver-side gate for one key: decode, then accept only strictly increasing ``seq``.

    Zenoh can deliver a stale sample after a newer one (reconnection, multiple routes) and a
    recorded stream can be replayed; acting on an older impedance or motion than the one already
    applied would step the force or the robot backwards. One filter per subscribed key; the
    counters feed ``StatusMsg``.

    A restarted sender counts from 0 again. Its liveliness token reappearing is the signal to
    ``reset``; but Zenoh aggregates tokens by key, so a new sender that appears while the old
    one's token lingers (a dead host whose session has not yet timed out) produces no such
    signal. ``receive(..., accept_restart=True)`` covers that case: the caller passes it while
    nothing has been accepted for longer than its staleness limit (its safe state is on), and a
    message whose ``seq`` went back but whose ``stamp_ns`` is newer than the last accepted one is
    then taken as a restarted sender's, not as a replay (a replay carries old stamps).
    """

    def __init__(self) -> None:
        self.last_seq: int | None = None
        self.last_stamp_ns: int | None = None
        self.accepted = 0
        self.dropped_out_of_order = 0
        self.invalid = 0
        self.restarts = 0
        """Senders taken as restarted: by ``reset`` or by a newer stamp with ``accept_restart``."""
        self.last_error: str | None = None

    def receive(self, data: bytes, expected_type: type[M], accept_restart: bool = False) -> M | None:
        """Return the decoded message if it is valid and newer than the last accepted, else None."""
        try:
            msg = decode(data, expected_type)
        except ProtocolError as exc:
            self.invalid += 1
            self.last_error = str(exc)
            return None
        if self.last_seq is not None and msg.seq <= self.last_seq:
            if not (accept_restart and msg.stamp_ns > self.last_stamp_ns):
                self.dropped_out_of_order += 1
                return None
            self.restarts += 1
        self.last_seq, self.last_stamp_ns = msg.seq, msg.stamp_ns
        self.accepted += 1
        return msg

    def reset(self) -> None:
        """Forget the last ``seq``: call when the sender's liveliness token reappears, because a
        restarted sender counts from 0 again and would otherwise be dropped until it caught up."""
        if self.last_seq is not None:
            self.restarts += 1
        self.last_seq = self.last_stamp_ns = None


# --- the identified model on the wire -----------------------------------------------------------


def impedance_msg(model: nima.ImpedanceModel, seq: int, stamp_ns: int, window_end_ns: int) -> ImpedanceMsg:
    """The wire form of an identified model (raises ProtocolError if it is not sendable)."""
    return ImpedanceMsg(
        seq=seq,
        stamp_ns=stamp_ns,
        window_end_ns=window_end_ns,
        window_s=model.window_s,
        motion_def=nima.MotionDefinition(model.motion_def).value,
        increment_s=model.increment_s,
        reference_pos_m=model.reference_pos_m,
        feature_scale=model.feature_scale,
        axes=tuple(
            AxisModel(order=a.order, params=a.params, support_lo=a.support_lo, support_hi=a.support_hi,
                      force_lo_n=a.force_lo_n, force_hi_n=a.force_hi_n, fit_rmse_n=a.fit_rmse_n)
            for a in model.axes
        ),
        memory=None if model.memory is None else MemoryLaw(
            anchor_m=model.memory.anchor_m, in_contact=model.memory.in_contact, normal_axis=model.memory.normal_axis,
            normal_sign=model.memory.normal_sign, contact_n=model.memory.contact_n, place_m=model.memory.place_m,
            axes=tuple(MemoryAxis(first_knot_m=a.first_knot_m, knot_spacing_m=a.spacing_m, force_n=a.force_n,
                                  damping_n_s_m=a.damping_n_s_m, force_lo_n=a.force_lo_n, force_hi_n=a.force_hi_n,
                                  coupling_n_m2=a.coupling_n_m2, cross_n_m=a.cross_n_m, max_stiffness_n_m=a.max_stiffness_n_m)
                       for a in model.memory.axes)),
    )


def impedance_model(msg: ImpedanceMsg) -> nima.ImpedanceModel:
    """The model a received ``ImpedanceMsg`` describes, ready for ``nima.ForceRenderer``."""
    return nima.ImpedanceModel(
        axes=tuple(
            nima.AxisModel(a.order, np.array(a.params), np.array(a.support_lo), np.array(a.support_hi),
                           a.force_lo_n, a.force_hi_n, a.fit_rmse_n)
            for a in msg.axes
        ),  # type: ignore[arg-type]
        window_end_s=msg.window_end_ns * 1e-9,
        window_s=msg.window_s,
        motion_def=nima.MotionDefinition(msg.motion_def),
        increment_s=msg.increment_s,
        reference_pos_m=np.array(msg.reference_pos_m),
        feature_scale=np.array(msg.feature_scale),
        memory=None if msg.memory is None else nima_memory.MemoryLaw(
            axes=tuple(nima_memory.MemoryAxis(a.first_knot_m, a.knot_spacing_m, a.force_n, a.damping_n_s_m, a.force_lo_n,
                                              a.force_hi_n, a.coupling_n_m2, a.cross_n_m, a.max_stiffness_n_m)
                       for a in msg.memory.axes),  # type: ignore[arg-type]
            anchor_m=msg.memory.anchor_m, in_contact=msg.memory.in_contact, normal_axis=msg.memory.normal_axis,
            normal_sign=msg.memory.normal_sign, contact_n=msg.memory.contact_n, place_m=msg.memory.place_m),
    )
