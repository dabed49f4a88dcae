"""Wire schema: round trips, one rejection test per validation rule, fuzzing, sequence filtering.

The receiver sits in front of a haptic device and a robot, so the property that matters most is
the fuzz one: whatever bytes arrive, decode either returns a valid, all-finite message or raises
ProtocolError — never another exception.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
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
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from shared import protocol as p
from shared.protocol import (
    MAX_SEQ,
    MAX_SEQ_RATE_HZ,
    SEQ_SLACK,
    STAMP_SLACK_S,
    AxisModel,
    ForceMsg,
    ImpedanceMsg,
    MemoryAxis,
    MemoryLaw,
    Message,
    MotionMsg,
    ProtocolError,
    SequenceFilter,
    StatusMsg,
    decode,
    encode,
)
from tests.wire_tools import element, repack, tamper, wire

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
@st.composite
def impedance_msgs(draw: st.DrawFn) -> ImpedanceMsg:
    stamp_ns = draw(stamps)
    return draw(impedance_bodies(stamp_ns=st.just(stamp_ns), window_end_ns=st.integers(0, stamp_ns)))


impedance_bodies = functools.partial(
    st.builds,
    ImpedanceMsg,
    seq=seqs,
    window_s=reals(1e-6, p.MAX_WINDOW_S),  # (far smaller ones round to a float32 0, which is refused)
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
any_msgs = st.one_of(motion_msgs, impedance_msgs(), force_msgs, status_msgs)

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


LAW = MemoryLaw(
    anchor_m=(0.01, 0.02, 0.03),
    in_contact=True,
    normal_axis=2,
    normal_sign=1.0,
    contact_n=0.15,
    place_m=0.005,
    axes=tuple(
        MemoryAxis(first_knot_m=-0.001 * (i + 1), knot_spacing_m=0.0005, force_n=[0.1 * k for k in range(i + 2)],
                   damping_n_s_m=[2.0] * (i + 2), force_lo_n=-0.5, force_hi_n=2.0, coupling_n_m2=(0.0, 0.0, -10.0),
                   cross_n_m=(0.0, 1.0, 0.0), max_stiffness_n_m=300.0)
        for i in range(3)
    ),
)
WITH_LAW = dataclasses.replace(EXAMPLES[ImpedanceMsg], motion_def="contact_onset", memory=LAW)


def rejects(data: Any, match: str, expected: type[Message] | None = None) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode(data if isinstance(data, bytes) else repack(data), expected)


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


def test_a_law_round_trips() -> None:
    assert decode(encode(WITH_LAW)) == WITH_LAW
    assert len(wire(WITH_LAW)) == len(p.HEADER) + len(p.IMPEDANCE_ELEMENTS) + 1


@pytest.mark.parametrize("msg", [*EXAMPLES.values(), WITH_LAW], ids=lambda m: m.TYPE)
def test_wire_array_has_header_and_exactly_the_elements(msg: Message) -> None:
    obj = wire(msg)
    assert obj[:4] == [p.SCHEMA_VERSION, p.TYPE_CODES[msg.TYPE], msg.seq, msg.stamp_ns]
    extra = 1 if getattr(msg, "memory", None) is not None else 0
    assert len(obj) == len(p.HEADER) + len(p.ELEMENTS[msg.TYPE]) + extra


def test_floats_travel_as_float32_blocks_even_when_given_as_ints() -> None:
    data = encode(ForceMsg(seq=0, stamp_ns=0, force_n=[1, 2, 3]))
    assert wire(decode(data))[4] == struct.pack("<3f", 1.0, 2.0, 3.0)
    assert data == encode(ForceMsg(seq=0, stamp_ns=0, force_n=[1.0, 2.0, 3.0]))


def test_a_message_holds_its_wire_precision_and_ranges_round_outward() -> None:
    axis = example_axis(1)
    msg = dataclasses.replace(axis, params=(0.1, 0.2, 0.3), support_lo=(-0.001, -0.01, -0.3), support_hi=(0.001, 0.01, 0.3),
                              force_lo_n=-0.3, force_hi_n=0.7, fit_rmse_n=0.01)
    assert msg.params == tuple(float(np.float32(x)) for x in (0.1, 0.2, 0.3))
    for wire_value, true_value in zip(msg.support_lo + (msg.force_lo_n,), (-0.001, -0.01, -0.3, -0.3)):
        assert wire_value <= true_value and wire_value == float(np.float16(wire_value))
    for wire_value, true_value in zip(msg.support_hi + (msg.force_hi_n,), (0.001, 0.01, 0.3, 0.7)):
        assert wire_value >= true_value and wire_value == float(np.float16(wire_value))
    assert msg.force_hi_n - 0.7 < 0.7 * 2**-10  # one float16 step at most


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


def test_ints_and_float64_are_accepted_as_rates() -> None:
    obj = wire(EXAMPLES[StatusMsg])
    obj[element(StatusMsg, "rates_hz")] = {"identify": 100, "ingest": 2000.0}
    assert decode(msgpack.packb(obj, use_bin_type=True), StatusMsg).rates_hz == {"identify": 100.0, "ingest": 2000.0}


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
        encode({"v": 2})  # type: ignore[arg-type]


def test_decode_refuses_a_non_message_expected_type() -> None:
    with pytest.raises(TypeError):
        decode(encode(EXAMPLES[ForceMsg]), AxisModel)  # type: ignore[arg-type]


def test_accepted_ranges_keep_rendering_finite() -> None:
    # The documented reason for the bounds: the largest feature the leader can form after clamping
    # to the support, raised to the highest order, times the largest parameter, summed over all
    # terms, stays finite in float64 with a wide margin.
    feature = p.MAX_SUPPORT / float(np.float32(p.MIN_FEATURE_SCALE))
    worst = 3 * p.MAX_ORDER * p.MAX_PARAM_N * feature**p.MAX_ORDER
    assert math.isfinite(worst) and worst < 1e90


def test_the_largest_valid_message_fits_the_decoder_limits() -> None:
    big = dataclasses.replace(
        WITH_LAW, axes=(example_axis(5),) * 3,
        memory=dataclasses.replace(LAW, axes=tuple(dataclasses.replace(a, force_n=[0.0] * p.MAX_KNOTS,
                                                                       damping_n_s_m=[0.0] * p.MAX_KNOTS) for a in LAW.axes)))
    data = encode(big)
    assert decode(data) == big and len(data) < p.MAX_MESSAGE_BYTES // 2
    assert len(encode(dataclasses.replace(EXAMPLES[ImpedanceMsg], seq=2**32 - 1, axes=(example_axis(5),) * 3))) <= 300


# --- rejection: one test per rule -----------------------------------------------------------------


def test_a_version_1_map_is_refused_with_one_clear_line() -> None:
    v1 = {"v": 1, "type": "force", "seq": 1, "stamp_ns": 2, "force_n": [0.0, 0.0, 1.0]}
    with pytest.raises(ProtocolError, match=r"^v: schema version 1 \(a msgpack map\) is not 2; .* upgraded$"):
        decode(msgpack.packb(v1))


@pytest.mark.parametrize("msg", [*EXAMPLES.values(), WITH_LAW], ids=lambda m: m.TYPE)
def test_missing_and_extra_elements(msg: Message) -> None:
    obj = wire(msg)
    shorter = obj[:-1] if msg is not WITH_LAW else obj[:-2]  # without its law the message is one element short
    rejects(shorter, r"^message: a '\w+' message has [\d or]+ elements, got")
    longer = obj + [0] * (2 if msg is EXAMPLES[ImpedanceMsg] else 1)  # one more would be taken for a law
    rejects(longer, r"^message: a '\w+' message has [\d or]+ elements, got")


@pytest.mark.parametrize("drop", [0, 1, 6])
def test_a_law_with_missing_or_extra_elements(drop: int) -> None:
    obj = wire(WITH_LAW)
    law = obj[-1]
    obj[-1] = law[:drop] if drop < 6 else law + [1]
    rejects(obj, r"^memory: expected 6 elements")


@pytest.mark.parametrize("version", [0, 3, -1, 2.0, True, "2", None, [2]])
def test_wrong_version(version: Any) -> None:
    obj = wire(EXAMPLES[MotionMsg])
    obj[0] = version
    rejects(obj, r"^v: schema version")


@pytest.mark.parametrize("code", [0, 5, -1, "motion", None, 1.0, True, [1]])
def test_unknown_type_code(code: Any) -> None:
    obj = wire(EXAMPLES[MotionMsg])
    obj[1] = code
    rejects(obj, r"^type: unknown")


@pytest.mark.parametrize("cls", MESSAGE_CLASSES)
def test_type_mismatch_with_expected_type(cls: type[Message]) -> None:
    for other in MESSAGE_CLASSES:
        if other is not cls:
            rejects(wire(EXAMPLES[cls]), rf"^type: got '{cls.TYPE}', expected '{other.TYPE}'", other)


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
    (ImpedanceMsg, ("axes", 2, "params", 14)),
    (ImpedanceMsg, ("axes", 2, "support_lo", 1)),
    (ImpedanceMsg, ("axes", 1, "support_hi", 0)),
    (ImpedanceMsg, ("axes", 0, "force_lo_n")),
    (ImpedanceMsg, ("axes", 0, "force_hi_n")),
    (ImpedanceMsg, ("axes", 2, "fit_rmse_n")),
    (ImpedanceMsg, ("memory", "anchor_m", 2)),
    (ImpedanceMsg, ("memory", "contact_n")),
    (ImpedanceMsg, ("memory", "place_m")),
    (ImpedanceMsg, ("memory", "axes", 0, "first_knot_m")),
    (ImpedanceMsg, ("memory", "axes", 1, "knot_spacing_m")),
    (ImpedanceMsg, ("memory", "axes", 2, "max_stiffness_n_m")),
    (ImpedanceMsg, ("memory", "axes", 1, "coupling_n_m2", 2)),
    (ImpedanceMsg, ("memory", "axes", 2, "cross_n_m", 0)),
    (ImpedanceMsg, ("memory", "axes", 2, "force_n", 3)),
    (ImpedanceMsg, ("memory", "axes", 1, "force_lo_n")),
    (ImpedanceMsg, ("memory", "axes", 0, "force_hi_n")),
    (ImpedanceMsg, ("memory", "axes", 2, "damping_n_s_m", 3)),
]


def example_for(cls: type[Message], path: tuple[Any, ...]) -> Message:
    return WITH_LAW if path[0] == "memory" else EXAMPLES[cls]


def field_name(path: tuple[Any, ...]) -> str:
    """The name decode reports for ``path``: ``axes[0].params[5]``, ``memory.axes[1].force_n[3]``."""
    parts: list[str] = []
    for step in path:
        parts.append(f"[{step}]" if isinstance(step, int) else ("." if parts else "") + step)
    return "".join(parts)


def path_id(value: Any) -> str:
    return value.TYPE if isinstance(value, type) else ".".join(map(str, value))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("cls", "path"), FLOAT_PATHS, ids=path_id)
def test_non_finite(cls: type[Message], path: tuple[Any, ...], bad: float) -> None:
    name = re.escape(field_name(path))
    rejects(tamper(example_for(cls, path), path, bad), rf"^{name}: non-finite")


BLOCKS = {MotionMsg: (("kinematics", "<f4"),), ForceMsg: (("force_n", "<f4"),),
          ImpedanceMsg: (("model_f32", "<f4"), ("model_f16", "<f2"))}
LAW_BLOCKS = (("law_f32", "<f4"), ("law_f16", "<f2"))


def test_every_float_of_every_block_is_checked() -> None:
    """A NaN anywhere in any block is refused: the paths above sample the fields, this covers every float."""
    for msg in (EXAMPLES[MotionMsg], EXAMPLES[ForceMsg], WITH_LAW):
        obj = wire(msg)
        places = [(obj, element(type(msg), name), dtype) for name, dtype in BLOCKS[type(msg)]]
        if getattr(msg, "memory", None) is not None:
            places += [(obj[-1], p.MEMORY_ELEMENTS.index(name), dtype) for name, dtype in LAW_BLOCKS]
        for parent, index, dtype in places:
            raw = parent[index]
            values = np.frombuffer(raw, dtype=dtype)
            assert len(values) > 0
            for k in range(len(values)):
                bad = values.copy()
                bad[k] = np.nan
                parent[index] = bad.tobytes()
                with pytest.raises(ProtocolError, match="non-finite"):
                    decode(repack(obj))
            parent[index] = raw


def test_non_finite_is_refused_at_construction_so_it_is_never_sent() -> None:
    with pytest.raises(ProtocolError, match=r"^force_n\[0\]: non-finite"):
        ForceMsg(seq=0, stamp_ns=0, force_n=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ProtocolError, match=r"^params\[2\]: non-finite"):
        dataclasses.replace(example_axis(1), params=[0.0, 0.0, math.inf])


BLOCK_OUT_OF_RANGE = [
    (MotionMsg, ("pos_m", 1), 10.5, r"pos_m\[1\]"),
    (MotionMsg, ("pos_m", 1), -10.5, r"pos_m\[1\]"),
    (MotionMsg, ("vel_m_s", 0), 101.0, r"vel_m_s\[0\]"),
    (MotionMsg, ("quat_wxyz", 0), 1.01, r"quat_wxyz\[0\]"),
    (MotionMsg, ("quat_wxyz", 0), 0.5, "quat_wxyz: norm"),
    (MotionMsg, ("grip",), 1.5, "grip"),
    (MotionMsg, ("grip",), -0.1, "grip"),
    (ForceMsg, ("force_n", 2), 1000.5, r"force_n\[2\]"),
    (ImpedanceMsg, ("window_s",), 0.0, "window_s"),
    (ImpedanceMsg, ("window_s",), 60.5, "window_s"),
    (ImpedanceMsg, ("increment_s",), -0.01, "increment_s"),
    (ImpedanceMsg, ("increment_s",), 61.0, "increment_s"),
    (ImpedanceMsg, ("reference_pos_m", 2), 11.0, r"reference_pos_m\[2\]"),
    (ImpedanceMsg, ("feature_scale", 0), 0.0, r"feature_scale\[0\]"),
    (ImpedanceMsg, ("feature_scale", 0), -1e-3, r"feature_scale\[0\]"),
    (ImpedanceMsg, ("feature_scale", 1), 1e7, r"feature_scale\[1\]"),
    (ImpedanceMsg, ("axes", 2, "params", 0), 2e9, r"axes\[2\]\.params\[0\]"),
    (ImpedanceMsg, ("axes", 0, "force_hi_n"), 1001.0, r"axes\[0\]\.force_hi_n"),
    (ImpedanceMsg, ("axes", 0, "fit_rmse_n"), -0.1, r"axes\[0\]\.fit_rmse_n"),
    (ImpedanceMsg, ("memory", "anchor_m", 0), 12.0, r"memory\.anchor_m\[0\]"),
    (ImpedanceMsg, ("memory", "contact_n"), 0.0, r"memory\.contact_n"),
    (ImpedanceMsg, ("memory", "place_m"), 2.0, r"memory\.place_m"),
    (ImpedanceMsg, ("memory", "axes", 1, "knot_spacing_m"), 0.0, r"memory\.axes\[1\]\.knot_spacing_m"),
    (ImpedanceMsg, ("memory", "axes", 0, "damping_n_s_m", 1), -1.0, r"memory\.axes\[0\]\.damping_n_s_m\[1\]"),
    (ImpedanceMsg, ("memory", "axes", 2, "max_stiffness_n_m"), 2e6, r"memory\.axes\[2\]\.max_stiffness_n_m"),
]


@pytest.mark.parametrize(("cls", "path", "value", "name"), BLOCK_OUT_OF_RANGE, ids=lambda v: path_id(v) if isinstance(v, tuple) else None)
def test_out_of_range_in_a_block(cls: type[Message], path: tuple[Any, ...], value: float, name: str) -> None:
    rejects(tamper(example_for(cls, path), path, value), rf"^{name}")


def test_supports_beyond_float16_are_refused_when_built() -> None:
    with pytest.raises(ProtocolError, match=r"^support_lo\[0\]: -100000.0 outside"):
        dataclasses.replace(example_axis(1), support_lo=(-1e5, 0.0, 0.0))


# (element name, value, error) for the elements outside the blocks.
ELEMENT_ERRORS = [
    (MotionMsg, "seq", -1, "seq"),
    (MotionMsg, "seq", 1.0, "seq"),
    (MotionMsg, "seq", True, "seq: expected an integer, got bool"),
    (MotionMsg, "stamp_ns", -1, "stamp_ns"),
    (MotionMsg, "stamp_ns", 2**63, "stamp_ns"),
    (MotionMsg, "stamp_ns", "now", "stamp_ns"),
    (MotionMsg, "kinematics", [0.0] * 11, "kinematics: expected bin"),
    (MotionMsg, "kinematics", b"\x00" * 40, r"kinematics: expected 44 bytes"),
    (MotionMsg, "clutch", 1, "clutch"),
    (MotionMsg, "held", None, "held"),
    (ForceMsg, "force_n", b"\x00" * 24, r"force_n: expected 12 bytes"),
    (ForceMsg, "force_n", "abc", "force_n: expected bin"),
    (ImpedanceMsg, "window_age_ns", -5, "window_age_ns"),
    (ImpedanceMsg, "window_age_ns", 2 * 10**18, "window_age_ns"),  # a window older than the epoch
    (ImpedanceMsg, "window_age_ns", True, "window_age_ns: expected an integer, got bool"),
    (ImpedanceMsg, "motion_def", 2, "motion_def"),
    (ImpedanceMsg, "motion_def", "increment", "motion_def"),
    (ImpedanceMsg, "motion_def", False, "motion_def"),
    (ImpedanceMsg, "orders", [2, 1], r"orders: expected 3 elements"),
    (ImpedanceMsg, "orders", [2, 1, 5, 1], r"orders: expected 3 elements"),
    (ImpedanceMsg, "orders", [0, 1, 5], r"orders\[0\]: 0 outside"),
    (ImpedanceMsg, "orders", [2, 6, 5], r"orders\[1\]: 6 outside"),
    (ImpedanceMsg, "orders", [2, 1.0, 5], r"orders\[1\]: expected an integer"),
    (ImpedanceMsg, "orders", [2, True, 5], r"orders\[1\]: expected an integer, got bool"),
    (ImpedanceMsg, "orders", [2, 1, 4], r"model_f32: expected \d+ bytes \(\d+ f32 for orders \[2, 1, 4\]\)"),
    (ImpedanceMsg, "orders", "xyz", "orders"),
    (ImpedanceMsg, "model_f32", b"", r"model_f32: expected \d+ bytes"),
    (ImpedanceMsg, "model_f16", b"\x00" * 56, r"model_f16: expected 54 bytes"),
    (ImpedanceMsg, "model_f16", [0.0] * 3, "model_f16: expected bin"),
    (StatusMsg, "role", "surgeon", "role"),
    (StatusMsg, "role", 0, "role"),
    (StatusMsg, "state", "happy", "state"),
    (StatusMsg, "rates_hz", [100.0], "rates_hz"),
    (StatusMsg, "rates_hz", {"": 1.0}, "rates_hz"),
    (StatusMsg, "rates_hz", {"x" * 65: 1.0}, "payload"),  # over the decoder's string limit
    (StatusMsg, "rates_hz", {"ingest": "fast"}, r"rates_hz\['ingest'\]"),
    (StatusMsg, "rates_hz", {"ingest": -1.0}, r"rates_hz\['ingest'\]"),
    (StatusMsg, "rates_hz", {"ingest": True}, r"rates_hz\['ingest'\]: expected a number, got bool"),
    (StatusMsg, "rates_hz", {f"r{i}": 1.0 for i in range(p.MAX_RATES + 1)}, "payload"),  # over the map limit
    (StatusMsg, "order_histogram", [0, 0, 0, 0], r"order_histogram: expected 5 elements"),
    (StatusMsg, "order_histogram", [0] * 6, r"order_histogram: expected 5 elements"),
    (StatusMsg, "order_histogram", [0, 0, 0, -1, 0], r"order_histogram\[3\]"),
    (StatusMsg, "order_histogram", [1.5, 0, 0, 0, 0], r"order_histogram\[0\]"),
    (StatusMsg, "order_histogram", [True, 0, 0, 0, 0], r"order_histogram\[0\]: expected an integer, got bool"),
    (StatusMsg, "dropped", -1, "dropped"),
    (StatusMsg, "invalid", True, "invalid: expected an integer, got bool"),
]


@pytest.mark.parametrize(("cls", "name", "value", "match"), ELEMENT_ERRORS,
                         ids=[f"{c.TYPE}.{n}-{i}" for i, (c, n, _, _) in enumerate(ELEMENT_ERRORS)])
def test_a_wrong_element(cls: type[Message], name: str, value: Any, match: str) -> None:
    obj = wire(EXAMPLES[cls])
    obj[element(cls, name)] = value
    rejects(obj, rf"^{match}")


LAW_ERRORS = [
    ("in_contact", 1, r"memory\.in_contact"),
    ("normal_axis", 3, r"memory\.normal_axis"),
    ("normal_axis", True, r"memory\.normal_axis"),
    ("normal_sign", 0, r"memory\.normal_sign: 0\.0 is not -1 or 1"),
    ("normal_sign", 1.0, r"memory\.normal_sign: expected an integer"),
    ("knots", [2, 3], r"memory\.knots: expected 3 elements"),
    ("knots", [1, 3, 4], r"memory\.knots\[0\]: 1 outside"),
    ("knots", [2, 3, 65], r"memory\.knots\[2\]: 65 outside"),
    ("knots", [2, 3, 5], r"memory\.law_f32: expected \d+ bytes"),
    ("law_f32", [0.0], r"memory\.law_f32: expected bin"),
    ("law_f16", b"\x00" * 3, r"memory\.law_f16: expected \d+ bytes"),
]


@pytest.mark.parametrize(("name", "value", "match"), LAW_ERRORS)
def test_a_wrong_element_of_the_law(name: str, value: Any, match: str) -> None:
    obj = wire(WITH_LAW)
    obj[-1][p.MEMORY_ELEMENTS.index(name)] = value
    rejects(obj, rf"^{match}")


def test_a_law_needs_the_contact_onset_definition() -> None:
    obj = wire(WITH_LAW)
    obj[element(ImpedanceMsg, "motion_def")] = 0
    rejects(obj, r"^memory: a long-memory law needs motion_def 'contact_onset'")


def test_a_window_cannot_end_after_its_message_was_stamped() -> None:
    with pytest.raises(ProtocolError, match=r"^window_end_ns: .* outside \[0, 5\]"):
        dataclasses.replace(EXAMPLES[ImpedanceMsg], stamp_ns=5, window_end_ns=6)


def test_uint64_extremes_of_seq_are_accepted() -> None:
    for seq in (0, p.MAX_SEQ):
        obj = wire(EXAMPLES[ForceMsg])
        obj[2] = seq
        assert decode(repack(obj)).seq == seq


def test_support_lo_above_hi() -> None:
    data = tamper(EXAMPLES[ImpedanceMsg], ("axes", 2, "support_lo", 1), 0.5, (("axes", 2, "support_hi", 1), 0.25))
    rejects(data, r"^axes\[2\]\.support_lo\[1\]: 0\.5 > support_hi\[1\] 0\.25")


def test_force_lo_above_hi() -> None:
    rejects(tamper(EXAMPLES[ImpedanceMsg], ("axes", 0, "force_lo_n"), 3.0), r"^axes\[0\]\.force_lo_n: 3\.0 > force_hi_n 2\.0")


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        (("support_lo", 0), 0.0009765625, r"support_lo\[0\]/support_hi\[0\]: .* does not contain 0"),
        (("support_hi", 2), -0.125, r"support_lo\[2\]/support_hi\[2\]: .* does not contain 0"),
        (("force_hi_n",), -0.125, r"force_lo_n/force_hi_n: .* does not contain 0"),
    ],
)
def test_ranges_must_contain_zero(path: tuple[Any, ...], value: float, match: str) -> None:
    # A clamp into a range without 0 would render force at rest: the kick-back the model's
    # missing intercept exists to prevent.
    rejects(tamper(EXAMPLES[ImpedanceMsg], ("axes", 1, *path), value), rf"^axes\[1\]\.{match}")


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
    "ext value": msgpack.packb([2, msgpack.ExtType(5, b"x")]),
    "timestamp": msgpack.packb(msgpack.Timestamp(1, 0)),
    "empty array": msgpack.packb([]),
    "header only": msgpack.packb([2]),
    "int": msgpack.packb(1),
    "string": msgpack.packb("motion"),
    "nil": msgpack.packb(None),
    "map": msgpack.packb({"v": 2, "type": 3}),
    "bin": msgpack.packb(b"\x02\x03", use_bin_type=True),
}


@pytest.mark.parametrize("data", HOSTILE_PAYLOADS.values(), ids=HOSTILE_PAYLOADS.keys())
def test_hostile_payloads(data: bytes) -> None:
    with pytest.raises(ProtocolError, match=r"^(payload|message|v|type):"):
        decode(data)


@pytest.mark.parametrize("data", ["motion", None, 42, [1, 2]])
def test_non_bytes_payload(data: Any) -> None:
    with pytest.raises(ProtocolError, match=r"^payload: expected bytes"):
        decode(data)


def test_bytearray_and_memoryview_payloads_decode() -> None:
    data = encode(EXAMPLES[ForceMsg])
    assert decode(bytearray(data)) == decode(memoryview(data)) == EXAMPLES[ForceMsg]


def test_peek_reads_the_header_of_any_message_and_nothing_else() -> None:
    for msg in EXAMPLES.values():
        assert p.peek(encode(msg)) == (msg.TYPE, msg.seq)
    assert p.peek(tamper(EXAMPLES[ForceMsg], ("force_n", 0), math.nan)) == ("force", 9)  # the body is not checked
    for data in (b"\xc1", msgpack.packb({"v": 1, "seq": 3}), msgpack.packb([2, 3]), msgpack.packb([2, 3, -1])):
        with pytest.raises(ProtocolError):
            p.peek(data)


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


def all_paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every index/key path into a decoded message, containers and leaves alike."""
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


