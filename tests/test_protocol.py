"""Wire schema: round trips, one rejection test per validation rule, fuzzing, sequence filtering.

The receiver sits in front of a haptic device and a robot, so the property that matters most is
the fuzz one: whatever bytes arrive, decode either returns a valid, all-finite message or raises
ProtocolError — never another exception.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import math
import re
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import protocol as p
from shared.protocol import (
    AxisModel,
    ForceMsg,
    ImpedanceMsg,
    Message,
    MotionMsg,
    ProtocolError,
    SequenceFilter,
    StatusMsg,
    decode,
    encode,
)

MESSAGE_CLASSES = (MotionMsg, ImpedanceMsg, ForceMsg, StatusMsg)
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- strategies building valid messages -----------------------------------------------------------


def reals(lo: float, hi: float, **kwargs: Any) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, **kwargs)


def vectors(n: int, lo: float, hi: float) -> st.SearchStrategy[tuple[float, ...]]:
    return st.tuples(*[reals(lo, hi)] * n)


@st.composite
def quaternions(draw: st.DrawFn) -> tuple[float, ...]:
    q = draw(vectors(4, -1.0, 1.0).filter(lambda q: math.fsum(x * x for x in q) > 1e-2))
    norm = math.sqrt(math.fsum(x * x for x in q))
    return tuple(x / norm for x in q)


@st.composite
def axis_models(draw: st.DrawFn) -> AxisModel:
    order = draw(st.integers(1, p.MAX_ORDER))
    return AxisModel(
        order=order,
        params=draw(vectors(3 * order, -p.MAX_PARAM_N, p.MAX_PARAM_N)),
        support_lo=draw(vectors(3, -p.MAX_SUPPORT, 0.0)),
        support_hi=draw(vectors(3, 0.0, p.MAX_SUPPORT)),
        force_lo_n=draw(reals(-p.MAX_FORCE_N, 0.0)),
        force_hi_n=draw(reals(0.0, p.MAX_FORCE_N)),
        fit_rmse_n=draw(reals(0.0, p.MAX_FIT_RMSE_N)),
    )


seqs = st.integers(0, p.MAX_SEQ)
stamps = st.integers(0, p.MAX_STAMP_NS)

motion_msgs = st.builds(
    MotionMsg,
    seq=seqs,
    stamp_ns=stamps,
    pos_m=vectors(3, -p.MAX_POS_M, p.MAX_POS_M),
    vel_m_s=vectors(3, -p.MAX_VEL_M_S, p.MAX_VEL_M_S),
    quat_wxyz=quaternions(),
    grip=reals(0.0, 1.0),
    clutch=st.booleans(),
    held=st.booleans(),
)
impedance_msgs = st.builds(
    ImpedanceMsg,
    seq=seqs,
    stamp_ns=stamps,
    window_end_ns=stamps,
    window_s=reals(0.0, p.MAX_WINDOW_S, exclude_min=True),
    motion_def=st.sampled_from(p.MOTION_DEFS),
    increment_s=reals(0.0, p.MAX_INCREMENT_S),
    reference_pos_m=vectors(3, -p.MAX_POS_M, p.MAX_POS_M),
    feature_scale=vectors(3, p.MIN_FEATURE_SCALE, p.MAX_FEATURE_SCALE),
    axes=st.tuples(axis_models(), axis_models(), axis_models()),
)
force_msgs = st.builds(
    ForceMsg, seq=seqs, stamp_ns=stamps, force_n=vectors(3, -p.MAX_FORCE_N, p.MAX_FORCE_N)
)
rate_names = st.text(min_size=1, max_size=16).filter(
    lambda s: len(s.encode("utf-8")) <= p.MAX_NAME_LEN
)
status_msgs = st.builds(
    StatusMsg,
    seq=seqs,
    stamp_ns=stamps,
    role=st.sampled_from(p.ROLES),
    state=st.sampled_from(p.STATES),
    rates_hz=st.dictionaries(rate_names, reals(0.0, p.MAX_RATE_HZ), max_size=p.MAX_RATES),
    order_histogram=st.tuples(*[st.integers(0, p.MAX_COUNT)] * p.MAX_ORDER),
    dropped=st.integers(0, p.MAX_COUNT),
    invalid=st.integers(0, p.MAX_COUNT),
)
any_msgs = st.one_of(motion_msgs, impedance_msgs, force_msgs, status_msgs)

# Arbitrary msgpack-encodable values, to put where a valid field was.
wire_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=4),
    lambda children: st.lists(children, max_size=6)
    | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)

# --- fixed, valid examples ------------------------------------------------------------------------


def example_axis(order: int = 2) -> AxisModel:
    return AxisModel(
        order=order,
        params=[0.5 * (k + 1) for k in range(3 * order)],
        support_lo=(-0.002, -0.01, -0.5),
        support_hi=(0.003, 0.02, 0.4),
        force_lo_n=-0.5,
        force_hi_n=2.0,
        fit_rmse_n=0.05,
    )


EXAMPLES: dict[type[Message], Message] = {
    MotionMsg: MotionMsg(
        seq=7,
        stamp_ns=1_700_000_000_000_000_000,
        pos_m=(0.01, -0.02, 0.03),
        vel_m_s=(0.1, 0.0, -0.1),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        grip=0.25,
        clutch=False,
        held=True,
    ),
    ImpedanceMsg: ImpedanceMsg(
        seq=8,
        stamp_ns=1_700_000_000_000_000_000,
        window_end_ns=1_699_999_999_990_000_000,
        window_s=0.3,
        motion_def="increment",
        increment_s=0.01,
        reference_pos_m=(0.0, 0.0, 0.0),
        feature_scale=(1e-3, 1e-2, 1e-1),
        axes=(example_axis(2), example_axis(1), example_axis(5)),
    ),
    ForceMsg: ForceMsg(seq=9, stamp_ns=1, force_n=(0.5, -1.0, 2.0)),
    StatusMsg: StatusMsg(
        seq=10,
        stamp_ns=2,
        role="follower",
        state="ok",
        rates_hz={"identify": 100.0, "ingest": 2000.0},
        order_histogram=(3, 0, 1, 0, 2),
        dropped=1,
        invalid=0,
    ),
}


def wire(msg: Message) -> dict[str, Any]:
    """The plain decoded map of an encoded message, for tests that tamper with it."""
    return msgpack.unpackb(encode(msg))


DELETE = object()


def mutate(obj: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    """Return a deep copy of ``obj`` with the item at ``path`` replaced (or deleted)."""
    out = copy.deepcopy(obj)
    parent = out
    for step in path[:-1]:
        parent = parent[step]
    if value is DELETE:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return out


def assert_all_finite(value: Any) -> None:
    if isinstance(value, float):
        assert math.isfinite(value)
    elif isinstance(value, (tuple, list)):
        for item in value:
            assert_all_finite(item)
    elif isinstance(value, Mapping):
        for item in value.values():
            assert_all_finite(item)
    elif dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            assert_all_finite(getattr(value, f.name))


# --- round trips ----------------------------------------------------------------------------------


@FAST
@given(msg=any_msgs)
def test_round_trip_equals_original(msg: Message) -> None:
    data = encode(msg)
    assert decode(data) == msg
    assert decode(data, type(msg)) == msg
    assert encode(decode(data)) == data


@pytest.mark.parametrize("cls", MESSAGE_CLASSES)
def test_wire_map_has_header_and_exactly_the_fields(cls: type[Message]) -> None:
    obj = wire(EXAMPLES[cls])
    assert obj["v"] == p.SCHEMA_VERSION
    assert obj["type"] == cls.TYPE
    optional = set(getattr(cls, "OPTIONAL", ()))
    assert set(obj) == {"v", "type"} | {f.name for f in dataclasses.fields(cls)} - optional  # the example has no law


def test_floats_are_packed_as_float64_even_when_given_as_ints() -> None:
    data = encode(ForceMsg(seq=0, stamp_ns=0, force_n=[1, 2, 3]))
    for x in (1.0, 2.0, 3.0):
        assert b"\xcb" + struct.pack(">d", x) in data
    assert data == encode(ForceMsg(seq=0, stamp_ns=0, force_n=[1.0, 2.0, 3.0]))


def test_numpy_inputs_become_tuples_of_python_floats() -> None:
    msg = MotionMsg(
        seq=np.uint64(3),
        stamp_ns=np.int64(4),
        pos_m=np.array([0.1, 0.2, 0.3], dtype=np.float32),
        vel_m_s=np.zeros(3),
        quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
        grip=np.float64(0.5),
        clutch=np.bool_(False),
        held=np.bool_(True),
    )
    assert type(msg.seq) is int and type(msg.stamp_ns) is int
    for vec in (msg.pos_m, msg.vel_m_s, msg.quat_wxyz):
        assert type(vec) is tuple and all(type(x) is float for x in vec)
    assert type(msg.grip) is float and type(msg.held) is bool
    assert decode(encode(msg)) == msg


def test_ints_are_accepted_where_floats_are_expected_on_the_wire() -> None:
    obj = mutate(wire(EXAMPLES[MotionMsg]), ("pos_m",), [0, 1, -1])
    msg = decode(msgpack.packb(obj), MotionMsg)
    assert msg.pos_m == (0.0, 1.0, -1.0) and all(type(x) is float for x in msg.pos_m)


def test_float32_on_the_wire_is_accepted() -> None:
    data = msgpack.packb(wire(EXAMPLES[ForceMsg]), use_single_float=True)
    assert decode(data, ForceMsg).force_n == (0.5, -1.0, 2.0)


def test_messages_are_immutable() -> None:
    msg = EXAMPLES[StatusMsg]
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.seq = 11  # type: ignore[misc]
    with pytest.raises(TypeError):
        msg.rates_hz["identify"] = 0.0  # type: ignore[index]


def test_encode_refuses_non_messages() -> None:
    with pytest.raises(TypeError):
        encode(example_axis())  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        encode({"v": 1})  # type: ignore[arg-type]


def test_decode_refuses_a_non_message_expected_type() -> None:
    with pytest.raises(TypeError):
        decode(encode(EXAMPLES[ForceMsg]), AxisModel)  # type: ignore[arg-type]


def test_accepted_ranges_keep_rendering_finite() -> None:
    # The documented reason for the bounds: the largest feature the leader can form after clamping
    # to the support, raised to the highest order, times the largest parameter, summed over all
    # terms, stays finite in float64 with a wide margin.
    feature = p.MAX_SUPPORT / p.MIN_FEATURE_SCALE
    worst = 3 * p.MAX_ORDER * p.MAX_PARAM_N * feature**p.MAX_ORDER
    assert math.isfinite(worst) and worst < 1e90


# --- rejection: one test per rule -----------------------------------------------------------------


def rejects(obj: Any, match: str, expected: type[Message] | None = None) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode(msgpack.packb(obj), expected)


def all_paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key/index path into a decoded message, containers and leaves alike."""
    if isinstance(obj, dict):
        items = list(obj.items())
    elif isinstance(obj, list):
        items = list(enumerate(obj))
    else:
        return []
    paths: list[tuple[Any, ...]] = []
    for key, value in items:
        paths.append(prefix + (key,))
        paths.extend(all_paths(value, prefix + (key,)))
    return paths


