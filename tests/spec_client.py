"""A NIMA client written from docs/protocol.md alone: a decoder that applies every rule of §3–§4
and a leader that renders force by §6, §6a and §6b.

It imports nothing of the project (no ``shared``, no ``leader``), only msgpack and the standard
library, so that the tests can hold the reference implementation to its own specification: a
message the services emit that this decoder refuses, or a force the reference leader renders
that this client does not reproduce, is a defect of the code or of the spec.
"""

from __future__ import annotations

import math
import struct

import msgpack

VERSION = 2
TYPES = {1: "motion", 2: "impedance", 3: "force", 4: "status"}
MAX_PAYLOAD = 4096
MAX_STR, MAX_BIN, MAX_ARRAY, MAX_MAP = 64, 1024, 16, 16
U64, I63 = 2**64 - 1, 2**63 - 1


class SpecError(ValueError):
    """The message breaks a rule of the spec; the text says which field."""


# --------------------------------------------------------------------------- §3 value rules


def _real(name, x, lo=-math.inf, hi=math.inf, lo_open=False):
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise SpecError(f"{name}: not a number")
    x = float(x)
    if not math.isfinite(x) or x > hi or x < lo or (lo_open and x == lo):
        raise SpecError(f"{name}: {x} out of range")
    return x


def _int(name, x, lo, hi):
    if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
        raise SpecError(f"{name}: not an int in [{lo}, {hi}]")
    return x


def _flag(name, x):
    if not isinstance(x, bool):
        raise SpecError(f"{name}: not a bool")
    return x


def _reals(name, x, n, bound, lo=None, hi=None):
    if not isinstance(x, list) or (n is not None and len(x) != n):
        raise SpecError(f"{name}: not an array of {n}")
    return [_real(f"{name}[{i}]", v, -bound if lo is None else lo, bound if hi is None else hi) for i, v in enumerate(x)]


def _choice(name, x, options):
    if not isinstance(x, str) or x not in options:
        raise SpecError(f"{name}: not one of {options}")
    return x


def _range_holds_zero(name, lo, hi):
    if not lo <= 0.0 <= hi:
        raise SpecError(f"{name}: [{lo}, {hi}] does not contain 0")


def _elements(name, x, n):
    if not isinstance(x, list) or len(x) != n:
        raise SpecError(f"{name}: not an array of {n} elements")
    return x


def _block(name, data, kind, fields):
    """§3: a bin of little-endian float32 ("f") or float16 ("e"), read into the named fields of §4
    in order; ``fields`` holds (name, length, is_vector)."""
    count = sum(n for _, n, _ in fields)
    if not isinstance(data, bytes) or len(data) != count * struct.calcsize(kind):
        raise SpecError(f"{name}: not a bin of {count} {'float32' if kind == 'f' else 'float16'}")
    values = list(struct.unpack(f"<{count}{kind}", data))
    out, at = {}, 0
    for field, n, vector in fields:
        out[field] = values[at:at + n] if vector else values[at]
        at += n
    return out


# --------------------------------------------------------------------------- §4 messages


def _motion(e):
    kinematics, clutch, held = e
    m = _block("kinematics", kinematics, "f", (("pos_m", 3, True), ("vel_m_s", 3, True), ("quat_wxyz", 4, True),
                                             ("grip", 1, False)))
    q = _reals("quat_wxyz", m["quat_wxyz"], 4, 1.001)
    if abs(math.sqrt(sum(v * v for v in q)) - 1.0) > 1e-3:
        raise SpecError("quat_wxyz: not a unit quaternion")
    _reals("pos_m", m["pos_m"], 3, 10)
    _reals("vel_m_s", m["vel_m_s"], 3, 100)
    _real("grip", m["grip"], 0, 1)
    m["clutch"], m["held"] = _flag("clutch", clutch), _flag("held", held)
    return m