DELETE = object()


def mutate(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    """A deep copy of ``obj`` with the item at ``path`` replaced (or deleted)."""
    out = copy.deepcopy(obj)
    parent = out
    for step in path[:-1]:
        parent = parent[step]
    if value is DELETE:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return out


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=512))
def test_fuzz_random_bytes(data: bytes) -> None:
    decode_or_reject(data)


@settings(max_examples=150, deadline=None)
@given(
    data=st.binary(max_size=96),
    prefix=st.sampled_from([b"\x97\x02\x01", b"\x99\x02\x02", b"\x9a\x02\x02", b"\x95\x02\x03", b"\x9a\x02\x04"]),
)
def test_fuzz_random_bytes_after_a_plausible_header(data: bytes, prefix: bytes) -> None:
    decode_or_reject(prefix + data)


@pytest.mark.parametrize("msg", [*EXAMPLES.values(), WITH_LAW], ids=lambda m: m.TYPE)
def test_every_prefix_of_a_valid_message_is_rejected(msg: Message) -> None:
    data = encode(msg)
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
@given(msg=st.one_of(any_msgs, st.just(WITH_LAW)), data=st.data())
def test_fuzz_one_mutated_element(msg: Message, data: st.DataObject) -> None:
    obj = wire(msg)
    path = data.draw(st.sampled_from(all_paths(obj)))
    value = data.draw(st.one_of(st.just(DELETE), wire_values))
    decode_or_reject(repack(mutate(obj, path, value)))