# Paths to every named field, nested ones included (rates_hz entries are data, not fields).
FIELD_PATHS = [
    (cls, path)
    for cls in MESSAGE_CLASSES
    for path in all_paths(wire(EXAMPLES[cls]))
    if not isinstance(path[-1], int) and not (path[0] == "rates_hz" and len(path) > 1)
]


def path_id(value: Any) -> str:
    return value.TYPE if isinstance(value, type) else ".".join(map(str, value))


@pytest.mark.parametrize(("cls", "path"), FIELD_PATHS, ids=path_id)
def test_missing_field(cls: type[Message], path: tuple[Any, ...]) -> None:
    name = re.escape(field_name(path))
    rejects(mutate(wire(EXAMPLES[cls]), path, DELETE), rf"^{name}: missing")


@pytest.mark.parametrize("cls", MESSAGE_CLASSES)
def test_extra_field(cls: type[Message]) -> None:
    rejects(mutate(wire(EXAMPLES[cls]), ("extra_n",), 1.0), r"^'extra_n': unknown field")


def test_extra_field_in_axis() -> None:
    obj = mutate(wire(EXAMPLES[ImpedanceMsg]), ("axes", 1, "gain"), 1.0)
    rejects(obj, r"^axes\[1\]\.'gain': unknown")


