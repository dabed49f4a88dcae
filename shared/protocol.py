"""The wire schema: one frozen dataclass per message, compact msgpack encoding, strict validation.

Schema version 2. Every message travels as a msgpack **array** — ``[v, type, seq, stamp_ns, …]``
with ``v`` = ``SCHEMA_VERSION`` and ``type`` a small integer code — whose remaining elements are
positional; the floats travel in binary blocks of little-endian float32 (values the leader
computes with) and float16 (clamp ranges and diagnostics, rounded outward so a range only
grows). ``docs/protocol.md`` is the full specification; this module is its reference
implementation.

Validation happens in each dataclass's ``__post_init__``, so an instance that exists is a valid
message, and it holds exactly the values the wire carries: every float is rounded to its wire
precision there, so what the follower keeps and what the leader decodes are the same numbers.
``decode`` reuses the same checks after verifying the array's shape. The receiver is the last
line of defence in front of a haptic device and a robot, so anything doubtful is rejected with
one exception type, ``ProtocolError``, which the receive loop counts and drops — it must never
crash on the wire.

The ranges below are far wider than anything physical (they are not the safety limits, which the
leader and follower apply themselves); they exist so that every accepted value keeps the downstream
arithmetic finite, e.g. the rendering of a degree-5 model from the extreme support and the
smallest feature scale stays below 1e90 N, far from float64 overflow, before the leader clamps it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, TypeVar, overload

import msgpack
import numpy as np

from shared import nima
from shared.nima import memory as nima_memory
from shared.keys import ROLES

SCHEMA_VERSION = 2
"""Bumped on any change a receiver of the previous version could misread; receivers accept only
their own version, because a silently misinterpreted impedance is worse than no force at all.
Version 1 (msgpack maps of float64) is refused with a one-line error naming it."""

# Value ranges, inclusive unless stated otherwise.
MAX_POS_M = 10.0  # |pos_m|, |reference_pos_m| components
MAX_VEL_M_S = 100.0  # |vel_m_s| components
MAX_FORCE_N = 1000.0  # |force_n|, |force_lo_n|, |force_hi_n|
MAX_PARAM_N = 1e9  # |params| (newtons per unit scaled feature)
MAX_SUPPORT = 65504.0  # |support_lo|, |support_hi| components (m, m/s, m/s^2): the largest float16
MIN_FEATURE_SCALE = 1e-9  # feature_scale components lie in [MIN, MAX]
MAX_FEATURE_SCALE = 1e6
MAX_FIT_RMSE_N = 65504.0  # fit_rmse_n in [0, MAX]: the largest float16 (the sender caps it there)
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

MOTION_DEFS = ("increment", "contact_onset")  # on the wire: the index, 0 or 1
STATES = ("ok", "stale", "holding", "estop", "fault")

# Decoder limits: generous for the largest valid message (about 1.7 KiB: a degree-5 model with a
# 64-knot law on every axis) yet small enough that hostile input cannot make msgpack allocate or
# recurse much.
MAX_MESSAGE_BYTES = 4096
_UNPACK_LIMITS: dict[str, int] = {
    "max_str_len": MAX_NAME_LEN,
    "max_bin_len": 1024,
    "max_ext_len": 0,
    "max_array_len": 16,
    "max_map_len": MAX_RATES,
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


_F32, _F16, _U16 = struct.Struct("<f"), struct.Struct("<e"), struct.Struct("<H")


def _round(value: float, precision: str) -> float:
    """``value`` rounded to what its wire block carries (inf beyond the format's range).

    "f32": nearest float32. "f16": nearest float16. "f16-" / "f16+": the float16 at or below /
    at or above (a range's low / high end rounded outward, so it only grows and still holds 0).
    """
    try:
        if precision == "f32":
            return _F32.unpack(_F32.pack(value))[0]
        half = _F16.unpack(_F16.pack(value))[0]
    except OverflowError:
        return math.copysign(math.inf, value)
    if (precision == "f16-" and half > value) or (precision == "f16+" and half < value):
        half = _f16_step(half, up=precision == "f16+")
    return half


def _f16_step(half: float, up: bool) -> float:
    """The float16 next to ``half`` towards +inf (``up``) or -inf."""
    if half == 0.0:
        return 2.0**-24 if up else -(2.0**-24)  # the smallest subnormals
    bits = _U16.unpack(_F16.pack(half))[0]
    bits += 1 if (half > 0) == up else -1  # the magnitude grows away from zero, shrinks towards it
    return _F16.unpack(_U16.pack(bits))[0]


@functools.lru_cache(maxsize=256)
def _bound(value: float, precision: str) -> float:
    return _round(value, precision.rstrip("+-"))


def _real(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False, precision: str = "f32") -> float:
    """A finite float rounded to its wire ``precision`` (see ``_round``), in [lo, hi] or (lo, hi].

    The range is checked on the rounded value against the bounds rounded to nearest the same
    way, so that a value accepted when a message is built is accepted again when it is decoded.
    """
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
    rounded = _round(value, precision)
    lo_w, hi_w = _bound(lo, precision), _bound(hi, precision)
    if not (lo_w <= rounded <= hi_w) or (lo_open and rounded == lo_w):
        interval = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
        raise ProtocolError(f"{name}: {value if math.isinf(rounded) else rounded} outside {interval}")
    return rounded


def _array(name: str, value: Any, length: int) -> Sequence[Any]:
    """Check that ``value`` is a flat array of ``length`` items (list, tuple or 1-D ndarray)."""
    if type(value) is tuple or type(value) is list:  # the common case, before the ABC checks below
        if len(value) != length:
            raise ProtocolError(f"{name}: expected {length} elements, got {len(value)}")
        return value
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


def _vector(name: str, value: Any, length: int, bound: float, precision: str = "f32") -> tuple[float, ...]:
    """A tuple of ``length`` Python floats, each finite, within ``[-bound, bound]`` and rounded."""
    items = _array(name, value, length)
    rounded = _f32_vector(items, bound) if precision == "f32" else _round_block(items, -bound, bound, precision)
    if rounded is not None:
        return rounded
    return tuple(_real(f"{name}[{i}]", x, -bound, bound, precision=precision) for i, x in enumerate(items))


def _round_block(items: Sequence[Any], lo: float, hi: float, precision: str, lo_open: bool = False) -> tuple[float, ...] | None:
    """``_real`` on every item, inlined for blocks of plain reals (a message being built, or one
    decoded, whose values are already at their precision): the same rounding, to nearest or
    outward, and the same range check, without a call and an error label per element. None
    at the first item that is not a plain finite real inside the range: the per-element path
    then rounds it or names it."""
    fmt = _F32 if precision == "f32" else _F16
    up, down = precision == "f16+", precision == "f16-"
    base = precision.rstrip("+-")
    lo_w, hi_w = _bound(lo, base), _bound(hi, base)
    out = []
    for x in items:
        if type(x) not in _PLAIN_REALS:  # bool is not a number here: refused as _real does
            return None
        try:
            x = float(x)
            r = fmt.unpack(fmt.pack(x))[0]
        except OverflowError:
            return None
        if (up and r < x) or (down and r > x):
            r = _f16_step(r, up=up)
        # x - x is 0 only for a finite x (a bound may round to inf, and inf then passes it)
        if not lo_w <= r <= hi_w or (lo_open and r == lo_w) or x - x != 0.0:
            return None
        out.append(r)
    return tuple(out)


_PLAIN_REALS = frozenset((float, int, np.float64, np.float32))


def _f32_vector(items: Sequence[Any], bound: float) -> tuple[float, ...] | None:
    """``_real`` on every item, inlined for the common case (plain reals that round into range):
    the same rounding and the same bound, without a call and an error label per element. None
    at the first item that is not such a value: the per-element path then names it."""
    hi = _bound(bound, "f32")
    out = []
    for x in items:
        if type(x) not in _PLAIN_REALS:  # bool is not int here: refused as _real does
            return None
        try:
            r = _F32.unpack(_F32.pack(x))[0]
        except OverflowError:
            return None
        if not -hi <= r <= hi:  # NaN and inf fail too
            return None
        out.append(r)
    return tuple(out)


def _knot_vector(name: str, value: Any, lo: float, hi: float, precision: str = "f32") -> tuple[float, ...]:
    """A tuple of 2…``MAX_KNOTS`` finite floats in [lo, hi], rounded."""
    if isinstance(value, (list, tuple, np.ndarray)) and 2 <= len(value) <= MAX_KNOTS:
        items = _array(name, value, len(value))
    else:
        size = len(value) if isinstance(value, (list, tuple, np.ndarray)) else type(value).__name__
        raise ProtocolError(f"{name}: expected an array of 2 to {MAX_KNOTS} knots, got {size}")
    rounded = _round_block(items, lo, hi, precision)
    if rounded is not None:
        return rounded
    return tuple(_real(f"{name}[{i}]", x, lo, hi, precision=precision) for i, x in enumerate(items))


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
        w, x, y, z = quat
        norm = math.sqrt(w * w + x * x + y * y + z * z)  # sum()'s order, without a generator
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
        lo = _vector("support_lo", self.support_lo, 3, MAX_SUPPORT, "f16-")
        hi = _vector("support_hi", self.support_hi, 3, MAX_SUPPORT, "f16+")
        for j, (a, b) in enumerate(zip(lo, hi)):
            _check_range_holds_zero(f"support_lo[{j}]", f"support_hi[{j}]", a, b)
        _set(self, "support_lo", lo)
        _set(self, "support_hi", hi)
        _set_force_range(self)
        _set(self, "fit_rmse_n", _real("fit_rmse_n", self.fit_rmse_n, 0.0, MAX_FIT_RMSE_N, precision="f16"))


def _set_force_range(obj: AxisModel | MemoryAxis) -> None:
    """Check and round ``force_lo_n``/``force_hi_n``: float16, outward, a range holding 0."""
    force_lo = _real("force_lo_n", obj.force_lo_n, -MAX_FORCE_N, MAX_FORCE_N, precision="f16-")
    force_hi = _real("force_hi_n", obj.force_hi_n, -MAX_FORCE_N, MAX_FORCE_N, precision="f16+")
    _check_range_holds_zero("force_lo_n", "force_hi_n", force_lo, force_hi)
    _set(obj, "force_lo_n", force_lo)
    _set(obj, "force_hi_n", force_hi)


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
        damping = _knot_vector("damping_n_s_m", self.damping_n_s_m, 0.0, MAX_DAMPING_N_S_M, "f16")
        if len(damping) != len(force):
            raise ProtocolError(f"damping_n_s_m: {len(damping)} knots, force_n has {len(force)}")
        _set(self, "force_n", force)
        _set(self, "damping_n_s_m", damping)
        _set_force_range(self)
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

    window_end_ns: int
    window_s: float
    motion_def: str
    increment_s: float
    reference_pos_m: tuple[float, float, float]
    feature_scale: tuple[float, float, float]
    axes: tuple[AxisModel, AxisModel, AxisModel]
    memory: MemoryLaw | None = None
    """The long-memory law rendered beneath the polynomial: None when the model has none (the
    thesis' NIMA and IMA) or when ``law_seq`` names it. With a law, ``motion_def`` must be
    "contact_onset"."""
    law_seq: int | None = None
    """Instead of the law itself: the ``seq`` of the earlier message on this key that carried the
    law this model renders (the follower sends a law in full only when it changed by a felt
    amount, or after a refresh period). A receiver that does not hold that message's law must
    not apply this model."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.memory is not None and not isinstance(self.memory, MemoryLaw):
            raise ProtocolError(f"memory: expected a MemoryLaw or nil, got {type(self.memory).__name__}")
        _set(self, "window_end_ns", _integer("window_end_ns", self.window_end_ns, 0, self.stamp_ns))
        _set(self, "window_s", _real("window_s", self.window_s, 0.0, MAX_WINDOW_S, lo_open=True))
        _set(self, "motion_def", _choice("motion_def", self.motion_def, MOTION_DEFS))
        if self.memory is not None and self.motion_def != "contact_onset":
            raise ProtocolError(f"memory: a long-memory law needs motion_def 'contact_onset', got {self.motion_def!r}")
        if self.law_seq is not None:
            if self.memory is not None:
                raise ProtocolError("law_seq: a message carries its law or names an earlier one, not both")
            _set(self, "law_seq", _integer("law_seq", self.law_seq, 0, self.seq - 1))
            if self.motion_def != "contact_onset":
                raise ProtocolError(f"law_seq: a long-memory law needs motion_def 'contact_onset', got {self.motion_def!r}")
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
"""Type name -> message class."""

TYPE_CODES: Mapping[str, int] = MappingProxyType({"motion": 1, "impedance": 2, "force": 3, "status": 4})
"""Type name -> the integer that stands for it in a message's second element."""
_CLASS_OF_CODE: Mapping[int, type[Message]] = MappingProxyType({TYPE_CODES[t]: c for t, c in MESSAGE_TYPES.items()})

M = TypeVar("M", bound=Message)


# --- the wire layout ------------------------------------------------------------------------------
#
# Each message is a msgpack array: the header [v, type, seq, stamp_ns], then the elements below.
# A block is a msgpack bin of little-endian floats, the fields in the order listed, each of the
# length given (scalars are 1); the layouts are data so that the encoder, the decoder and the
# tests read the same table, and docs/protocol.md §4 is checked against it.

Layout = tuple[tuple[str, int], ...]

MOTION_ELEMENTS = ("kinematics", "clutch", "held")
MOTION_KINEMATICS: Layout = (("pos_m", 3), ("vel_m_s", 3), ("quat_wxyz", 4), ("grip", 1))  # float32
FORCE_ELEMENTS = ("force_n",)
FORCE_BLOCK: Layout = (("force_n", 3),)  # float32
IMPEDANCE_ELEMENTS = ("window_age_ns", "motion_def", "orders", "model_f32", "model_f16")  # then the law, optional
MODEL_F32: Layout = (("window_s", 1), ("increment_s", 1), ("reference_pos_m", 3), ("feature_scale", 3))  # then each axis'


def axis_f32(order: int) -> Layout:
    """An axis' float32 fields in ``model_f32``, after ``MODEL_F32``, axes x, y, z in turn."""
    return (("params", 3 * order),)


AXIS_F16: Layout = (("support_lo", 3), ("support_hi", 3), ("force_lo_n", 1), ("force_hi_n", 1), ("fit_rmse_n", 1))
"""An axis' float16 fields in ``model_f16``, axes x, y, z in turn."""
MEMORY_ELEMENTS = ("in_contact", "normal_axis", "normal_sign", "knots", "law_f32", "law_f16")
LAW_F32: Layout = (("anchor_m", 3), ("contact_n", 1), ("place_m", 1))  # then each axis'


def law_axis_f32(knots: int) -> Layout:
    """A long-memory axis' float32 fields in ``law_f32``, after ``LAW_F32``, axes x, y, z in turn."""
    return (("first_knot_m", 1), ("knot_spacing_m", 1), ("max_stiffness_n_m", 1), ("coupling_n_m2", 3),
            ("cross_n_m", 3), ("force_n", knots))


def law_axis_f16(knots: int) -> Layout:
    """A long-memory axis' float16 fields in ``law_f16``, axes x, y, z in turn."""
    return (("force_lo_n", 1), ("force_hi_n", 1), ("damping_n_s_m", knots))


STATUS_ELEMENTS = ("role", "state", "rates_hz", "order_histogram", "dropped", "invalid")
HEADER = ("v", "type", "seq", "stamp_ns")
ELEMENTS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "motion": MOTION_ELEMENTS, "impedance": IMPEDANCE_ELEMENTS, "force": FORCE_ELEMENTS, "status": STATUS_ELEMENTS})
"""Type name -> the names of the elements after the header (impedance may add "memory")."""

_DTYPES = {"f32": np.dtype("<f4"), "f16": np.dtype("<f2")}


def _size(layout: Layout) -> int:
    return sum(n for _, n in layout)


def _pack_block(values: Sequence[float], dtype: str) -> bytes:
    return np.asarray(values, dtype=_DTYPES[dtype]).tobytes()


def _flat(obj: Any, layout: Layout) -> list[float]:
    out: list[float] = []
    for name, n in layout:
        value = getattr(obj, name)
        out.extend(value if isinstance(value, tuple) else (value,))
    return out


def _unpack_block(name: str, data: Any, dtype: str, count: int, what: str) -> list[float]:
    if not isinstance(data, bytes):
        raise ProtocolError(f"{name}: expected bin, got {type(data).__name__}")
    size = _DTYPES[dtype].itemsize
    if len(data) != count * size:
        raise ProtocolError(f"{name}: expected {count * size} bytes ({count} {dtype} for {what}), got {len(data)}")
    return np.frombuffer(data, dtype=_DTYPES[dtype]).astype(np.float64).tolist()


def _fields(values: list[float], start: int, layout: Layout) -> tuple[dict[str, Any], int]:
    """The fields of ``layout`` read from ``values`` at ``start``: a length of 1 is a scalar, any
    other a list (every array field is longer: 3·order parameters, 2 or more knots)."""
    out: dict[str, Any] = {}
    for name, n in layout:
        out[name] = values[start] if n == 1 else values[start:start + n]
        start += n
    return out, start


def _counts(name: str, value: Any, lo: int, hi: int) -> tuple[int, int, int]:
    items = _array(name, value, 3)
    return tuple(_integer(f"{name}[{i}]", n, lo, hi) for i, n in enumerate(items))  # type: ignore[return-value]


# --- encoding and decoding ------------------------------------------------------------------------


def _body(msg: Message) -> list[Any]:
    if isinstance(msg, MotionMsg):
        return [_pack_block(_flat(msg, MOTION_KINEMATICS), "f32"), msg.clutch, msg.held]
    if isinstance(msg, ForceMsg):
        return [_pack_block(_flat(msg, FORCE_BLOCK), "f32")]
    if isinstance(msg, StatusMsg):
        return [msg.role, msg.state, dict(msg.rates_hz), list(msg.order_histogram), msg.dropped, msg.invalid]
    assert isinstance(msg, ImpedanceMsg)
    f32 = _flat(msg, MODEL_F32)
    f16: list[float] = []
    for axis in msg.axes:
        f32 += _flat(axis, axis_f32(axis.order))
        f16 += _flat(axis, AXIS_F16)
    body: list[Any] = [msg.stamp_ns - msg.window_end_ns, MOTION_DEFS.index(msg.motion_def),
                       [a.order for a in msg.axes], _pack_block(f32, "f32"), _pack_block(f16, "f16")]
    if msg.memory is not None:
        law = msg.memory
        law32, law16 = _flat(law, LAW_F32), []
        for axis in law.axes:
            law32 += _flat(axis, law_axis_f32(len(axis.force_n)))
            law16 += _flat(axis, law_axis_f16(len(axis.force_n)))
        body.append([law.in_contact, law.normal_axis, int(law.normal_sign), [len(a.force_n) for a in law.axes],
                     _pack_block(law32, "f32"), _pack_block(law16, "f16")])
    elif msg.law_seq is not None:
        body.append(msg.law_seq)
    return body


def encode(msg: Message) -> bytes:
    """Serialise a message to its msgpack array.

    The instance was validated when it was built (and is frozen), and its floats already hold
    their wire precision, so what is encoded is valid and decodes to an equal message.
    """
    cls = type(msg)
    if MESSAGE_TYPES.get(getattr(cls, "TYPE", "")) is not cls:
        raise TypeError(f"not a wire message: {cls.__name__}")
    wire = [SCHEMA_VERSION, TYPE_CODES[cls.TYPE], msg.seq, msg.stamp_ns, *_body(msg)]
    # Status rates are the only floats outside a block; they are float32 already.
    return msgpack.packb(wire, use_bin_type=True, use_single_float=True)


def _unpack(data: Any) -> list[Any]:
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
    if isinstance(obj, dict) and obj.get("v") == 1:
        raise ProtocolError(f"v: schema version 1 (a msgpack map) is not {SCHEMA_VERSION}; "
                            "the sender runs an older release and must be upgraded")
    if not isinstance(obj, list):
        raise ProtocolError(f"message: expected an array, got {type(obj).__name__}")
    if not obj:
        raise ProtocolError("v: missing schema version")
    version = obj[0]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise ProtocolError(f"v: schema version {_show(version)} is not {SCHEMA_VERSION}")
    return obj


def _message_class(obj: list[Any], expected_type: type[Message] | None) -> type[Message]:
    if len(obj) < 2:
        raise ProtocolError("type: missing message type")
    code = obj[1]
    cls = _CLASS_OF_CODE.get(code) if type(code) is int else None
    if cls is None:
        raise ProtocolError(f"type: unknown message type {_show(code)}")
    if expected_type is not None and cls is not expected_type:
        raise ProtocolError(f"type: got {cls.TYPE!r}, expected {expected_type.TYPE!r}")
    return cls


def peek(data: Any) -> tuple[str, int]:
    """A payload's type name and ``seq`` from its header alone (``ProtocolError`` if unreadable):
    for link accounting, which counts every message, valid or not."""
    obj = _unpack(data)
    cls = _message_class(obj, None)
    if len(obj) < 3:
        raise ProtocolError("seq: missing")
    return cls.TYPE, _integer("seq", obj[2], 0, MAX_SEQ)


def _prefixed(where: str, build: Any, **kwargs: Any) -> Any:
    try:
        return build(**kwargs)
    except ProtocolError as exc:
        raise ProtocolError(f"{where}.{exc}") from None


def _impedance_from_wire(head: dict[str, Any], elements: list[Any]) -> ImpedanceMsg:
    age, motion_def, orders, model_f32, model_f16, *rest = elements
    age = _integer("window_age_ns", age, 0, head["stamp_ns"])
    motion_def = MOTION_DEFS[_integer("motion_def", motion_def, 0, len(MOTION_DEFS) - 1)]
    orders = _counts("orders", orders, 1, MAX_ORDER)
    layout32 = MODEL_F32 + sum((axis_f32(n) for n in orders), ())
    what = f"orders {list(orders)}"
    f32 = _unpack_block("model_f32", model_f32, "f32", _size(layout32), what)
    f16 = _unpack_block("model_f16", model_f16, "f16", 3 * _size(AXIS_F16), what)
    fields32, at32 = _fields(f32, 0, MODEL_F32)
    axes, at16 = [], 0
    for i, order in enumerate(orders):
        params, at32 = _fields(f32, at32, axis_f32(order))
        ranges, at16 = _fields(f16, at16, AXIS_F16)
        axes.append(_prefixed(f"axes[{i}]", AxisModel, order=order, **params, **ranges))
    law: dict[str, Any] = {}
    if rest:  # the law itself, or the seq of the message that carried it
        law = {"law_seq": rest[0]} if isinstance(rest[0], int) and not isinstance(rest[0], bool) else {"memory": _memory_from_wire(rest[0])}
    return ImpedanceMsg(**head, window_end_ns=head["stamp_ns"] - age, motion_def=motion_def, **fields32,
                        axes=tuple(axes), **law)


def _memory_from_wire(obj: Any) -> MemoryLaw:
    if not isinstance(obj, list):
        raise ProtocolError(f"memory: expected an array (a law) or an integer (law_seq), got {type(obj).__name__}")
    if len(obj) != len(MEMORY_ELEMENTS):
        raise ProtocolError(f"memory: expected {len(MEMORY_ELEMENTS)} elements, got {len(obj)}")
    in_contact, normal_axis, normal_sign, knots, law_f32, law_f16 = obj
    knots = _counts("memory.knots", knots, 2, MAX_KNOTS)
    what = f"knots {list(knots)}"
    layout32 = LAW_F32 + sum((law_axis_f32(k) for k in knots), ())
    layout16 = sum((law_axis_f16(k) for k in knots), ())
    f32 = _unpack_block("memory.law_f32", law_f32, "f32", _size(layout32), what)
    f16 = _unpack_block("memory.law_f16", law_f16, "f16", _size(layout16), what)
    head, at32 = _fields(f32, 0, LAW_F32)
    axes, at16 = [], 0
    for i, k in enumerate(knots):
        part32, at32 = _fields(f32, at32, law_axis_f32(k))
        part16, at16 = _fields(f16, at16, law_axis_f16(k))
        axes.append(_prefixed(f"memory.axes[{i}]", MemoryAxis, **part32, **part16))
    sign = _integer("memory.normal_sign", normal_sign, -1, 1)
    return _prefixed("memory", MemoryLaw, in_contact=in_contact, normal_axis=normal_axis, normal_sign=float(sign),
                     axes=tuple(axes), **head)


@overload
def decode(data: bytes, expected_type: type[M]) -> M: ...
@overload
def decode(data: bytes, expected_type: None = None) -> Message: ...
def decode(data: bytes, expected_type: type[Message] | None = None) -> Message:
    """Parse and validate one payload; raise ``ProtocolError`` and nothing else for bad input.

    With ``expected_type`` a message of another type is rejected too, which is what a subscriber
    on a single-type key wants. The version is checked before anything else so that another
    schema is reported as a version mismatch, not as field errors.
    """
    if expected_type is not None and expected_type not in MESSAGE_TYPES.values():
        raise TypeError(f"expected_type must be a message class, got {expected_type!r}")
    obj = _unpack(data)
    cls = _message_class(obj, expected_type)
    names = HEADER + ELEMENTS[cls.TYPE]
    allowed = (len(names), len(names) + 1) if cls is ImpedanceMsg else (len(names),)
    if len(obj) not in allowed:
        raise ProtocolError(f"message: a {cls.TYPE!r} message has {' or '.join(map(str, allowed))} elements, got {len(obj)}")
    head = {"seq": obj[2], "stamp_ns": obj[3]}
    elements = obj[len(HEADER):]
    if cls is MotionMsg:
        kinematics = _unpack_block("kinematics", elements[0], "f32", _size(MOTION_KINEMATICS), "a motion")
        fields32, _ = _fields(kinematics, 0, MOTION_KINEMATICS)
        return MotionMsg(**head, **fields32, clutch=elements[1], held=elements[2])
    if cls is ForceMsg:
        fields32, _ = _fields(_unpack_block("force_n", elements[0], "f32", _size(FORCE_BLOCK), "a force"), 0, FORCE_BLOCK)
        return ForceMsg(**head, **fields32)
    if cls is StatusMsg:
        return StatusMsg(**head, **dict(zip(STATUS_ELEMENTS, elements)))
    header = Message(**head)  # the header's own checks first: the window's age is bounded by the stamp
    return _impedance_from_wire({"seq": header.seq, "stamp_ns": header.stamp_ns}, elements)


MAX_SEQ_RATE_HZ = 2000.0
"""The fastest a sender numbers messages on one key: twice the 1 kHz of motion and force."""
SEQ_SLACK = 64
"""Sequence numbers a message may run ahead of ``MAX_SEQ_RATE_HZ`` × its stamp's advance."""
STAMP_SLACK_S = 1.0
"""How far a message's stamp may run ahead of the time the receiver saw pass since the last one
it accepted: the delay of that last message beyond this one's, which a link keeping order
bounds, and more than any stall of a receiver's loop makes it."""


class WallStamps:
    """Message stamps from the wall clock that strictly increase, as ``docs/protocol.md`` §5 asks
    of a sender: a wall clock stepped back (NTP) repeats the last stamp plus 1 ns until it has
    caught up, so the receiver's filter never takes the sender's newer messages for replays. One
    per sending process (an instance pickles, for a process of its own); the argument, a
    pipeline's time, is not used."""

    def __init__(self) -> None:
        self.last_ns = 0

    def __call__(self, _t_s: float | None = None) -> int:
        self.last_ns = max(time.time_ns(), self.last_ns + 1)
        return self.last_ns


class SequenceFilter:
    """Receiver-side gate for one key: decode, then accept only a message newer than the last
    accepted, in ``seq`` and in ``stamp_ns`` both, and not implausibly far ahead of it.

    Zenoh can deliver a stale sample after a newer one (reconnection, multiple routes) and a
    recorded stream can be replayed; acting on an older impedance or motion than the one already
    applied would step the force or the robot backwards. One filter per subscribed key; the
    counters feed ``StatusMsg``.

    **Ahead, but not too far.** Given the receiver's time (``now_s``), a message is also refused
    (``implausible``) if its stamp runs more than ``STAMP_SLACK_S`` ahead of the time that passed
    on the receiver since the last acceptance, or its ``seq`` more than ``SEQ_SLACK`` ahead of
    what ``MAX_SEQ_RATE_HZ`` allows over its stamp's advance: one message with seq 2⁶⁴−1 and a
    stamp in the year 2262 would otherwise make every later real one look old, and lock its
    sender out until its token came back.

    **A restarted sender** counts from 0 again. Its liveliness token reappearing is the signal to
    ``reset``; but Zenoh aggregates tokens by key, so a new sender that appears while the old
    one's token lingers (a dead host whose session has not yet timed out) produces no such
    signal. ``receive(..., accept_restart=True)`` covers that case: the caller passes it while
    nothing has been accepted for longer than its staleness limit (its safe state is on), and a
    message whose ``seq`` went back but whose ``stamp_ns`` is newer than the last accepted one is
    then taken as a restarted sender's, not as a replay (a replay carries old stamps). After a
    ``reset`` the filter still remembers the newest stamp it ever accepted: a message stamped no
    later is a replay of the sender before the restart, and refused.
    """

    def __init__(self) -> None:
        self.last_seq: int | None = None
        self.last_stamp_ns: int | None = None
        self.newest_stamp_ns: int | None = None
        """The newest stamp ever accepted, kept across ``reset``: older ones are replays."""
        self._accepted_s: float | None = None
        self.accepted = 0
        self.dropped_out_of_order = 0
        self.implausible = 0
        """Messages refused for running too far ahead (the class docstring)."""
        self.invalid = 0
        self.restarts = 0
        """Senders taken as restarted: by ``reset`` or by a newer stamp with ``accept_restart``."""
        self.last_error: str | None = None

    def receive(self, data: bytes, expected_type: type[M], accept_restart: bool = False, now_s: float | None = None) -> M | None:
        """Return the decoded message if it is valid and newer than the last accepted, else None.
        ``now_s``: when it arrived, on the receiver's monotonic clock [s] (None: the bounds on how
        far ahead it may run are not applied)."""
        try:
            msg = decode(data, expected_type)
        except ProtocolError as exc:
            self.invalid += 1
            self.last_error = str(exc)
            return None
        if self.last_seq is None:
            if self.newest_stamp_ns is not None and msg.stamp_ns <= self.newest_stamp_ns:
                self.dropped_out_of_order += 1  # stamped before the reset: the previous sender's
                return None
        else:
            restart = msg.seq <= self.last_seq
            if msg.stamp_ns <= self.last_stamp_ns or (restart and not accept_restart):
                self.dropped_out_of_order += 1
                return None
            if now_s is not None and self._too_far_ahead(msg, now_s, restart):
                self.implausible += 1
                self.last_error = f"seq {msg.seq}, stamp_ns {msg.stamp_ns}: too far ahead of the last accepted"
                return None
            self.restarts += restart
        self.last_seq, self.last_stamp_ns = msg.seq, msg.stamp_ns
        self.newest_stamp_ns = max(self.newest_stamp_ns or 0, msg.stamp_ns)
        self._accepted_s = now_s
        self.accepted += 1
        return msg

    def _too_far_ahead(self, msg: Message, now_s: float, restart: bool) -> bool:
        stamp_step_s = (msg.stamp_ns - self.last_stamp_ns) * 1e-9
        elapsed_s = max(now_s - self._accepted_s, 0.0) if self._accepted_s is not None else 0.0
        if stamp_step_s > elapsed_s + STAMP_SLACK_S:
            return True
        return not restart and msg.seq - self.last_seq > SEQ_SLACK + MAX_SEQ_RATE_HZ * stamp_step_s

    def reset(self) -> None:
        """Forget the last ``seq``: call when the sender's liveliness token reappears, because a
        restarted sender counts from 0 again and would otherwise be dropped until it caught up."""
        if self.last_seq is not None:
            self.restarts += 1
        self.last_seq = self.last_stamp_ns = self._accepted_s = None


def carries_law(data: bytes) -> bool:
    """Whether a payload looks like an impedance message that carries its long-memory law in full
    (its tenth element is an array): a cheap look, no validation, for a mailbox deciding what it
    must not drop. Anything unreadable is False."""
    try:
        obj = msgpack.unpackb(data, raw=False, **_UNPACK_LIMITS)
    except Exception:  # noqa: BLE001 - not msgpack: certainly not a law
        return False
    return (isinstance(obj, list) and len(obj) == len(HEADER) + len(IMPEDANCE_ELEMENTS) + 1
            and obj[1] == TYPE_CODES["impedance"] and isinstance(obj[-1], list))


class LawBook:
    """Receiver side of ``law_seq``: the newest long-memory law received in full, by its message's
    ``seq``, so that a model naming it can be completed.

    One per impedance key, fed only with messages its ``SequenceFilter`` accepted (so in
    ``seq`` order); ``reset`` with the filter, when the sender restarted, because a restarted
    sender's seq numbers name other messages.
    """

    def __init__(self) -> None:
        self.seq: int | None = None
        self.law: MemoryLaw | None = None
        self.missing = 0
        """Models not applied because their law was not held (its message was lost)."""

    def complete(self, msg: ImpedanceMsg) -> ImpedanceMsg | None:
        """``msg`` with its law in place, or None when it names a law this book does not hold."""
        if msg.memory is not None:
            self.seq, self.law = msg.seq, msg.memory
            return msg
        if msg.law_seq is None:
            return msg
        if msg.law_seq == self.seq:
            return dataclasses.replace(msg, memory=self.law, law_seq=None)
        self.missing += 1
        return None

    def reset(self) -> None:
        self.seq = self.law = None


# --- the identified model on the wire -----------------------------------------------------------


def impedance_msg(model: nima.ImpedanceModel, seq: int, stamp_ns: int, window_end_ns: int,
                  law_seq: int | None = None) -> ImpedanceMsg:
    """The wire form of an identified model (raises ProtocolError if it is not sendable).

    Its floats are rounded to the wire's precision. A support beyond the float16 range is
    narrowed to it (a narrower clamp renders less, never more) and a fit error capped; both are
    far beyond anything a tool and tissue produce."""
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
            AxisModel(order=a.order, params=a.params, support_lo=np.maximum(a.support_lo, -MAX_SUPPORT),
                      support_hi=np.minimum(a.support_hi, MAX_SUPPORT), force_lo_n=a.force_lo_n,
                      force_hi_n=a.force_hi_n, fit_rmse_n=min(a.fit_rmse_n, MAX_FIT_RMSE_N))
            for a in model.axes
        ),
        law_seq=law_seq,
        memory=None if model.memory is None or law_seq is not None else MemoryLaw(
            anchor_m=model.memory.anchor_m, in_contact=model.memory.in_contact, normal_axis=model.memory.normal_axis,
            normal_sign=model.memory.normal_sign, contact_n=model.memory.contact_n, place_m=model.memory.place_m,
            axes=tuple(MemoryAxis(first_knot_m=a.first_knot_m, knot_spacing_m=a.spacing_m, force_n=a.force_n,
                                  damping_n_s_m=a.damping_n_s_m, force_lo_n=a.force_lo_n, force_hi_n=a.force_hi_n,
                                  coupling_n_m2=a.coupling_n_m2, cross_n_m=a.cross_n_m, max_stiffness_n_m=a.max_stiffness_n_m)
                       for a in model.memory.axes)),
    )


def impedance_model(msg: ImpedanceMsg) -> nima.ImpedanceModel:
    """The model a received ``ImpedanceMsg`` describes, ready for ``nima.ForceRenderer``; a
    message naming its law by ``law_seq`` is completed by a ``LawBook`` first."""
    if msg.law_seq is not None:
        raise ValueError("the message names its law (law_seq): complete it with a LawBook first")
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