@settings(max_examples=500, deadline=None)
@given(msg=st.one_of(any_msgs, st.just(WITH_LAW)), data=st.data())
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


def force_at(seq: int, stamp_ns: int) -> bytes:
    return encode(ForceMsg(seq=seq, stamp_ns=stamp_ns, force_n=(0.0, 0.0, 1.0)))


def test_filter_reset_accepts_a_restarted_sender_but_not_a_replay_of_the_one_before() -> None:
    f = SequenceFilter()
    for seq in range(101):
        f.receive(force_at(seq, 1_000 + seq), ForceMsg)
    assert f.receive(force_at(0, 2_000), ForceMsg) is None
    f.reset()
    # The sender before the restart, replayed: seq numbers the new filter has not seen, old stamps.
    assert f.receive(force_at(60, 1_060), ForceMsg) is None
    assert f.receive(force_at(100, 1_100), ForceMsg) is None
    assert f.receive(force_at(0, 2_000), ForceMsg).seq == 0  # the restarted sender, stamped later
    assert f.receive(force_at(61, 1_061), ForceMsg) is None  # and a replay after it
    assert (f.accepted, f.dropped_out_of_order) == (102, 4)


def test_filter_needs_seq_and_stamp_both_newer() -> None:
    f = SequenceFilter()
    assert f.receive(force_at(5, 5_000), ForceMsg) is not None
    assert f.receive(force_at(6, 5_000), ForceMsg) is None  # a higher seq on an old stamp: a forgery or a replay
    assert f.receive(force_at(4, 6_000), ForceMsg) is None  # a newer stamp on an old seq, not asked to take a restart
    assert f.receive(force_at(6, 6_000), ForceMsg).seq == 6


