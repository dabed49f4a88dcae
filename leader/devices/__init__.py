"""Haptic devices of the leader: one small protocol, the simulated handle beside the real ones.

``base`` holds the protocol (``HapticDevice``), the state a device reports (``DeviceState``)
and the force guard every device applies at its boundary (``safe_force``). ``sim`` is a
physics model of an Omega.7-class handle held by a simulated hand, the drop-in for tests and
for running the leader without hardware.
"""
