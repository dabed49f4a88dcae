"""The leader's motion deadband (leader/motion_deadband.py): what is sent, what is not, and
that the flags and the keep-alive always go out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from leader.motion_deadband import DeadbandConfig, MotionDeadband

QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def _send(band: MotionDeadband, t: float, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), quat=QUAT, grip=0.0, clutch=False, held=True) -> bool:
    return band.should_send(t, np.array(pos), np.array(vel), np.array(quat), grip, clutch, held)


def test_off_sends_every_sample() -> None:
    band = MotionDeadband(DeadbandConfig(position_m=0.0))
    assert all(_send(band, k * 1e-3) for k in range(100)) and band.suppressed == 0


def test_by_default_it_applies_only_while_the_model_has_a_law() -> None:
    band = MotionDeadband(DeadbandConfig())
    assert all(band.should_send(k * 1e-3, np.zeros(3), np.zeros(3), np.array(QUAT), 0.0, False, True, law=False)
               for k in range(100))
    sent = [k for k in range(100, 200) if _send(band, k * 1e-3)]
    assert sent == [100, 150], "with a law: the first sample, then the keep-alive"
    always = MotionDeadband(DeadbandConfig(when="always"))
    assert [k for k in range(100) if always.should_send(k * 1e-3, np.zeros(3), np.zeros(3), np.array(QUAT), 0.0,
                                                        False, True, law=False)] == [0, 50]


def test_a_still_hand_sends_only_the_keep_alive() -> None:
    band = MotionDeadband(DeadbandConfig(position_m=1e-4, keepalive_s=0.05))
    sent = [k for k in range(1000) if _send(band, k * 1e-3)]
    assert sent[0] == 0 and np.all(np.diff(sent) == 50), "the first sample, then every 50 ms"
    assert band.suppressed == 1000 - len(sent)


def test_moving_hand_is_sent_every_position_step() -> None:
    band = MotionDeadband(DeadbandConfig(position_m=1e-4))
    t = np.arange(0, 0.2, 1e-3)
    x = 0.02 * t  # 20 mm/s: 0.1 mm every 5 ms
    sent = [k for k in range(len(t)) if _send(band, t[k], pos=(x[k], 0, 0), vel=(0.02, 0, 0))]
    steps = np.diff(x[sent])
    assert np.all(steps > 1e-4 - 1e-12) and np.all(steps <= 1e-4 + 0.02 * 1e-3 + 1e-12), "never more than one tick past the band"
    assert 30 <= len(sent) <= 45


@pytest.mark.parametrize("change", [
    {"clutch": True}, {"held": False}, {"grip": 0.05}, {"vel": (0.01, 0.0, 0.0)},
    {"quat": (math.cos(0.01), math.sin(0.01), 0.0, 0.0)},  # 1.1° about x
])
def test_what_the_arm_must_know_at_once_is_sent_at_once(change: dict) -> None:
    band = MotionDeadband(DeadbandConfig(position_m=1e-3))
    assert _send(band, 0.0)
    assert not _send(band, 0.001)
    assert _send(band, 0.002, **change)


def test_a_keep_alive_too_slow_for_the_follower_is_refused() -> None:
    with pytest.raises(ValueError, match="keepalive_s"):
        DeadbandConfig(position_m=1e-4, keepalive_s=0.1)
    with pytest.raises(ValueError, match="position_m"):
        DeadbandConfig(position_m=-1.0)


def test_in_the_lab_the_arm_never_holds_for_want_of_a_command(monkeypatch) -> None:
    """A closed-loop run with the deadband: far fewer messages, every one valid, and once the
    commands flow the arm never meets one older than its 0.1 s staleness limit (it would hold)."""
    import follower.pipeline as fp
    from nima_app.lab import LabConfig, run_lab
    from nima_app.scenario import PegTransfer

    stale = []
    original = fp.FollowerPipeline.requested_target

    def watched(self, t_s):
        if self._command is not None and self.extractor.tared and t_s - self._command_t_s > self.config.stale_command_s:
            stale.append(t_s)
        return original(self, t_s)

    monkeypatch.setattr(fp.FollowerPipeline, "requested_target", watched)
    run = run_lab(LabConfig(deadband=DeadbandConfig(position_m=1e-4, when="always")), PegTransfer(end_s=3.0, release_s=2.9))
    assert stale == []
    sent, ticks = run.counters["to_follower"]["sent"], len(run.leader_t_s)
    assert 20 * 3.0 - 2 <= sent <= 0.4 * ticks
    assert run.counters["follower_invalid"] == 0
    assert np.all(np.isfinite(run.rendered_n)) and np.max(np.linalg.norm(run.rendered_n, axis=1)) <= 8.0