SECOND_NS = 1_000_000_000


def test_filter_refuses_a_jump_ahead_and_the_sender_is_heard_again_at_once() -> None:
    """One message with seq 2^64-1 and a stamp in 2262 locked a real sender out until its token
    came back. Against the receiver's clock it is implausible and refused, and the real sender's
    next message is taken."""
    f = SequenceFilter()
    t0 = 1_700_000_000 * SECOND_NS
    for i in range(10):  # 1 kHz for 10 ms, received as sent
        assert f.receive(force_at(i, t0 + i * 1_000_000), ForceMsg, now_s=100.0 + i * 1e-3) is not None
    assert f.receive(force_at(MAX_SEQ, 2**63 - 1), ForceMsg, now_s=100.0105) is None
    assert f.receive(force_at(10**9, t0 + 10 * 1_000_000), ForceMsg, now_s=100.0106) is None  # seq alone too far
    assert f.receive(force_at(10, t0 + 10 * 1_000_000), ForceMsg, now_s=100.011).seq == 10
    assert (f.implausible, f.accepted) == (2, 11)
    # A stamp 1 s beyond the time that passed is still taken (the slack: a late previous one)...
    assert f.receive(force_at(11, t0 + 10 * 1_000_000 + int(0.9 * SECOND_NS)), ForceMsg, now_s=100.012) is not None
    # ...as is a stamp seconds on after a receiver's stall of as long, and the seq numbers in them.
    assert f.receive(force_at(5011, t0 + 4 * SECOND_NS), ForceMsg, now_s=104.0) is not None
    assert f.implausible == 2