def _axis(name, a):
    order = a["order"]
    _reals(f"{name}.params", a["params"], 3 * order, 1e9)
    lo = _reals(f"{name}.support_lo", a["support_lo"], 3, 65504, hi=0.0)
    hi = _reals(f"{name}.support_hi", a["support_hi"], 3, 65504, lo=0.0)
    if any(x > y for x, y in zip(lo, hi)):
        raise SpecError(f"{name}: support_lo above support_hi")
    f_lo = _real(f"{name}.force_lo_n", a["force_lo_n"], -1000, 1000)
    f_hi = _real(f"{name}.force_hi_n", a["force_hi_n"], -1000, 1000)
    _range_holds_zero(f"{name}.force", f_lo, f_hi)
    _real(f"{name}.fit_rmse_n", a["fit_rmse_n"], 0, 65504)


def _memory_axis(name, a):
    _real(f"{name}.first_knot_m", a["first_knot_m"], -10, 10)
    _real(f"{name}.knot_spacing_m", a["knot_spacing_m"], 0, 1, lo_open=True)
    _reals(f"{name}.force_n", a["force_n"], None, 1000)
    _reals(f"{name}.damping_n_s_m", a["damping_n_s_m"], len(a["force_n"]), 1e4, lo=0.0)
    _range_holds_zero(f"{name}.force", _real(f"{name}.force_lo_n", a["force_lo_n"], -1000, 1000),
                      _real(f"{name}.force_hi_n", a["force_hi_n"], -1000, 1000))
    _reals(f"{name}.coupling_n_m2", a["coupling_n_m2"], 3, 1e9)
    _reals(f"{name}.cross_n_m", a["cross_n_m"], 3, 1e6)
    _real(f"{name}.max_stiffness_n_m", a["max_stiffness_n_m"], 0, 1e6, lo_open=True)


def _memory(x):
    in_contact, normal_axis, normal_sign, knots, law_f32, law_f16 = _elements("memory", x, 6)
    knots = [_int(f"memory.knots[{i}]", k, 2, 64) for i, k in enumerate(_elements("memory.knots", knots, 3))]
    f32 = (("anchor_m", 3, True), ("contact_n", 1, False), ("place_m", 1, False))
    for i, k in enumerate(knots):
        f32 += tuple((f"{i}.{f}", n, v) for f, n, v in (("first_knot_m", 1, False), ("knot_spacing_m", 1, False),
                     ("max_stiffness_n_m", 1, False), ("coupling_n_m2", 3, True), ("cross_n_m", 3, True),
                     ("force_n", k, True)))
    f16 = ()
    for i, k in enumerate(knots):
        f16 += ((f"{i}.force_lo_n", 1, False), (f"{i}.force_hi_n", 1, False), (f"{i}.damping_n_s_m", k, True))
    values = {**_block("memory.law_f32", law_f32, "f", f32), **_block("memory.law_f16", law_f16, "e", f16)}
    m = {"anchor_m": values["anchor_m"], "contact_n": values["contact_n"], "place_m": values["place_m"],
         "in_contact": _flag("memory.in_contact", in_contact),
         "normal_axis": _int("memory.normal_axis", normal_axis, -1, 2),
         "normal_sign": float(_int("memory.normal_sign", normal_sign, -1, 1)),
         "axes": [{f.split(".", 1)[1]: v for f, v in values.items() if f.startswith(f"{i}.")} for i in range(3)]}
    if m["normal_sign"] == 0:
        raise SpecError("memory.normal_sign: not -1 or 1")
    _reals("memory.anchor_m", m["anchor_m"], 3, 10)
    _real("memory.contact_n", m["contact_n"], 0, 1000, lo_open=True)
    _real("memory.place_m", m["place_m"], 0, 1, lo_open=True)
    for i, a in enumerate(m["axes"]):
        _memory_axis(f"memory.axes[{i}]", a)
    return m


