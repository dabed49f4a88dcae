"""The follower's and the leader's step functions, driven directly (no lab, no links)."""

from __future__ import annotations

import numpy as np
import pytest

from follower.pipeline import FollowerConfig, FollowerPipeline
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from leader.devices.base import DeviceState
from leader.pipeline import LeaderConfig, LeaderPipeline
from shared import protocol
from shared.nima import AxisModel, FeedbackMethod, ImpedanceModel, RenderConfig

QUAT = (1.0, 0.0, 0.0, 0.0)


def _motion(seq: int, t_s: float, pos=(0.0, 0.0, 0.0), clutch: bool = False, grip: float = 0.0) -> bytes:
    return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=int(t_s * 1e9), pos_m=pos, vel_m_s=(0.0, 0.0, 0.0),
                                              quat_wxyz=QUAT, grip=grip, clutch=clutch, held=not clutch))


# --------------------------------------------------------------------------- follower


def _follower(method=FeedbackMethod.NIMA, **kwargs):
    world = SurgicalWorld(WorldConfig(), seed=1)
    cfg = WorldConfig()
    pipe = FollowerPipeline(FollowerConfig(method=method, **kwargs), NominalCompensation(cfg.tool_mass_kg, cfg.trocar))
    return world, pipe


def _run_follower(world, pipe, seconds: float) -> list[tuple[float, str, bytes]]:
    out = []
    for _ in range(int(round(seconds * world.config.rate_hz))):
        world.step()
        t = world.t_s
        world.command_tip(pipe.robot_target(t))
        raw, robot = world.read_sensor()
        for kind, payload in pipe.step(t, raw, robot):
            out.append((t, kind, payload))
    return out


def test_follower_silent_while_taring_then_publishes_impedance_at_publish_hz() -> None:
    world, pipe = _follower(publish="fixed")
    assert pipe.config.publish_hz == 100.0
    tare = _run_follower(world, pipe, pipe.config.tare_s - 0.002)
    assert tare == []
    assert not pipe.extractor.tared
    _run_follower(world, pipe, 0.01)  # the tare finishes in here
    assert pipe.extractor.tared
    msgs = _run_follower(world, pipe, 1.0)
    assert {kind for _, kind, _ in msgs} == {"impedance"}
    assert 98 <= len(msgs) <= 102
    decoded = [protocol.decode(payload, protocol.ImpedanceMsg) for _, _, payload in msgs]
    seqs = [m.seq for m in decoded]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    assert all(len(m.axes) == 3 for m in decoded)
    # Published roughly every 10 ms.
    gaps = np.diff([t for t, _, _ in msgs])
    assert np.all(gaps > 0.008) and np.all(gaps < 0.012)
    assert pipe.stream_counts.models == seqs[-1] + 1


def test_follower_dfr_publishes_forces_at_1khz_and_no_impedance() -> None:
    world, pipe = _follower(FeedbackMethod.DFR)
    assert _run_follower(world, pipe, pipe.config.tare_s - 0.002) == []
    _run_follower(world, pipe, 0.01)
    msgs = _run_follower(world, pipe, 1.0)
    assert {kind for _, kind, _ in msgs} == {"force"}
    assert 998 <= len(msgs) <= 1002
    decoded = [protocol.decode(payload, protocol.ForceMsg) for _, _, payload in msgs]
    seqs = [m.seq for m in decoded]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    # At rest out of contact the tip-force estimate is only noise and the offset error.
    forces = np.array([m.force_n for m in decoded])
    assert np.all(np.linalg.norm(forces, axis=1) < 1.0)
    assert pipe.stream_counts.models == 0


def _tared_follower():
    world, pipe = _follower()
    _run_follower(world, pipe, pipe.config.tare_s + 0.01)
    assert pipe.extractor.tared
    return world, pipe