def test_filter_a_forged_jump_locks_a_real_sender_out_for_about_a_second_at_most() -> None:
    """The worst a sender of valid messages can do within the bounds: a message as far ahead as
    they allow. The real sender, at 1 kHz, is heard again within STAMP_SLACK_S and its holding
    receiver's restart rule (accept_restart while stale)."""
    f = SequenceFilter()
    t0 = 1_700_000_000 * SECOND_NS
    assert f.receive(force_at(0, t0), ForceMsg, now_s=0.0) is not None
    forged = force_at(SEQ_SLACK + int(MAX_SEQ_RATE_HZ * STAMP_SLACK_S), t0 + int(STAMP_SLACK_S * SECOND_NS))
    assert f.receive(forged, ForceMsg, now_s=0.0) is not None
    heard_at = None
    for i in range(1, 3000):
        now = i * 1e-3
        stale = now - 0.0 > 0.1  # the receiver's staleness limit, 0.1 s after the forged message
        if f.receive(force_at(i, t0 + i * 1_000_000), ForceMsg, accept_restart=stale, now_s=now) is not None:
            heard_at = now
            break
    assert heard_at is not None and heard_at <= STAMP_SLACK_S + 0.01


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


def _doc_tables_after(section: str, heading: str) -> list[list[tuple[str, str]]]:
    """The (field, length) rows of each table between ``heading`` and the next heading or block."""
    part = section.split(heading, 1)[1]
    part = re.split(r"\n(?:Block `|Element `|### |Both kinds)", part, maxsplit=1)[0]
    tables: list[list[tuple[str, str]]] = []
    for chunk in re.split(r"\n\s*\n", part):
        rows = [line for line in chunk.splitlines() if line.startswith("| `")]
        if rows:
            tables.append([tuple(cell.strip().strip("`") for cell in row.split("|")[1:3]) for row in rows])
    return tables


