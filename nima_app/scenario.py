"""The FLS peg-transfer task of the thesis as an operator's intended hand motion.

Leader frame: metres, z up, origin at the workspace centre; the tip sits 10 mm above the tissue
when the handle is there (``WorldConfig.home_tip_m``), so the tissue surface is at z = −10 mm.
The hand's *intended* path is scripted; where the handle actually goes depends on the force
rendered against the hand, so the loop is closed.

Phases (thesis §2.3.3): ``free`` — motion without contact, towards the peg; ``contact`` —
motion with contact: press on the peg's soft pad and grasp it, carry it to the second pole,
press it down there and let go of the peg; ``released`` — contact without motion: the surgeon
lets go of the handle while the tool still rests on the tissue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from follower.world import smootherstep

PHASES = ("free", "contact", "released")
SURFACE_Z_M = -0.010


def intended_motion(position, t_s: float, holding: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """(position, velocity, acceleration, holding) at ``t_s`` of a scripted ``position(t)``,
    which gives the three coordinates, the derivatives by central differences. In plain floats:
    the simulated hand asks twice a tick, and numpy on 3-vectors costs more in calls than in
    arithmetic (the same operations in the same order, so the same numbers)."""
    h = 1e-4
    p0, p1, p2 = position(t_s - h), position(t_s), position(t_s + h)
    vel = [(b - a) / (2 * h) for a, b in zip(p0, p2)]
    acc = [(c - 2 * b + a) / (h * h) for a, b, c in zip(p0, p1, p2)]
    return np.array(p1, dtype=float), np.array(vel), np.array(acc), holding


@dataclass(frozen=True)
class PegTransfer:
    """Times in seconds; depths are the hand's intent below the surface (the reached depth is
    less: the rendered force pushes back on the hand)."""

    rest_s: float = 0.5
    free_end_s: float = 2.0
    carry_start_s: float = 4.5
    carry_end_s: float = 5.3
    release_s: float = 8.0
    end_s: float = 10.0
    grasp_s: float = 3.2
    ungrasp_s: float = 7.2
    transfer_x_m: float = 0.03
    settle_s: float = 0.6
    """The hand comes to rest in contact over this time before it lets go."""

    @property
    def duration_s(self) -> float:
        return self.end_s

    def phase(self, t_s: float) -> str:
        if t_s < self.free_end_s:
            return "free"
        return "contact" if t_s < self.release_s else "released"

    def phase_index(self, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s)
        return np.where(t_s < self.free_end_s, 0, np.where(t_s < self.release_s, 1, 2))

    def grip(self, t_s: float) -> float:
        return 1.0 if self.grasp_s <= t_s < self.ungrasp_s else 0.0

    def holding(self, t_s: float) -> bool:
        return t_s < self.release_s

    def position(self, t_s: float) -> np.ndarray:
        """The intended handle position [m] at t."""
        return np.array(self._xyz(t_s))

    def _xyz(self, t_s: float) -> tuple[float, float, float]:
        t = float(t_s)
        if t < self.rest_s:
            return (0.0, 0.0, 0.0)
        if t < self.free_end_s:  # sweep above the board, then come down over pole A
            tf = t - self.rest_s
            span = self.free_end_s - self.rest_s
            fade = smootherstep(tf / 0.4) * (1.0 - smootherstep((tf - (span - 0.5)) / 0.5))
            return (0.012 * math.sin(2 * math.pi * 0.8 * tf) * fade, 0.008 * math.sin(2 * math.pi * 0.55 * tf) * fade,
                    SURFACE_Z_M * smootherstep(tf / span))
        if t < self.carry_start_s:  # press on pad A and grasp
            return self._press(t - self.free_end_s, x0=0.0, phase=0.0)
        if t < self.carry_end_s:  # lift and carry to pole B, blending one pressing motion into the next
            s = smootherstep((t - self.carry_start_s) / (self.carry_end_s - self.carry_start_s))
            start = self._press(t - self.free_end_s, x0=0.0, phase=0.0)
            end = self._press(t - self.carry_end_s, x0=self.transfer_x_m, phase=1.3)
            lift = (0.0, 0.0, 0.012 * math.sin(math.pi * s) ** 2)
            return tuple((1 - s) * a + s * b + c for a, b, c in zip(start, end, lift))
        # Press the peg down on pad B, then come to rest in contact before letting go.
        stop_s, still_s = self.release_s - self.settle_s, self.release_s - 0.1
        w = smootherstep((t - stop_s) / (still_s - stop_s))
        moving = self._press(min(t, self.release_s) - self.carry_end_s, x0=self.transfer_x_m, phase=1.3)
        resting = self._press(stop_s - self.carry_end_s, x0=self.transfer_x_m, phase=1.3)
        return tuple((1 - w) * a + w * b for a, b in zip(moving, resting))

    def _press(self, tc: float, x0: float, phase: float) -> tuple[float, float, float]:
        ramp = smootherstep(tc / 0.5)  # zero before the press starts (tc < 0)
        depth = 0.003 + ramp * (0.007 + 0.004 * math.sin(2 * math.pi * 0.9 * tc + phase) + 0.0015 * math.sin(2 * math.pi * 2.1 * tc))
        return (x0 + ramp * 0.004 * math.sin(2 * math.pi * 0.6 * tc + phase),
                ramp * 0.003 * math.sin(2 * math.pi * 0.45 * tc + 1.0 + phase),
                SURFACE_Z_M + 0.003 - depth)

    def path(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """(position, velocity, acceleration, holding) for the simulated hand."""
        return intended_motion(self._xyz, t_s, self.holding(t_s))


@dataclass(frozen=True)
class PressAndHold:
    """Come down onto the tissue, press to ``depth_m`` and then hold the handle still in
    contact, never letting go: the surgeon who keeps a retractor on tissue. The fault tests use
    it to break a link while the hand rests in contact."""

    rest_s: float = 0.5
    free_end_s: float = 1.5
    press_s: float = 1.0
    depth_m: float = 0.005
    end_s: float = 60.0
    release_s: float = float("inf")

    @property
    def duration_s(self) -> float:
        return self.end_s

    def phase(self, t_s: float) -> str:
        return "free" if t_s < self.free_end_s else "contact"

    def phase_index(self, t_s: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(t_s) < self.free_end_s, 0, 1)

    def grip(self, t_s: float) -> float:
        return 0.0

    def holding(self, t_s: float) -> bool:
        return True

    def position(self, t_s: float) -> np.ndarray:
        down = smootherstep((t_s - self.rest_s) / (self.free_end_s - self.rest_s))
        press = smootherstep((t_s - self.free_end_s) / self.press_s)
        return np.array([0.0, 0.0, SURFACE_Z_M * down - self.depth_m * press])

    def path(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """(position, velocity, acceleration, holding) for the simulated hand."""
        return intended_motion(self.position, t_s, True)


SCENARIOS = {"peg-transfer": PegTransfer, "press-and-hold": PressAndHold}