@pytest.mark.parametrize("version", [0, 2, -1, 1.0, True, "1", None, [1]])
def test_wrong_version(version: Any) -> None:
    rejects(mutate(wire(EXAMPLES[MotionMsg]), ("v",), version), r"^v: schema version")


@pytest.mark.parametrize("tag", ["teleport", "Motion", "", 1, None, ["motion"]])
def test_unknown_type_tag(tag: Any) -> None:
    rejects(mutate(wire(EXAMPLES[MotionMsg]), ("type",), tag), r"^type: unknown")


@pytest.mark.parametrize("cls", MESSAGE_CLASSES)
def test_type_mismatch_with_expected_type(cls: type[Message]) -> None:
    for other in MESSAGE_CLASSES:
        if other is not cls:
            match = rf"^type: got '{cls.TYPE}', expected '{other.TYPE}'"
            rejects(wire(EXAMPLES[cls]), match, other)


FLOAT_PATHS = [
    (MotionMsg, ("pos_m", 0)),
    (MotionMsg, ("vel_m_s", 2)),
    (MotionMsg, ("quat_wxyz", 1)),
    (MotionMsg, ("grip",)),
    (ForceMsg, ("force_n", 1)),
    (ImpedanceMsg, ("window_s",)),
    (ImpedanceMsg, ("increment_s",)),
    (ImpedanceMsg, ("reference_pos_m", 0)),
    (ImpedanceMsg, ("feature_scale", 2)),
    (ImpedanceMsg, ("axes", 0, "params", 5)),
    (ImpedanceMsg, ("axes", 2, "support_lo", 1)),
    (ImpedanceMsg, ("axes", 1, "support_hi", 0)),
    (ImpedanceMsg, ("axes", 0, "force_lo_n")),
    (ImpedanceMsg, ("axes", 0, "force_hi_n")),
    (ImpedanceMsg, ("axes", 2, "fit_rmse_n")),
    (StatusMsg, ("rates_hz", "ingest")),
]