def _impedance(e, stamp_ns, seq):
    age, motion_def, orders, model_f32, model_f16, *law = e
    m = {"window_end_ns": stamp_ns - _int("window_age_ns", age, 0, stamp_ns)}
    m["motion_def"] = ("increment", "contact_onset")[_int("motion_def", motion_def, 0, 1)]
    orders = [_int(f"orders[{i}]", n, 1, 5) for i, n in enumerate(_elements("orders", orders, 3))]
    f32 = (("window_s", 1, False), ("increment_s", 1, False), ("reference_pos_m", 3, True), ("feature_scale", 3, True))
    f32 += tuple((f"{i}.params", 3 * n, True) for i, n in enumerate(orders))
    f16 = ()
    for i in range(3):
        f16 += tuple((f"{i}.{f}", n, n > 1) for f, n in (("support_lo", 3), ("support_hi", 3), ("force_lo_n", 1),
                                                           ("force_hi_n", 1), ("fit_rmse_n", 1)))
    values = {**_block("model_f32", model_f32, "f", f32), **_block("model_f16", model_f16, "e", f16)}
    m.update({k: values[k] for k in ("window_s", "increment_s", "reference_pos_m", "feature_scale")})
    m["axes"] = [{"order": n, **{f.split(".", 1)[1]: v for f, v in values.items() if f.startswith(f"{i}.")}}
                 for i, n in enumerate(orders)]
    _real("window_s", m["window_s"], 0, 60, lo_open=True)
    _real("increment_s", m["increment_s"], 0, 60)
    _reals("reference_pos_m", m["reference_pos_m"], 3, 10)
    _reals("feature_scale", m["feature_scale"], 3, 1e6, lo=float(struct.unpack("<f", struct.pack("<f", 1e-9))[0]))
    for i, a in enumerate(m["axes"]):
        _axis(f"axes[{i}]", a)
    if law:
        if m["motion_def"] != "contact_onset":
            raise SpecError("memory: needs motion_def contact_onset")
        if isinstance(law[0], int) and not isinstance(law[0], bool):
            m["law_seq"] = _int("law_seq", law[0], 0, seq - 1)
        else:
            m["memory"] = _memory(law[0])
    return m


def _force(e):
    (block,) = e
    m = _block("force_n", block, "f", (("force_n", 3, True),))
    _reals("force_n", m["force_n"], 3, 1000)
    return m


def _status(e):
    role, state, rates, hist, dropped, invalid = e
    _choice("role", role, ("leader", "follower"))
    _choice("state", state, ("ok", "stale", "holding", "estop", "fault"))
    if not isinstance(rates, dict) or len(rates) > 16:
        raise SpecError("rates_hz: not a map of at most 16")
    for k, v in rates.items():
        if not isinstance(k, str) or not 1 <= len(k.encode()) <= 64:
            raise SpecError("rates_hz: a key is not 1–64 bytes")
        _real(f"rates_hz[{k}]", v, 0, 1e6)
    for i, n in enumerate(_elements("order_histogram", hist, 5)):
        _int(f"order_histogram[{i}]", n, 0, U64)
    return {"role": role, "state": state, "rates_hz": rates, "order_histogram": hist,
            "dropped": _int("dropped", dropped, 0, U64), "invalid": _int("invalid", invalid, 0, U64)}


ELEMENTS = {"motion": (3,), "impedance": (5, 6), "force": (1,), "status": (6,)}
"""§4: how many elements follow the header, per type."""


