"""Every Zenoh key expression of the system, in one place.

Layout (``<arm>`` names one leader/follower pair, e.g. ``left`` or ``psm1``)::

    nima/<arm>/motion         leader -> follower   MotionMsg, 1 kHz
    nima/<arm>/impedance      follower -> leader   ImpedanceMsg, ~100 Hz
    nima/<arm>/force          follower -> any      ForceMsg, 1 kHz (optional)
    nima/<arm>/status/<role>  each side -> any     StatusMsg, 1-10 Hz, one key per sender
    nima/<arm>/alive/<role>   liveliness token     presence of "leader" / "follower"
    nima/estop                any -> all followers emergency stop, for every arm at once

The arm is its own key chunk so that one arm's traffic can be selected, recorded or routed with a
single wildcard (``nima/left/**``) and all arms' status with ``nima/*/status/*``. Each side
reports on a key of its own, so that a receiver filtering ``seq`` per key sees one counter. Names are checked
here, once, because a ``/`` or a wildcard character smuggled into an arm name would silently turn
a publisher into one that writes on, or a subscriber into one that hears, other arms' keys.
See ``docs/protocol.md`` for the messages carried on each key.
"""

from __future__ import annotations

import re

PREFIX = "nima"
ESTOP = f"{PREFIX}/estop"
ROLES = ("leader", "follower")

# Lowercase only, so that "Left" and "left" cannot name two arms that look the same to a person;
# no "/", "*", "$", "#", "?" since Zenoh gives those meaning inside a key expression.
_NAME = re.compile(r"[a-z0-9_-]+")


def _arm(arm: str) -> str:
    if not isinstance(arm, str) or _NAME.fullmatch(arm) is None:
        raise ValueError(
            f"invalid arm name {arm!r}: use one or more lowercase letters, digits, '-' or '_'"
        )
    return arm


def motion(arm: str) -> str:
    """Key of the leader's motion commands for ``arm``."""
    return f"{PREFIX}/{_arm(arm)}/motion"


def impedance(arm: str) -> str:
    """Key of the follower's identified impedance parameters for ``arm``."""
    return f"{PREFIX}/{_arm(arm)}/impedance"


def force(arm: str) -> str:
    """Key of the follower's measured tip force for ``arm``."""
    return f"{PREFIX}/{_arm(arm)}/force"


def status(arm: str, role: str) -> str:
    """Key on which ``role`` ("leader" or "follower") of ``arm`` publishes its health."""
    return f"{PREFIX}/{_arm(arm)}/status/{_role(role)}"


def every_status(arm: str) -> str:
    """Key expression of both sides' health on ``arm``."""
    return f"{PREFIX}/{_arm(arm)}/status/*"


def alive(arm: str, role: str) -> str:
    """Liveliness key of ``role`` ("leader" or "follower") on ``arm``.

    The role must be one of ``ROLES``: a misspelt role would declare a token nobody watches, and
    the other side would treat a live peer as gone.
    """
    return f"{PREFIX}/{_arm(arm)}/alive/{_role(role)}"


def _role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"invalid role {role!r}: expected one of {ROLES}")
    return role
