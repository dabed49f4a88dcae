"""Tampering with encoded messages, for tests that check what a receiver refuses.

A v2 message is a msgpack array whose floats sit in binary blocks; these helpers find a named
field's float in its block (from the layout tables ``shared.protocol`` encodes and decodes with)
and overwrite it, so a test can put a NaN or an out-of-range value exactly there.
"""

from __future__ import annotations

import time
from typing import Any

import msgpack
import numpy as np

from shared import protocol as p

DTYPES = {"f32": np.dtype("<f4"), "f16": np.dtype("<f2")}


def wire(msg: p.Message) -> list[Any]:
    """The plain decoded array of an encoded message (blocks as ``bytes``)."""
    return msgpack.unpackb(p.encode(msg), raw=False)


def repack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def element(cls: type[p.Message], name: str) -> int:
    """The index of a named element in the message's array (header included)."""
    return (p.HEADER + p.ELEMENTS[cls.TYPE]).index(name)


def _offset(layout: p.Layout, name: str) -> int:
    at = 0
    for field, n in layout:
        if field == name:
            return at
        at += n
    raise KeyError(name)


def _names(layout: p.Layout) -> set[str]:
    return {name for name, _ in layout}


def locate(msg: p.Message, path: tuple[Any, ...]) -> tuple[tuple[int, ...], str, int]:
    """Where the float at ``path`` (e.g. ``("axes", 2, "support_lo", 1)``) lies: the element path
    of its block, the block's dtype and the float's index in it."""
    # A trailing integer after a field name picks an element of that vector ("axes", i picks an axis).
    index = path[-1] if isinstance(path[-1], int) and isinstance(path[-2], str) and path[-2] != "axes" else 0
    if isinstance(msg, p.MotionMsg):
        return (element(p.MotionMsg, "kinematics"),), "f32", _offset(p.MOTION_KINEMATICS, path[0]) + index
    if isinstance(msg, p.ForceMsg):
        return (element(p.ForceMsg, "force_n"),), "f32", index
    assert isinstance(msg, p.ImpedanceMsg)
    f32, f16 = element(p.ImpedanceMsg, "model_f32"), element(p.ImpedanceMsg, "model_f16")
    if path[0] in _names(p.MODEL_F32):
        return (f32,), "f32", _offset(p.MODEL_F32, path[0]) + index
    if path[0] == "axes":
        i, name = path[1], path[2]
        if name == "params":
            before = sum(3 * a.order for a in msg.axes[:i])
            return (f32,), "f32", p._size(p.MODEL_F32) + before + index
        return (f16,), "f16", i * p._size(p.AXIS_F16) + _offset(p.AXIS_F16, name) + index
    assert path[0] == "memory" and msg.memory is not None
    law = len(p.HEADER) + len(p.IMPEDANCE_ELEMENTS)
    at32, at16 = p.MEMORY_ELEMENTS.index("law_f32"), p.MEMORY_ELEMENTS.index("law_f16")
    if path[1] in _names(p.LAW_F32):
        return (law, at32), "f32", _offset(p.LAW_F32, path[1]) + index
    i, name = path[2], path[3]
    knots = [len(a.force_n) for a in msg.memory.axes]
    if name in _names(p.law_axis_f32(2)):
        before = p._size(p.LAW_F32) + sum(p._size(p.law_axis_f32(k)) for k in knots[:i])
        return (law, at32), "f32", before + _offset(p.law_axis_f32(knots[i]), name) + index
    before = sum(p._size(p.law_axis_f16(k)) for k in knots[:i])
    return (law, at16), "f16", before + _offset(p.law_axis_f16(knots[i]), name) + index


def tamper(msg: p.Message, path: tuple[Any, ...], value: float, *more: tuple[tuple[Any, ...], float]) -> bytes:
    """``msg`` encoded with the float at ``path`` replaced by ``value`` (in its block's dtype), and
    likewise for each further (path, value) pair."""
    obj = wire(msg)
    for where_path, new_value in ((path, value), *more):
        where, dtype, index = locate(msg, where_path)
        parent = obj
        for step in where[:-1]:
            parent = parent[step]
        block = np.frombuffer(parent[where[-1]], dtype=DTYPES[dtype]).copy()
        with np.errstate(over="ignore"):
            block[index] = new_value
        parent[where[-1]] = block.tobytes()
    return repack(obj)


# --- well-formed messages an attacker would send ----------------------------------------------


def forged_model(seq: int) -> bytes:
    """A linear model that renders the device's limit for any motion: 5 000 N/m on z, wide support."""
    axes = tuple(p.AxisModel(order=1, params=(0.0, 0.0, 0.0) if i < 2 else (5e3, 0.0, 0.0), support_lo=(-1.0, -1.0, -1.0),
                             support_hi=(1.0, 1.0, 1.0), force_lo_n=-50.0, force_hi_n=50.0, fit_rmse_n=0.0) for i in range(3))
    now_ns = time.time_ns()
    return p.encode(p.ImpedanceMsg(seq=seq, stamp_ns=now_ns, window_end_ns=now_ns, window_s=0.3, motion_def="increment",
                                   increment_s=0.0, reference_pos_m=(0.0, 0.0, 0.0), feature_scale=(1e3, 1e3, 1.0), axes=axes))


def forged_motion(seq: int) -> bytes:
    """A command 4 cm off along x and y, handle held, clutch released."""
    return p.encode(p.MotionMsg(seq=seq, stamp_ns=time.time_ns(), pos_m=(0.04, 0.04, 0.0), vel_m_s=(0.0, 0.0, 0.0),
                                quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0, clutch=False, held=True))


def forged_force(seq: int) -> bytes:
    """A force far beyond any handle's limit, straight down."""
    return p.encode(p.ForceMsg(seq=seq, stamp_ns=time.time_ns(), force_n=(0.0, 0.0, 999.0)))