def field_name(path: tuple[Any, ...]) -> str:
    """The name decode reports for ``path``: ``axes[0].params[5]``, ``rates_hz['ingest']``."""
    parts: list[str] = []
    for step in path:
        if isinstance(step, int):
            parts.append(f"[{step}]")
        elif parts == ["rates_hz"]:
            parts.append(f"[{step!r}]")
        else:
            parts.append(("." if parts else "") + step)
    return "".join(parts)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("cls", "path"), FLOAT_PATHS)
def test_non_finite(cls: type[Message], path: tuple[Any, ...], bad: float) -> None:
    name = re.escape(field_name(path))
    rejects(mutate(wire(EXAMPLES[cls]), path, bad), rf"^{name}: non-finite")


def test_non_finite_is_refused_at_construction_so_it_is_never_sent() -> None:
    with pytest.raises(ProtocolError, match=r"^force_n\[0\]: non-finite"):
        ForceMsg(seq=0, stamp_ns=0, force_n=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ProtocolError, match=r"^params\[2\]: non-finite"):
        dataclasses.replace(example_axis(1), params=[0.0, 0.0, math.inf])


OUT_OF_RANGE = [
    (MotionMsg, ("seq",), -1, "seq"),
    (MotionMsg, ("stamp_ns",), -1, "stamp_ns"),
    (MotionMsg, ("stamp_ns",), 2**63, "stamp_ns"),
    (MotionMsg, ("pos_m", 1), 10.5, r"pos_m\[1\]"),
    (MotionMsg, ("pos_m", 1), -10.5, r"pos_m\[1\]"),
    (MotionMsg, ("vel_m_s", 0), 101.0, r"vel_m_s\[0\]"),
    (MotionMsg, ("quat_wxyz",), [1.01, 0.0, 0.0, 0.0], "quat_wxyz"),
    (MotionMsg, ("quat_wxyz",), [0.5, 0.5, 0.5, 0.0], "quat_wxyz"),
    (MotionMsg, ("grip",), 1.5, "grip"),
    (MotionMsg, ("grip",), -0.1, "grip"),
    (ForceMsg, ("force_n", 2), 1000.5, r"force_n\[2\]"),
    (ImpedanceMsg, ("window_end_ns",), -5, "window_end_ns"),
    (ImpedanceMsg, ("window_s",), 0.0, "window_s"),
    (ImpedanceMsg, ("window_s",), 60.5, "window_s"),
    (ImpedanceMsg, ("increment_s",), -0.01, "increment_s"),
    (ImpedanceMsg, ("increment_s",), 61.0, "increment_s"),
    (ImpedanceMsg, ("reference_pos_m", 2), 11.0, r"reference_pos_m\[2\]"),
    (ImpedanceMsg, ("feature_scale", 0), 0.0, r"feature_scale\[0\]"),
    (ImpedanceMsg, ("feature_scale", 0), -1e-3, r"feature_scale\[0\]"),
    (ImpedanceMsg, ("feature_scale", 1), 1e7, r"feature_scale\[1\]"),
    (ImpedanceMsg, ("motion_def",), "velocity", "motion_def"),
    (ImpedanceMsg, ("axes", 0, "order"), 0, r"axes\[0\]\.order"),
    (ImpedanceMsg, ("axes", 0, "order"), 6, r"axes\[0\]\.order"),
    (ImpedanceMsg, ("axes", 2, "params", 0), 2e9, r"axes\[2\]\.params\[0\]"),
    (ImpedanceMsg, ("axes", 1, "support_lo", 0), -2e6, r"axes\[1\]\.support_lo\[0\]"),
    (ImpedanceMsg, ("axes", 1, "support_hi", 2), 2e6, r"axes\[1\]\.support_hi\[2\]"),
    (ImpedanceMsg, ("axes", 0, "force_hi_n"), 1001.0, r"axes\[0\]\.force_hi_n"),
    (ImpedanceMsg, ("axes", 0, "fit_rmse_n"), -0.1, r"axes\[0\]\.fit_rmse_n"),
    (StatusMsg, ("role",), "surgeon", "role"),
    (StatusMsg, ("state",), "happy", "state"),
    (StatusMsg, ("rates_hz", "ingest"), -1.0, r"rates_hz\['ingest'\]"),
    (StatusMsg, ("order_histogram", 3), -1, r"order_histogram\[3\]"),
    (StatusMsg, ("dropped",), -1, "dropped"),
    (StatusMsg, ("invalid",), -1, "invalid"),
]