def test_docs_block_tables_are_the_layouts_the_code_encodes() -> None:
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    section = text.split("## 4. Messages", 1)[1].split("## 5.", 1)[0]
    expected = {
        "kinematics": [p.MOTION_KINEMATICS], "force_n": [p.FORCE_BLOCK], "model_f32": [p.MODEL_F32, p.axis_f32(4)],
        "model_f16": [p.AXIS_F16], "law_f32": [p.LAW_F32, p.law_axis_f32(7)], "law_f16": [p.law_axis_f16(7)],
    }
    symbolic = {"3·N": 12, "K": 7}  # the lengths the layouts above were built with
    for block, layouts in expected.items():
        tables = _doc_tables_after(section, f"Block `{block}`")
        documented = [[(name, symbolic[n] if n in symbolic else int(n)) for name, n in table] for table in tables]
        assert documented == [list(layout) for layout in layouts], block
    for cls in MESSAGE_CLASSES:
        elements = ", ".join(["2", str(p.TYPE_CODES[cls.TYPE]), "seq", "stamp_ns", *p.ELEMENTS[cls.TYPE]])
        assert f"`[{elements}]`" in section, cls.TYPE
    assert f"`[{', '.join(p.MEMORY_ELEMENTS)}]`" in section


# --- a law named by law_seq -------------------------------------------------------------------