def test_follower_holds_the_arm_until_the_sensor_is_tared() -> None:
    world, pipe = _follower()
    pipe.on_motion(0.0, _motion(0, 0.0, (0.004, 0.0, -0.006)))
    assert pipe.robot_target(0.0) is None  # fresh command, but the sensor is not tared yet
    _run_follower(world, pipe, pipe.config.tare_s + 0.01)
    pipe.on_motion(world.t_s, _motion(1, world.t_s, (0.004, 0.0, -0.006)))
    assert pipe.robot_target(world.t_s) is not None


def test_follower_robot_target_follows_commands_goes_stale_and_clutches() -> None:
    _, pipe = _tared_follower()
    home = np.array(pipe.config.home_tip_m)
    assert pipe.requested_target(0.0) is None
    assert pipe.requested_target(5.0) is None
    pos = (0.004, -0.002, -0.006)
    pipe.on_motion(1.0, _motion(0, 1.0, pos, grip=0.7))
    np.testing.assert_allclose(pipe.requested_target(1.0), home + np.array(pos), atol=1e-15)
    np.testing.assert_allclose(pipe.requested_target(1.0 + 0.5 * pipe.config.stale_command_s), home + np.array(pos), atol=1e-15)
    assert pipe.grip == pytest.approx(0.7)
    assert pipe.requested_target(1.0 + pipe.config.stale_command_s + 1e-3) is None  # stale: hold
    # A fresh command revives it; a clutched one holds even when fresh.
    pipe.on_motion(2.0, _motion(1, 2.0, (0.001, 0.0, 0.0)))
    np.testing.assert_allclose(pipe.requested_target(2.0), home + np.array([0.001, 0.0, 0.0]), atol=1e-15)
    pipe.on_motion(2.001, _motion(2, 2.001, (0.001, 0.0, 0.0), clutch=True))
    assert pipe.requested_target(2.001) is None
    pipe.on_motion(2.002, _motion(3, 2.002, (0.002, 0.0, 0.0)))
    np.testing.assert_allclose(pipe.requested_target(2.002), home + np.array([0.002, 0.0, 0.0]), atol=1e-15)


def test_follower_ignores_invalid_and_replayed_motion() -> None:
    _, pipe = _tared_follower()
    home = np.array(pipe.config.home_tip_m)
    pipe.on_motion(1.0, _motion(5, 1.0, (0.003, 0.0, 0.0), grip=0.2))
    before = pipe.requested_target(1.0).copy()
    bad = [b"", b"\x00\x01garbage", b"\xc1", protocol.encode(protocol.ForceMsg(seq=9, stamp_ns=0, force_n=(1.0, 0.0, 0.0)))]
    for i, data in enumerate(bad):
        pipe.on_motion(1.01 + 0.001 * i, data)
    assert pipe.motion_filter.invalid == len(bad)
    # Nothing changed, not even the command's age: it goes stale from the last valid one.
    np.testing.assert_allclose(pipe.requested_target(1.05), before, atol=0)
    assert pipe.grip == pytest.approx(0.2)
    assert pipe.requested_target(1.0 + pipe.config.stale_command_s + 1e-3) is None
    # An older seq is dropped, not applied.
    pipe.on_motion(1.2, _motion(6, 1.2, (0.003, 0.0, 0.0)))
    pipe.on_motion(1.201, _motion(4, 1.201, (-0.01, 0.0, 0.0)))
    np.testing.assert_allclose(pipe.requested_target(1.201), home + np.array([0.003, 0.0, 0.0]), atol=1e-15)
    assert pipe.motion_filter.dropped_out_of_order == 1
    assert pipe.motion_filter.invalid == len(bad)