@pytest.mark.parametrize(("cls", "path", "value", "name"), OUT_OF_RANGE)
def test_out_of_range(cls: type[Message], path: tuple[Any, ...], value: Any, name: str) -> None:
    rejects(mutate(wire(EXAMPLES[cls]), path, value), rf"^{name}")


def test_uint64_extremes_of_seq_are_accepted() -> None:
    for seq in (0, p.MAX_SEQ):
        assert decode(msgpack.packb(mutate(wire(EXAMPLES[ForceMsg]), ("seq",), seq))).seq == seq


WRONG_TYPES = [
    (MotionMsg, ("seq",), 1.0, "seq"),
    (MotionMsg, ("stamp_ns",), "now", "stamp_ns"),
    (MotionMsg, ("pos_m",), "abc", "pos_m"),
    (MotionMsg, ("pos_m",), {"x": 1.0}, "pos_m"),
    (MotionMsg, ("pos_m",), 0.0, "pos_m"),
    (MotionMsg, ("pos_m", 0), "0.1", r"pos_m\[0\]"),
    (MotionMsg, ("pos_m", 0), [0.1], r"pos_m\[0\]"),
    (MotionMsg, ("pos_m", 0), None, r"pos_m\[0\]"),
    (MotionMsg, ("grip",), "0.5", "grip"),
    (MotionMsg, ("clutch",), 1, "clutch"),
    (MotionMsg, ("held",), None, "held"),
    (ImpedanceMsg, ("motion_def",), 1, "motion_def"),
    (ImpedanceMsg, ("axes",), "xyz", "axes"),
    (ImpedanceMsg, ("axes",), {"x": 1}, "axes"),
    (ImpedanceMsg, ("axes", 0), [1, 2, 3], r"axes\[0\]"),
    (ImpedanceMsg, ("axes", 0, "order"), 2.0, r"axes\[0\]\.order"),
    (ImpedanceMsg, ("axes", 0, "params"), b"\x00" * 6, r"payload"),  # bin is never on the wire
    (StatusMsg, ("role",), 0, "role"),
    (StatusMsg, ("rates_hz",), [100.0], "rates_hz"),
    (StatusMsg, ("rates_hz",), {"": 1.0}, "rates_hz"),
    (StatusMsg, ("rates_hz",), {"x" * 65: 1.0}, "payload"),  # over the decoder's string limit
    (StatusMsg, ("rates_hz", "ingest"), "fast", r"rates_hz\['ingest'\]"),
    (StatusMsg, ("order_histogram", 0), 1.5, r"order_histogram\[0\]"),
]


@pytest.mark.parametrize(("cls", "path", "value", "name"), WRONG_TYPES)
def test_wrong_type(cls: type[Message], path: tuple[Any, ...], value: Any, name: str) -> None:
    rejects(mutate(wire(EXAMPLES[cls]), path, value), rf"^{name}")


BOOLS_AS_NUMBERS = [
    (MotionMsg, ("seq",), "seq"),
    (MotionMsg, ("stamp_ns",), "stamp_ns"),
    (MotionMsg, ("grip",), "grip"),
    (MotionMsg, ("pos_m", 2), r"pos_m\[2\]"),
    (ImpedanceMsg, ("window_end_ns",), "window_end_ns"),
    (ImpedanceMsg, ("window_s",), "window_s"),
    (ImpedanceMsg, ("axes", 1, "order"), r"axes\[1\]\.order"),
    (StatusMsg, ("order_histogram", 0), r"order_histogram\[0\]"),
    (StatusMsg, ("dropped",), "dropped"),
    (StatusMsg, ("invalid",), "invalid"),
]


@pytest.mark.parametrize(("cls", "path", "name"), BOOLS_AS_NUMBERS)
def test_bool_is_not_a_number(cls: type[Message], path: tuple[Any, ...], name: str) -> None:
    match = rf"^{name}: expected an? (integer|number), got bool"
    rejects(mutate(wire(EXAMPLES[cls]), path, True), match)