def naming(seq: int, law_seq: int) -> ImpedanceMsg:
    return dataclasses.replace(WITH_LAW, seq=seq, memory=None, law_seq=law_seq)


def test_a_model_naming_its_law_is_one_integer_on_the_wire() -> None:
    msg = naming(20, 8)
    obj = wire(msg)
    assert obj[-1] == 8 and decode(encode(msg)) == msg
    assert len(encode(msg)) < len(encode(WITH_LAW)) - 100


@pytest.mark.parametrize(("change", "match"), [
    ({"law_seq": 20}, r"^law_seq: 20 outside \[0, 19\]"),
    ({"law_seq": -1}, r"^law_seq: -1 outside"),
    ({"law_seq": True}, r"^law_seq: expected an integer, got bool"),
    ({"law_seq": 3, "memory": LAW}, r"^law_seq: a message carries its law or names an earlier one, not both"),
    ({"law_seq": 3, "motion_def": "increment"}, r"^law_seq: a long-memory law needs motion_def 'contact_onset'"),
])
def test_a_bad_law_seq_is_refused(change: dict, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        dataclasses.replace(naming(20, 8), **change)
    if "memory" not in change and not isinstance(change["law_seq"], bool):
        obj = wire(naming(20, 8))
        obj[-1] = change["law_seq"]
        if "motion_def" in change:
            obj[element(ImpedanceMsg, "motion_def")] = 0
        rejects(obj, match)


def test_a_law_book_completes_a_model_naming_the_law_it_holds_and_no_other() -> None:
    book = p.LawBook()
    assert book.complete(naming(9, 8)) is None and book.missing == 1  # its law was never seen
    full = dataclasses.replace(WITH_LAW, seq=10)
    assert book.complete(full) is full
    completed = book.complete(naming(11, 10))
    assert completed is not None and completed.memory == LAW and completed.law_seq is None and completed.seq == 11
    assert p.impedance_model(completed).memory is not None
    assert book.complete(naming(12, 9)) is None and book.missing == 2  # names a law that was lost
    without = EXAMPLES[ImpedanceMsg]
    assert book.complete(without) is without  # a model without a law needs none
    book.reset()
    assert book.complete(naming(13, 10)) is None
    with pytest.raises(ValueError, match="LawBook"):
        p.impedance_model(naming(13, 10))


@FAST
@given(st.lists(st.one_of(st.floats(width=16), st.floats(width=32), st.floats(), st.integers(-(10**400), 10**400),
                          st.integers(-70000, 70000), st.booleans()), min_size=1, max_size=8),
       st.sampled_from(["f32", "f16", "f16-", "f16+"]), st.floats(0.0, 70000.0), st.booleans())
@example([math.inf], "f16", 65520.0, False)  # a bound that rounds to inf at f16 still refuses inf
@example([10**400], "f16", 1.0, False)  # too large for a float64: refused, not raised as OverflowError
def test_the_block_path_gives_the_per_element_values(items, precision, bound, lo_open) -> None:
    """The fast path for blocks returns what ``_real`` returns element by element, or None
    (leaving them to it): never another value, never a value ``_real`` would refuse."""
    fast = p._round_block(items, -bound, bound, precision, lo_open)
    if fast is None:
        return
    assert fast == tuple(p._real("x", x, -bound, bound, lo_open=lo_open, precision=precision) for x in items)
    assert all(type(x) is float for x in fast)


@FAST
@given(st.lists(st.floats(-1000.0, 1000.0), min_size=1, max_size=8), st.sampled_from(["f32", "f16", "f16-", "f16+"]))
def test_the_block_path_takes_plain_reals_in_range(items, precision) -> None:
    """Finite floats inside the range, rounded or not, go the fast way (building a message
    and decoding one), with the per-element path's values."""
    fast = p._round_block(items, -2000.0, 2000.0, precision)
    assert fast == tuple(p._real("x", x, -2000.0, 2000.0, precision=precision) for x in items)