def test_follower_holds_at_once_when_the_leader_goes_and_obeys_a_restarted_one() -> None:
    world, pipe = _tared_follower()
    home = np.array(pipe.config.home_tip_m)
    t = world.t_s
    for k in range(5):
        pipe.on_motion(t + 1e-3 * k, _motion(1000 + k, t + 1e-3 * k, (0.0, 0.0, -0.001 * k)))
    assert pipe.robot_target(t + 5e-3) is not None
    pipe.on_leader_lost()
    assert pipe.robot_target(t + 6e-3) is None  # at once, not stale_command_s later
    pipe.on_motion(t + 7e-3, _motion(1005, t + 7e-3, (0.0, 0.0, -0.005)))  # late, from the gone leader
    assert pipe.robot_target(t + 7e-3) is None and pipe.counters.from_lost_leader == 1
    # A new leader: its seq starts again at 0; its first command is followed from where the arm is.
    pipe.on_leader_back()
    far = (0.0, 0.0, 0.03)
    pipe.on_motion(t + 8e-3, _motion(0, t + 8e-3, far))
    first = pipe.robot_target(t + 8e-3)
    np.testing.assert_allclose(first, world.read_sensor()[1].tip_pos_m, atol=1e-12)  # where the arm is
    second = pipe.robot_target(t + 8.5e-3)
    assert np.linalg.norm(second - first) <= pipe.config.limits.max_speed_m_s * 0.5e-3 + 1e-12
    assert not np.allclose(second, home + np.array(far))
    assert pipe.motion_filter.dropped_out_of_order == 0 and pipe.motion_filter.restarts == 1


def test_follower_obeys_a_restarted_leader_whose_token_it_never_saw_change() -> None:
    """Zenoh aggregates tokens by key: a new console that appears while the old one's token
    lingers makes no new token. Once the commands are stale, newer stamps start it afresh."""
    world, pipe = _tared_follower()
    t = world.t_s
    pipe.on_motion(t, _motion(4000, t, (0.0, 0.0, -0.004)))
    assert pipe.robot_target(t) is not None
    pipe.on_motion(t + 0.01, _motion(0, t + 0.01, (0.0, 0.0, 0.0)))  # fresh commands still: dropped
    assert pipe.motion_filter.dropped_out_of_order == 1
    late = t + pipe.config.stale_command_s + 0.01
    assert pipe.robot_target(late) is None  # stale: holding
    pipe.on_motion(late, _motion(1, late, (0.0, 0.0, 0.0)))
    assert pipe.robot_target(late) is not None and pipe.motion_filter.restarts == 1
    # A replay of the old leader's messages (older stamps) is still refused.
    stale_again = late + pipe.config.stale_command_s + 0.01
    pipe.on_motion(stale_again, _motion(0, t, (0.0, 0.0, -0.02)))
    assert pipe.motion_filter.dropped_out_of_order == 2


# --------------------------------------------------------------------------- leader

STIFF_Z = -2.0
"""N per scaled u (1 mm): f_z = -2 N/mm · u_z, a spring pushing the handle back up."""


def _spring_model(k: float = STIFF_Z, reference=(0.0, 0.0, 0.0)) -> ImpedanceModel:
    z = AxisModel(1, np.array([k, 0.0, 0.0]), np.array([-0.02, -1.0, -10.0]), np.array([0.02, 1.0, 10.0]), -10.0, 10.0, 0.0)
    return ImpedanceModel(axes=(AxisModel.zero(), AxisModel.zero(), z), reference_pos_m=np.array(reference))


def _impedance(seq: int, t_s: float, model: ImpedanceModel | None = None) -> bytes:
    return protocol.encode(protocol.impedance_msg(model or _spring_model(), seq=seq, stamp_ns=int(t_s * 1e9), window_end_ns=int(t_s * 1e9)))


def _state(t_s: float, pos=(0.0, 0.0, -0.001), held: bool = True) -> DeviceState:
    return DeviceState(t_s=t_s, pos_m=np.array(pos, dtype=float), vel_m_s=np.zeros(3), quat_wxyz=np.array(QUAT), grip=0.0, held=held)


