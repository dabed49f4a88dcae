"""The reference implementation held to docs/protocol.md by a client written from it alone
(tests/spec_client.py): every message the services send is one the spec's decoder accepts, and
the spec's renderer reproduces the reference leader's force within 1 mN."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest
import spec_client
from spec_client import SpecError, SpecLeader, decode


def _motion(pos_m=(0.0, 0.0, 0.01), grip=0.5, quat=(1.0, 0.0, 0.0, 0.0), v=2, code=1, seq=3, clutch=False,
            held=True, extra=(), block=None) -> bytes:
    """A motion message built by hand from §3–§4 (not by the reference encoder)."""
    kinematics = struct.pack("<11f", *pos_m, 0.0, 0.0, 0.0, *quat, grip) if block is None else block
    return msgpack.packb([v, code, seq, 10, kinematics, clutch, held, *extra], use_bin_type=True)


@pytest.mark.parametrize("change", [
    {"v": 1}, {"code": 3}, {"extra": (1,)}, {"grip": math.nan}, {"clutch": 1}, {"held": None},
    {"block": struct.pack("<10f", *[0.0] * 10)}, {"block": [0.0] * 11}, {"pos_m": (11.0, 0.0, 0.0)},
    {"quat": (0.9, 0.0, 0.0, 0.0)}, {"seq": -1}, {"seq": 1.0}, {"seq": True},
])
def test_the_spec_decoder_refuses_what_the_spec_refuses(change: dict) -> None:
    assert decode(_motion(), "motion")["pos_m"][2] == pytest.approx(0.01)
    with pytest.raises(SpecError):
        decode(_motion(**change), "motion")
    with pytest.raises(SpecError, match="elements"):
        decode(msgpack.packb(msgpack.unpackb(_motion())[:-1]))


def test_the_spec_decoder_reads_the_worked_examples_as_the_spec_describes_them() -> None:
    """The dumps of docs/protocol.md decode, by the spec's client, to the numbers the spec's
    snippet built them from, and the impedance example renders the spec's own f_z."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    dumps = dict(re.findall(r"^(\w+): \d+ bytes\n((?:[0-9a-f]{4}  .*\n)+)", text.split("## Worked examples", 1)[1], re.M))
    payload = {name: bytes.fromhex("".join(line[6:] for line in dump.splitlines())) for name, dump in dumps.items()}
    assert set(payload) == {"motion", "impedance", "force", "status"}
    motion, force, status = decode(payload["motion"], "motion"), decode(payload["force"]), decode(payload["status"])
    assert motion["pos_m"] == pytest.approx([0.01, -0.02, -0.0015]) and motion["held"] and not motion["clutch"]
    assert force["force_n"] == pytest.approx([0.0, 0.0, 0.43]) and status["rates_hz"] == {"render": 1000.0}
    m = decode(payload["impedance"], "impedance")
    assert [a["order"] for a in m["axes"]] == [1, 1, 2] and m["stamp_ns"] - m["window_end_ns"] == 3_456_789
    assert m["axes"][2]["force_hi_n"] >= 0.8 and m["axes"][2]["support_lo"][0] <= -0.002  # rounded outward
    # §6's example: s = (-1.5 mm, -5 mm/s, 0.02 m/s^2) on z renders 0.43 N.
    assert spec_client.window_force(m, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.0015, -0.005, 0.02]])[2] == pytest.approx(0.43, abs=1e-6)


def _leader_inputs(monkeypatch, method: str, round_trip_s: float, end_s: float):
    """A lab run, with what its leader was given and what it rendered, tick by tick."""
    import leader.pipeline as lp
    from nima_app.lab import LabConfig, run_lab
    from nima_app.scenario import PegTransfer

    events = []
    on_impedance, step = lp.LeaderPipeline.on_impedance, lp.LeaderPipeline.step

    def spy_impedance(self, t_s, data):
        events.append(("impedance", t_s, bytes(data)))
        return on_impedance(self, t_s, data)

    def spy_step(self, t_s, state):
        force, motion = step(self, t_s, state)
        events.append(("tick", t_s, (np.array(state.pos_m, dtype=float), bool(state.held), np.array(force))))
        return force, motion

    monkeypatch.setattr(lp.LeaderPipeline, "on_impedance", spy_impedance)
    monkeypatch.setattr(lp.LeaderPipeline, "step", spy_step)
    run_lab(LabConfig(method=method, one_way_s=round_trip_s / 2), PegTransfer(end_s=end_s, release_s=end_s - 0.5))
    return events


@pytest.mark.parametrize("method,round_trip_s", [("nima+memory", 0.0), ("nima+memory", 0.3), ("nima", 0.0)])
def test_a_client_written_from_the_spec_renders_the_leaders_force_within_1_mN(monkeypatch, method, round_trip_s) -> None:
    """Peg transfer through the first press, the carry and the second pad, and the release."""
    events = _leader_inputs(monkeypatch, method, round_trip_s, end_s=6.5)
    client = SpecLeader()
    errors, rendered = [], []
    for kind, t_s, data in events:
        if kind == "impedance":
            client.on_impedance(t_s, data)
            continue
        pos_m, held, reference = data
        ours = np.array(client.step(t_s, pos_m.tolist(), held))
        errors.append(float(np.linalg.norm(ours - reference)))
        rendered.append(float(np.linalg.norm(reference)))
    assert client.model is not None and max(rendered) > 1.0, "the run pressed on the tissue"
    assert max(errors) <= 1e-3, f"worst {max(errors) * 1e3:.3f} mN"


def test_every_message_the_services_send_is_one_the_spec_accepts(tmp_path) -> None:
    """Both services record every message they send (and the leader those it receives); the
    spec's decoder reads each one, the status of both roles included."""
    from nima_app.services_demo import run_arms
    from shared.recording import read_session

    records = {role: tmp_path / f"{role}.nrec" for role in ("leader", "follower")}
    run_arms(tmp_path, ("left",), 4.0, "nima", 0, follower_extra=("--session-record", str(records["follower"])),
             leader_extra=("--session-record", str(records["leader"])), record=False)
    seen = {}
    for role, path in records.items():
        session = read_session(path)
        for direction in (session.sent, session.received):
            for key, messages in direction.items():
                kind = key.split("/")[2]
                for payload in messages.data:
                    m = decode(payload, kind)
                    if kind == "status":
                        assert m["role"] == key.split("/")[3], "a status on the other role's key"
                    seen[key] = seen.get(key, 0) + 1
    assert {"nima/left/motion", "nima/left/impedance", "nima/left/status/leader", "nima/left/status/follower"} <= set(seen)
    assert seen["nima/left/impedance"] > 50 and seen["nima/left/motion"] > 1000
    assert spec_client.VERSION == 2