WRONG_LENGTHS = [
    (MotionMsg, "pos_m", [0.0, 0.0]),
    (MotionMsg, "pos_m", [0.0, 0.0, 0.0, 0.0]),
    (MotionMsg, "vel_m_s", []),
    (MotionMsg, "quat_wxyz", [1.0, 0.0, 0.0]),
    (ForceMsg, "force_n", [0.0] * 6),
    (ImpedanceMsg, "reference_pos_m", [0.0]),
    (ImpedanceMsg, "feature_scale", [1.0, 1.0]),
    (StatusMsg, "order_histogram", [0, 0, 0, 0]),
    (StatusMsg, "order_histogram", [0] * 6),
]


@pytest.mark.parametrize(("cls", "name", "value"), WRONG_LENGTHS)
def test_wrong_length(cls: type[Message], name: str, value: list[Any]) -> None:
    rejects(mutate(wire(EXAMPLES[cls]), (name,), value), rf"^{name}: expected \d+ elements")


@pytest.mark.parametrize("count", [0, 2, 4])
def test_wrong_number_of_axes(count: int) -> None:
    obj = wire(EXAMPLES[ImpedanceMsg])
    axes = (obj["axes"] * 2)[:count]
    rejects(mutate(obj, ("axes",), axes), r"^axes: expected 3 elements")


@pytest.mark.parametrize("name", ["support_lo", "support_hi"])
def test_wrong_support_length(name: str) -> None:
    obj = mutate(wire(EXAMPLES[ImpedanceMsg]), ("axes", 1, name), [0.0, 0.0])
    rejects(obj, rf"^axes\[1\]\.{name}: expected 3 elements")


@pytest.mark.parametrize(("order", "n_params"), [(1, 6), (2, 3), (3, 6), (5, 14), (2, 0)])
def test_order_and_params_length_must_agree(order: int, n_params: int) -> None:
    obj = mutate(wire(EXAMPLES[ImpedanceMsg]), ("axes", 0, "order"), order)
    obj = mutate(obj, ("axes", 0, "params"), [1.0] * n_params)
    rejects(obj, rf"^axes\[0\]\.params: expected {3 * order} elements, got {n_params}")


def test_support_lo_above_hi() -> None:
    obj = mutate(wire(EXAMPLES[ImpedanceMsg]), ("axes", 2, "support_lo", 1), 0.5)
    obj = mutate(obj, ("axes", 2, "support_hi", 1), 0.1)
    rejects(obj, r"^axes\[2\]\.support_lo\[1\]: 0\.5 > support_hi\[1\] 0\.1")


def test_force_lo_above_hi() -> None:
    obj = mutate(wire(EXAMPLES[ImpedanceMsg]), ("axes", 0, "force_lo_n"), 3.0)
    rejects(obj, r"^axes\[0\]\.force_lo_n: 3\.0 > force_hi_n 2\.0")


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        (("support_lo", 0), 0.001, r"support_lo\[0\]/support_hi\[0\]: .* does not contain 0"),
        (("support_hi", 2), -0.1, r"support_lo\[2\]/support_hi\[2\]: .* does not contain 0"),
        (("force_hi_n",), -0.1, r"force_lo_n/force_hi_n: .* does not contain 0"),
    ],
)
def test_ranges_must_contain_zero(path: tuple[Any, ...], value: float, match: str) -> None:
    # A clamp into a range without 0 would render force at rest: the kick-back the model's
    # missing intercept exists to prevent.
    obj = mutate(wire(EXAMPLES[ImpedanceMsg]), ("axes", 1, *path), value)
    rejects(obj, rf"^axes\[1\]\.{match}")


def test_too_many_rates() -> None:
    rates = {f"r{i}": 1.0 for i in range(p.MAX_RATES + 1)}
    rejects(mutate(wire(EXAMPLES[StatusMsg]), ("rates_hz",), rates), r"^rates_hz: 17 entries")