def test_leader_renders_zero_before_any_model() -> None:
    leader = LeaderPipeline(LeaderConfig())
    for k in range(300):
        t = k * 1e-3
        force, _ = leader.step(t, _state(t, pos=(0.01 * np.sin(3 * t), 0.0, -0.005 * t)))
        assert np.array_equal(force, np.zeros(3))


def test_leader_renders_the_model_then_fades_when_it_goes_stale() -> None:
    render = RenderConfig()
    leader = LeaderPipeline(LeaderConfig(render=render))
    expected = np.array([0.0, 0.0, STIFF_Z * (-0.001 / 1e-3)])  # u_z = -1 mm → +2 N
    t_model = 0.0
    leader.on_impedance(t_model, _impedance(0, t_model))
    forces = []
    for k in range(400):
        t = k * 1e-3
        f, _ = leader.step(t, _state(t))
        forces.append(f)
    forces = np.array(forces)
    ticks = np.arange(400) * 1e-3
    # Rate limited up (200 N/s: 2 N in 10 ms), then exactly the model's force while fresh.
    assert np.linalg.norm(forces[1]) <= render.max_rise_n_s * 1e-3 + 1e-12
    fresh = (ticks >= 0.02) & (ticks <= render.stale_s)
    np.testing.assert_allclose(forces[fresh], np.broadcast_to(expected, forces[fresh].shape), atol=1e-12)
    # Fading: never growing, and exactly zero once older than stale_s + fade_s.
    fading = (ticks > render.stale_s) & (ticks <= render.stale_s + render.fade_s + 2e-3)
    mags = np.linalg.norm(forces[fading], axis=1)
    assert np.all(np.diff(mags) <= 1e-12)
    assert mags[0] > 1.9 and mags[len(mags) // 2] < 1.9
    gone = ticks > t_model + render.stale_s + render.fade_s + 1e-3
    assert np.all(forces[gone] == 0.0)
    # A new model brings the force back.
    leader.on_impedance(0.4, _impedance(1, 0.4))
    for k in range(400, 450):
        f, _ = leader.step(k * 1e-3, _state(k * 1e-3))
    np.testing.assert_allclose(f, expected, atol=1e-12)


def test_leader_takes_nothing_from_a_follower_whose_token_went_until_one_is_back() -> None:
    render = RenderConfig()
    leader = LeaderPipeline(LeaderConfig(render=render))
    leader.on_impedance(0.0, _impedance(500, 0.0))
    for k in range(50):
        f, _ = leader.step(k * 1e-3, _state(k * 1e-3))
    assert np.linalg.norm(f) > 1.9
    leader.on_follower_lost(0.05)
    # A model the gone follower sent before its end, taken after it: left unused, the fade goes on.
    leader.on_impedance(0.051, _impedance(501, 0.051))
    for k in range(51, 51 + int((render.fade_s + 0.01) / 1e-3)):
        f, _ = leader.step(k * 1e-3, _state(k * 1e-3))
    assert np.array_equal(f, np.zeros(3)) and leader.from_lost_follower["impedance"] == 1
    # A restarted follower counts from 0 again: once its token is back, its models are taken.
    leader.on_follower_back()
    leader.on_impedance(0.2, _impedance(0, 0.2))
    for k in range(200, 230):
        f, _ = leader.step(k * 1e-3, _state(k * 1e-3))
    assert np.linalg.norm(f) > 1.9 and leader.impedance_filter.dropped_out_of_order == 0


def test_leader_takes_a_restarted_follower_whose_token_it_never_saw_change() -> None:
    """As the follower does for a new console: Zenoh aggregates tokens by key, so a follower
    restarted while the old one's token lingers makes no new token. Once the model in use is
    stale, the new follower's (seq back at 0, stamps newer) is taken; a replay of the old one's
    (older stamps) is not."""
    render = RenderConfig()
    leader = LeaderPipeline(LeaderConfig(render=render))
    for k in range(20):
        leader.on_impedance(k * 0.01, _impedance(500 + k, k * 0.01))
    leader.on_impedance(0.2, _impedance(0, 0.2))  # fresh model still in use: dropped
    assert leader.impedance_filter.dropped_out_of_order == 1
    late = 0.19 + render.stale_s + 0.01
    leader.on_impedance(late, _impedance(1, late))
    assert leader.impedance_filter.restarts == 1 and leader.model_age_s(late) == 0.0
    stale_again = late + render.stale_s + 0.01
    leader.on_impedance(stale_again, _impedance(510, 0.1))  # the old follower's, replayed
    assert leader.impedance_filter.dropped_out_of_order == 2 and leader.model_age_s(stale_again) > render.stale_s


def test_leader_force_follows_the_handle_through_the_model() -> None:
    leader = LeaderPipeline(LeaderConfig())
    leader.on_impedance(0.0, _impedance(0, 0.0, _spring_model(reference=(0.0, 0.0, -0.002))))
    for k in range(60):
        f, _ = leader.step(k * 1e-3, _state(k * 1e-3, pos=(0.0, 0.0, -0.005)))
    np.testing.assert_allclose(f, [0.0, 0.0, 6.0], atol=1e-12)  # u = -3 mm from the reference
    # Released handle: the presence gate drops the force at once.
    f, _ = leader.step(0.06, _state(0.06, pos=(0.0, 0.0, -0.005), held=False))
    assert np.array_equal(f, np.zeros(3))


def test_leader_motion_message_decodes_with_increasing_seq_and_clutch() -> None:
    leader = LeaderPipeline(LeaderConfig())
    seqs = []
    for k in range(50):
        t = k * 1e-3
        held = (k // 7) % 2 == 0
        pos = (0.001 * k, -0.0005 * k, 0.002)
        _, data = leader.step(t, _state(t, pos=pos, held=held))
        msg = protocol.decode(data, protocol.MotionMsg)
        assert msg.clutch == (not held)
        assert msg.held == held
        np.testing.assert_allclose(msg.pos_m, pos, atol=1e-15)
        assert msg.stamp_ns == int(round(t * 1e9))
        seqs.append(msg.seq)
    assert seqs == list(range(50))


def test_leader_dfr_renders_the_received_force() -> None:
    render = RenderConfig()
    leader = LeaderPipeline(LeaderConfig(method=FeedbackMethod.DFR, render=render))
    measured = (1.0, -0.5, 0.3)
    f, _ = leader.step(0.0, _state(0.0))
    assert np.array_equal(f, np.zeros(3))
    leader.on_force(0.0, protocol.encode(protocol.ForceMsg(seq=0, stamp_ns=1, force_n=measured)))
    forces = []
    for k in range(1, 40):
        t = k * 1e-3
        # refreshed every tick, as the follower's 1 kHz stream does
        leader.on_force(t, protocol.encode(protocol.ForceMsg(seq=k, stamp_ns=int(t * 1e9), force_n=measured)))
        f, _ = leader.step(t, _state(t, held=(k % 2 == 0)))  # DFR has no presence gate
        forces.append(f)
    assert np.linalg.norm(forces[0]) <= render.max_rise_n_s * 1e-3 + 1e-12  # rate limited
    np.testing.assert_allclose(forces[-1], measured, atol=1e-12)
    # Never models in DFR: an impedance message changes nothing.
    leader.on_impedance(0.04, _impedance(0, 0.04))
    leader.on_force(0.04, protocol.encode(protocol.ForceMsg(seq=100, stamp_ns=101, force_n=measured)))
    f, _ = leader.step(0.04, _state(0.04))
    np.testing.assert_allclose(f, measured, atol=1e-12)


def test_leader_drops_replayed_and_counts_invalid_messages() -> None:
    leader = LeaderPipeline(LeaderConfig())
    leader.on_impedance(0.0, _impedance(5, 0.0, _spring_model(k=-2.0)))
    leader.on_impedance(0.001, _impedance(3, 0.001, _spring_model(k=-4.0)))  # replayed
    leader.on_impedance(0.002, _impedance(5, 0.002, _spring_model(k=-4.0)))  # repeated
    leader.on_impedance(0.003, b"not msgpack at all")
    assert leader.impedance_filter.dropped_out_of_order == 2
    assert leader.impedance_filter.invalid == 1
    for k in range(50):
        f, _ = leader.step(k * 1e-3, _state(k * 1e-3))
    np.testing.assert_allclose(f, [0.0, 0.0, 2.0], atol=1e-12)  # still the seq-5 model (k = -2)

    dfr = LeaderPipeline(LeaderConfig(method=FeedbackMethod.DFR))
    dfr.on_force(0.0, protocol.encode(protocol.ForceMsg(seq=2, stamp_ns=2, force_n=(0.0, 1.0, 0.0))))
    dfr.on_force(0.001, protocol.encode(protocol.ForceMsg(seq=1, stamp_ns=1, force_n=(0.0, -3.0, 0.0))))
    assert dfr.force_filter.dropped_out_of_order == 1
    for k in range(50):
        f, _ = dfr.step(k * 1e-3, _state(k * 1e-3))
        if k % 10 == 0:  # keep it fresh with newer copies of the same force
            dfr.on_force(k * 1e-3, protocol.encode(protocol.ForceMsg(seq=3 + k, stamp_ns=3 + k, force_n=(0.0, 1.0, 0.0))))
    np.testing.assert_allclose(f, [0.0, 1.0, 0.0], atol=1e-12)


# --------------------------------------------------------------------------- change-triggered publication


def test_perceptibly_different_follows_the_force_jnd() -> None:
    from shared.nima import AxisModel, ImpedanceModel, perceptibly_different

    def model(k: float) -> ImpedanceModel:
        axis = AxisModel(1, np.array([k, 0.0, 0.0]), np.array([-0.005, -0.01, -0.1]), np.zeros(3), -10.0, 10.0, 0.0)
        return ImpedanceModel(axes=(axis, axis, axis))

    base = model(-1.0)  # 5 N at the edge of the support
    assert perceptibly_different(base, None)
    assert not perceptibly_different(model(-1.05), base)  # 5 % stiffer: below an 8 % JND
    assert perceptibly_different(model(-1.12), base)  # 12 %: felt
    other_anchor = ImpedanceModel(axes=base.axes, reference_pos_m=np.array([0.0, 0.0, 0.001]))
    assert perceptibly_different(other_anchor, base)


def test_change_triggered_publication_sends_fewer_models_with_a_keepalive() -> None:
    fixed_world, fixed = _follower(publish="fixed")
    change_world, change = _follower(publish="change")
    for pipe in (fixed, change):
        for k in range(2000):  # 1 s: rest, then press into the tissue and hold
            t = (k + 1) / 2000
            pos = (0.0, 0.0, -0.010 - 0.004 * min(max(t - 0.3, 0.0) / 0.3, 1.0))
            pipe.on_motion(t, _motion(k, t, pos))
    out_fixed = _run_follower(fixed_world, fixed, 1.0)
    out_change = _run_follower(change_world, change, 1.0)
    assert fixed.stream_counts.models == change.stream_counts.models
    sent_change = [t for t, kind, _ in out_change if kind == "impedance"]
    assert len(sent_change) < len([1 for _, kind, _ in out_fixed if kind == "impedance"])
    assert np.max(np.diff(sent_change)) <= change.config.keepalive_s + 0.0105  # never quiet for longer


# --------------------------------------------------------------------------- hand–eye coordination


def _moving_state(t_s: float, pos, vel=(0.0, 0.0, 0.0), held: bool = True) -> DeviceState:
    return DeviceState(t_s=t_s, pos_m=np.array(pos, dtype=float), vel_m_s=np.array(vel, dtype=float),
                       quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), grip=0.0, held=held)


def test_leader_hand_eye_maps_motion_into_the_camera_view_and_force_back() -> None:
    from leader.mapping import HandEyeConfig, device_to_base_rotation
    from shared.geometry import quat_from_matrix

    rng = np.random.default_rng(4)
    camera_rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    camera_rot *= np.sign(np.linalg.det(camera_rot))  # a proper rotation
    hand_eye = HandEyeConfig(motion_scale=0.5, force_gain=0.8)
    leader = LeaderPipeline(LeaderConfig(method=FeedbackMethod.DFR, hand_eye=hand_eye,
                                         camera_quat_wxyz=tuple(quat_from_matrix(camera_rot))))
    r_bd = device_to_base_rotation(hand_eye, camera_rot)
    measured = np.array([0.4, -1.0, 2.0])  # on the tool, follower base frame
    right = np.array([0.0, 1.0, 0.0])  # the handle moves right (device y)
    sent = []
    for k in range(300):
        t = k * 1e-3
        leader.on_force(t, protocol.encode(protocol.ForceMsg(seq=k, stamp_ns=k + 1, force_n=tuple(measured))))
        held = not 100 <= k < 150  # let go for 50 ms: the clutch
        device_force, motion = leader.step(t, _moving_state(t, 0.01 * k * 1e-3 * right * 10, 0.1 * right, held))
        sent.append(protocol.decode(motion, protocol.MotionMsg))
    pos = np.array([m.pos_m for m in sent])
    # While held, the tool moves along the camera's "right", half as far as the hand.
    # (Positions and velocities travel as float32: 6e-8 relative.)
    np.testing.assert_allclose(pos[99] - pos[0], 0.5 * r_bd @ (0.01 * 99e-3 * right * 10), atol=1e-8)
    np.testing.assert_allclose(sent[50].vel_m_s, 0.5 * r_bd @ (0.1 * right), atol=1e-8)
    # The clutch: the tool holds while the hand moves on, then resumes from there without a jump.
    np.testing.assert_allclose(pos[100:150], np.repeat(pos[99:100], 50, axis=0), atol=1e-15)
    assert np.linalg.norm(pos[151] - pos[150]) < 2 * np.linalg.norm(pos[99] - pos[98]) + 1e-15
    # The force comes back through the transposed chain, times the gain.
    np.testing.assert_allclose(leader.force_n, measured, atol=1e-6)  # a float32 force
    np.testing.assert_allclose(device_force, 0.8 * r_bd.T @ leader.force_n, atol=1e-12)
    leader.mapping.force_gain = 0.0
    device_force, _ = leader.step(0.3, _moving_state(0.3, pos[-1], held=True))
    np.testing.assert_array_equal(device_force, np.zeros(3))


def test_leader_without_hand_eye_passes_motion_and_force_through() -> None:
    leader = LeaderPipeline(LeaderConfig(method=FeedbackMethod.DFR))
    for k in range(60):
        leader.on_force(k * 1e-3, protocol.encode(protocol.ForceMsg(seq=k, stamp_ns=k + 1, force_n=(0.0, 0.5, 1.0))))
        force, motion = leader.step(k * 1e-3, _moving_state(k * 1e-3, (0.001 * k, 0.0, 0.0), (1.0, 0.0, 0.0)))
    msg = protocol.decode(motion, protocol.MotionMsg)
    np.testing.assert_allclose(msg.pos_m, (0.059, 0.0, 0.0))
    np.testing.assert_array_equal(force, leader.force_n)
    with pytest.raises(ValueError, match="unit quaternion"):
        LeaderConfig(camera_quat_wxyz=(1.0, 1.0, 0.0, 0.0))


def test_a_model_never_ends_its_window_after_its_stamp_on_the_wall_clock() -> None:
    """The services stamp with the wall clock, read when the message is made: the window's end
    (its newest sample) must still come out at or before the stamp, or latency reads negative."""
    import time

    world = SurgicalWorld(WorldConfig(), seed=1)
    cfg = WorldConfig()
    pipe = FollowerPipeline(FollowerConfig(), NominalCompensation(cfg.tool_mass_kg, cfg.trocar), stamp_ns=lambda _t: time.time_ns())
    msgs = [protocol.decode(p, protocol.ImpedanceMsg) for _, kind, p in _run_follower(world, pipe, 0.5) if kind == "impedance"]
    assert msgs and all(m.window_end_ns <= m.stamp_ns for m in msgs)
    assert all(m.stamp_ns - m.window_end_ns < 10_000_000 for m in msgs), "the newest sample is the one just taken"


def test_the_leader_counts_the_orders_of_the_models_it_accepts() -> None:
    leader = LeaderPipeline(LeaderConfig())
    assert leader.order_histogram == [0] * 5
    for seq in range(3):
        leader.on_impedance(seq * 0.01, _impedance(seq, seq * 0.01))
    leader.on_impedance(0.05, _impedance(1, 0.05))  # out of order: dropped, not counted
    leader.on_impedance(0.06, b"\x00junk")  # invalid: not counted
    assert leader.order_histogram == [9, 0, 0, 0, 0]


def test_a_model_naming_a_lost_law_is_not_applied() -> None:
    """The follower names an unchanged law by the seq of the message that carried it; when that
    message was lost, the leader keeps the model it had (and its staleness clock) and counts it."""
    from dataclasses import replace as dc_replace

    from tests.test_protocol import LAW

    leader = LeaderPipeline(LeaderConfig())
    with_law = dc_replace(protocol.impedance_msg(_spring_model(), seq=1, stamp_ns=10**9, window_end_ns=10**9),
                          motion_def="contact_onset", memory=LAW)
    leader.on_impedance(0.0, protocol.encode(with_law))
    first = leader.model
    assert first is not None and first.memory is not None
    naming_lost = dc_replace(with_law, seq=3, stamp_ns=2 * 10**9, memory=None, law_seq=2)  # seq 2 never arrived
    leader.on_impedance(0.05, protocol.encode(naming_lost))
    assert leader.model is first and leader.laws.missing == 1
    naming_held = dc_replace(naming_lost, seq=4, stamp_ns=naming_lost.stamp_ns + 10**6, law_seq=1)
    leader.on_impedance(0.06, protocol.encode(naming_held))
    assert leader.model is not first and leader.model.memory is not None and leader.laws.missing == 1


def test_in_the_lab_the_follower_names_unchanged_laws_and_the_leader_completes_them(monkeypatch) -> None:
    import leader.pipeline as lp
    from nima_app.lab import LabConfig, run_lab
    from nima_app.scenario import PegTransfer

    received, leaders = [], []
    on_impedance = lp.LeaderPipeline.on_impedance

    def spy(self, t_s, data):
        received.append(protocol.decode(data, protocol.ImpedanceMsg))
        leaders.append(self)
        return on_impedance(self, t_s, data)

    monkeypatch.setattr(lp.LeaderPipeline, "on_impedance", spy)
    run_lab(LabConfig(method="nima+memory"), PegTransfer(end_s=4.0, release_s=3.5))
    named = [m for m in received if m.law_seq is not None]
    full = {m.seq for m in received if m.memory is not None}
    assert len(named) > 20 and len(full) > 5
    assert all(m.law_seq in full for m in named), "every named law was sent in full"
    # A lost law is replaced within the refresh period (plus at most one keep-alive interval).
    stamps = np.array([m.stamp_ns for m in received if m.memory is not None]) * 1e-9
    assert np.max(np.diff(stamps)) <= 0.1 + 0.05 + 0.011
    assert leaders[-1].laws.missing == 0  # a loss-free link: every model applied