def decode(payload: bytes, expected_type: str | None = None) -> dict:
    """The message as a dict of its §4 fields (``type`` a name), every rule of §3–§4 checked;
    ``SpecError`` otherwise."""
    if not isinstance(payload, (bytes, bytearray)) or len(payload) > MAX_PAYLOAD:
        raise SpecError("payload: not bytes of at most 4 096")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_str_len=MAX_STR, max_bin_len=MAX_BIN,
                            max_ext_len=0, max_array_len=MAX_ARRAY, max_map_len=MAX_MAP)
    except Exception as exc:  # noqa: BLE001 - whatever msgpack says, it is not one message
        raise SpecError(f"not one msgpack object: {exc}") from None
    if not isinstance(m, list) or len(m) < 4:
        raise SpecError("not an array with a header")
    v, code, seq, stamp_ns, *rest = m
    if v != VERSION or isinstance(v, bool):
        raise SpecError("v: not 2")
    kind = TYPES.get(code) if type(code) is int else None
    if kind is None or (expected_type is not None and kind != expected_type):
        raise SpecError(f"type: {code!r}")
    if len(rest) not in ELEMENTS[kind]:
        raise SpecError(f"{kind}: {len(rest)} elements after the header")
    header = {"v": v, "type": kind, "seq": _int("seq", seq, 0, U64), "stamp_ns": _int("stamp_ns", stamp_ns, 0, I63)}
    if kind == "motion":
        return {**header, **_motion(rest)}
    if kind == "impedance":
        return {**header, **_impedance(rest, stamp_ns, header["seq"])}
    if kind == "force":
        return {**header, **_force(rest)}
    return {**header, **_status(rest)}


# --------------------------------------------------------------------------- §6 rendering


def _smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _clamp(x, lo, hi):
    return min(max(x, lo), hi)


def _limit_norm(f, bound):
    n = math.sqrt(sum(x * x for x in f))
    if not math.isfinite(n):
        return [0.0, 0.0, 0.0]
    return [x * bound / n for x in f] if n > bound else list(f)


def window_force(m, s):
    """Steps 2–4 of §6: s[i] = (u, u̇, ü) of axis i."""
    c = m["feature_scale"]
    out = []
    for i, a in enumerate(m["axes"]):
        x = [_clamp(s[i][j], a["support_lo"][j], a["support_hi"][j]) for j in range(3)]
        f = sum(a["params"][3 * (k - 1) + j] * (x[j] / c[j]) ** k for k in range(1, a["order"] + 1) for j in range(3))
        out.append(_clamp(f, a["force_lo_n"], a["force_hi_n"]))
    return out


def law_force(law, p, v):
    """§6a, steps 1–6."""
    u = [p[j] - law["anchor_m"][j] for j in range(3)]
    g = []
    for i, a in enumerate(law["axes"]):
        knots, h = a["force_n"], a["knot_spacing_m"]
        x = (u[i] - a["first_knot_m"]) / h
        k = _clamp(math.floor(x), 0, len(knots) - 2)
        phi = x - k
        s = knots[k] + phi * (knots[k + 1] - knots[k])
        damping = a["damping_n_s_m"]
        b = damping[k] + _clamp(phi, 0.0, 1.0) * (damping[k + 1] - damping[k])
        c = _clamp(sum(a["coupling_n_m2"][j] * u[j] for j in range(3)), -a["max_stiffness_n_m"], 0.0)
        g.append(_clamp(s - b * v[i] + c * u[i] + sum(a["cross_n_m"][j] * u[j] for j in range(3)), a["force_lo_n"], a["force_hi_n"]))
    n = law["normal_axis"]
    if n >= 0:
        gate = _clamp(law["normal_sign"] * g[n] / law["contact_n"], 0.0, 1.0)
        for j, a in enumerate(law["axes"]):
            if j != n:
                end = a["first_knot_m"] + (len(a["force_n"]) - 1) * a["knot_spacing_m"]
                outside = max(a["first_knot_m"] - u[j], u[j] - end, 0.0)
                gate *= _clamp(1.0 - outside / law["place_m"], 0.0, 1.0)
        g = [g[i] if i == n else gate * g[i] for i in range(3)]
    return g