HOSTILE_PAYLOADS = {
    "empty": b"",
    "reserved byte": b"\xc1",
    "truncated array": b"\x92\x01",
    "trailing bytes": b"\x01\x02",
    "deep nesting": b"\x91" * 60_000 + b"\x00",
    "deep map nesting": b"\x81\xa1a" * 20_000 + b"\x00",
    "huge array header": b"\xdd\xff\xff\xff\xff",
    "huge map header": b"\xdf\xff\xff\xff\xff",
    "huge str header": b"\xdb\xff\xff\xff\xff",
    "huge bin header": b"\xc6\xff\xff\xff\xff",
    "huge ext header": b"\xc9\xff\xff\xff\xff\x01",
    "oversized payload": b"\xc0" * (p.MAX_MESSAGE_BYTES + 1),
    "invalid utf-8": b"\xa2\xff\xfe",
    "int map key": msgpack.packb({1: 2}),
    "list map key": b"\x81\x91\x01\x01",
    "ext value": msgpack.packb({"v": msgpack.ExtType(5, b"x")}),
    "timestamp": msgpack.packb(msgpack.Timestamp(1, 0)),
    "array": msgpack.packb([1, 2]),
    "int": msgpack.packb(1),
    "string": msgpack.packb("motion"),
    "nil": msgpack.packb(None),
    "bin keys": msgpack.packb({b"v": 1, b"type": b"force"}, use_bin_type=True),
}


@pytest.mark.parametrize("data", HOSTILE_PAYLOADS.values(), ids=HOSTILE_PAYLOADS.keys())
def test_hostile_payloads(data: bytes) -> None:
    with pytest.raises(ProtocolError, match=r"^(payload|message|v):"):
        decode(data)


@pytest.mark.parametrize("data", ["motion", None, 42, [1, 2]])
def test_non_bytes_payload(data: Any) -> None:
    with pytest.raises(ProtocolError, match=r"^payload: expected bytes"):
        decode(data)


def test_bytearray_and_memoryview_payloads_decode() -> None:
    data = encode(EXAMPLES[ForceMsg])
    assert decode(bytearray(data)) == decode(memoryview(data)) == EXAMPLES[ForceMsg]


# --- fuzzing: only ProtocolError, and anything returned is finite ---------------------------------


def decode_or_reject(data: bytes) -> None:
    """Decode with every expected type; any outcome but ProtocolError or a valid message fails."""
    for expected in (None, *MESSAGE_CLASSES):
        try:
            msg = decode(data, expected)
        except ProtocolError:
            continue
        assert isinstance(msg, expected or Message)
        assert_all_finite(msg)
        assert decode(encode(msg)) == msg


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=512))
def test_fuzz_random_bytes(data: bytes) -> None:
    decode_or_reject(data)


@settings(max_examples=150, deadline=None)
@given(
    data=st.binary(max_size=64),
    prefix=st.sampled_from([b"\x8b\xa1v\x01", b"\x84\xa1v\x01\xa4type"]),  # map, "v": 1
)
def test_fuzz_random_bytes_after_a_plausible_header(data: bytes, prefix: bytes) -> None:
    decode_or_reject(prefix + data)


@pytest.mark.parametrize("cls", MESSAGE_CLASSES)
def test_every_prefix_of_a_valid_message_is_rejected(cls: type[Message]) -> None:
    data = encode(EXAMPLES[cls])
    for end in range(len(data)):
        with pytest.raises(ProtocolError):
            decode(data[:end])


@FAST
@given(msg=any_msgs, data=st.data())
def test_fuzz_truncated_random_messages(msg: Message, data: st.DataObject) -> None:
    encoded = encode(msg)
    end = data.draw(st.integers(0, len(encoded) - 1))
    with pytest.raises(ProtocolError):
        decode(encoded[:end])


@settings(max_examples=1000, deadline=None)
@given(msg=any_msgs, data=st.data())
def test_fuzz_one_mutated_field(msg: Message, data: st.DataObject) -> None:
    obj = wire(msg)
    path = data.draw(st.sampled_from(all_paths(obj)))
    value = data.draw(st.one_of(st.just(DELETE), wire_values))
    decode_or_reject(msgpack.packb(mutate(obj, path, value)))


@settings(max_examples=500, deadline=None)
@given(msg=any_msgs, data=st.data())
def test_fuzz_flipped_bytes(msg: Message, data: st.DataObject) -> None:
    encoded = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(encoded) - 1))
        encoded[i] = data.draw(st.integers(0, 255))
    decode_or_reject(bytes(encoded))


# --- sequence filter ------------------------------------------------------------------------------


def force_bytes(seq: int) -> bytes:
    return encode(ForceMsg(seq=seq, stamp_ns=seq, force_n=(0.0, 0.0, 1.0)))


def test_filter_accepts_increasing_and_drops_replay_and_reordering() -> None:
    f = SequenceFilter()
    received = [f.receive(force_bytes(s), ForceMsg) for s in (0, 1, 2, 2, 1, 5, 4, 6)]
    assert [m.seq if m else None for m in received] == [0, 1, 2, None, None, 5, None, 6]
    assert (f.accepted, f.dropped_out_of_order, f.invalid) == (5, 3, 0)
    assert f.last_seq == 6