class SpecLeader:
    """The leader of §6b, fed what the reference leader is fed: model payloads as they arrive,
    and per tick the handle's position and velocity in the follower's frame and whether it is
    held."""

    MAX_FORCE_N, RISE_N_S, FALL_N_S, STALE_S, FADE_S, BLEND_S, CUTOFF_HZ = 8.0, 200.0, 8000.0, 0.1, 0.05, 0.02, 30.0

    def __init__(self):
        self.model, self.received_s, self.last_seq = None, -math.inf, -1
        self.last_stamp_ns, self.accepted_s = -1, None
        self.law_seq, self.law = None, None
        self.f = [0.0, 0.0, 0.0]
        self.t = None
        self.p = self.v = self.a = None
        self.used = None  # the model the handover last saw
        self.offset, self.offset_t, self.last_law = [0.0] * 3, -math.inf, [0.0] * 3

    def on_impedance(self, t_s, payload):
        try:
            m = decode(payload, "impedance")
        except SpecError:
            return
        if m["seq"] <= self.last_seq or m["stamp_ns"] <= self.last_stamp_ns:  # §5: both strictly greater
            return
        if self.accepted_s is not None:  # §5: not implausibly far ahead
            step_s = (m["stamp_ns"] - self.last_stamp_ns) / 1e9
            if step_s > (t_s - self.accepted_s) + 1.0 or m["seq"] - self.last_seq > 64 + 2000 * step_s:
                return
        self.last_seq, self.last_stamp_ns, self.accepted_s = m["seq"], m["stamp_ns"], t_s
        if "memory" in m:  # §5: keep the newest law received in full, with its message's seq
            self.law_seq, self.law = m["seq"], m["memory"]
        if "law_seq" in m:
            if m["law_seq"] != self.law_seq:
                return  # its law was lost: the model is not applied
            m = {**m, "memory": self.law}
        self.model, self.received_s = m, t_s

    def _differentiate(self, t, p):
        if self.p is None:
            self.p, self.v, self.a, self.t_diff = list(p), [0.0] * 3, [0.0] * 3, t
            return
        dt = t - self.t_diff
        if dt <= 0:
            return
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.CUTOFF_HZ * dt)
        v_new = [self.v[i] + alpha * ((p[i] - self.p[i]) / dt - self.v[i]) for i in range(3)]
        self.a = [self.a[i] + alpha * ((v_new[i] - self.v[i]) / dt - self.a[i]) for i in range(3)]
        self.v, self.p, self.t_diff = v_new, list(p), t

    def step(self, t, p, held):
        self._differentiate(t, p)
        m = self.model
        target = [0.0, 0.0, 0.0]
        if m is None:
            self.used, self.offset, self.last_law = None, [0.0] * 3, [0.0] * 3
        else:
            u = [p[i] - m["reference_pos_m"][i] for i in range(3)]
            window = window_force(m, [(u[i], self.v[i], self.a[i]) for i in range(3)])
            law = law_force(m["memory"], p, self.v) if "memory" in m else [0.0] * 3
            if m is not self.used:
                if self.used is not None:
                    self.offset, self.offset_t = [self.last_law[i] - law[i] for i in range(3)], t
                else:
                    self.offset = [0.0] * 3
                self.used = m
            remaining = 1.0 - (t - self.offset_t) / self.BLEND_S
            if remaining > 0:
                law = [law[i] + self.offset[i] * remaining for i in range(3)]
            self.last_law = law
            age = t - self.received_s
            weight = (1.0 if held else 0.0) * (1.0 - _smoothstep((age - self.STALE_S) / self.FADE_S) if math.isfinite(age) else 0.0)
            if weight > 0:
                target = _limit_norm([weight * (window[i] + law[i]) for i in range(3)], self.MAX_FORCE_N)
        dt = 0.0 if self.t is None else max(t - self.t, 0.0)
        self.t = t
        step = [target[i] - self.f[i] for i in range(3)]
        shrinking = sum(x * x for x in target) < sum(x * x for x in self.f)
        max_step = (self.FALL_N_S if shrinking else self.RISE_N_S) * dt
        size = math.sqrt(sum(x * x for x in step))
        f = target if size <= max_step else [self.f[i] + step[i] * max_step / size for i in range(3)]
        self.f = _limit_norm(f, self.MAX_FORCE_N)
        return list(self.f)