def test_filter_counts_invalid_without_moving_last_seq() -> None:
    f = SequenceFilter()
    assert f.receive(force_bytes(3), ForceMsg) is not None
    assert f.receive(b"\xc1", ForceMsg) is None
    assert f.receive(encode(EXAMPLES[MotionMsg]), ForceMsg) is None  # right bytes, wrong key
    assert (f.accepted, f.dropped_out_of_order, f.invalid) == (1, 0, 2)
    assert f.last_error is not None and f.last_error.startswith("type:")
    assert f.last_seq == 3
    assert f.receive(force_bytes(4), ForceMsg) is not None


def test_filter_reset_accepts_a_restarted_sender() -> None:
    f = SequenceFilter()
    f.receive(force_bytes(100), ForceMsg)
    assert f.receive(force_bytes(0), ForceMsg) is None
    f.reset()
    assert f.receive(force_bytes(0), ForceMsg) is not None
    assert (f.accepted, f.dropped_out_of_order) == (2, 1)


def force_at(seq: int, stamp_ns: int) -> bytes:
    return encode(ForceMsg(seq=seq, stamp_ns=stamp_ns, force_n=(0.0, 0.0, 1.0)))


def test_filter_takes_a_restarted_sender_only_when_asked_and_only_with_newer_stamps() -> None:
    f = SequenceFilter()
    assert f.receive(force_at(500, 10_000), ForceMsg) is not None
    assert f.receive(force_at(0, 20_000), ForceMsg) is None  # not asked: dropped, as before
    # A replay of older messages carries older stamps: refused even when asked.
    assert f.receive(force_at(3, 9_000), ForceMsg, accept_restart=True) is None
    assert f.receive(force_at(500, 10_000), ForceMsg, accept_restart=True) is None  # a repeat
    # A sender counting again from 0, with newer stamps, is taken once asked.
    assert f.receive(force_at(1, 30_000), ForceMsg, accept_restart=True).seq == 1
    assert f.receive(force_at(0, 29_000), ForceMsg) is None  # and the order holds from there
    assert f.receive(force_at(2, 31_000), ForceMsg).seq == 2
    assert (f.accepted, f.dropped_out_of_order, f.restarts) == (3, 4, 1)


def test_filter_reset_counts_a_restart_only_after_something_was_accepted() -> None:
    f = SequenceFilter()
    f.reset()  # a token seen before any message: nothing to forget
    assert f.restarts == 0
    f.receive(force_bytes(7), ForceMsg)
    f.reset()
    assert f.restarts == 1 and f.last_seq is None and f.last_stamp_ns is None


@FAST
@given(sent=st.lists(st.integers(0, 50), max_size=40))
def test_filter_output_is_the_strictly_increasing_records(sent: list[int]) -> None:
    f = SequenceFilter()
    out = [m.seq for s in sent if (m := f.receive(force_bytes(s), ForceMsg)) is not None]
    expected, best = [], -1
    for s in sent:
        if s > best:
            expected.append(s)
            best = s
    assert out == expected
    assert f.accepted + f.dropped_out_of_order == len(sent) and f.invalid == 0


# --- the worked example in docs/protocol.md is what this code produces ----------------------------


def test_docs_worked_example_matches_encoder() -> None:
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    section = text.split("## Worked example", 1)[1]
    snippet = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    dump = re.search(r"```text\n(.*?)```", section, re.S).group(1)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(snippet, {})
    assert out.getvalue().split() == dump.split()


def test_docs_rendering_constants_are_the_reference_leaders() -> None:
    """§6b gives a client the leader's own constants; they must be the code's defaults."""
    from shared.motion import MotionConfig
    from shared.nima import RenderConfig

    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    section = text.split("### 6b.", 1)[1].split("## Worked example", 1)[0]
    r = RenderConfig()
    for phrase in (f"‖f‖ ≤ {r.max_force_n:g} N", f"{r.max_rise_n_s:g} N/s · Δt", f"{r.max_fall_n_s:g} N/s · Δt",
                   f"(age − {r.stale_s:g} s) / {r.fade_s:g} s", f"over {r.blend_s * 1e3:g} ms",
                   f"f_c = {MotionConfig().diff_cutoff_hz:g} Hz",
                   f"(‖v‖ − {r.velocity_gate_on_m_s * 1e3:g} mm/s) / ({(r.velocity_gate_full_m_s - r.velocity_gate_on_m_s) * 1e3:g} mm/s)"):
        assert phrase in section, phrase
    assert r.gate.value == "presence" and "presence gate (the default)" in section
