"""Who may do what on the wire once every link is mutual TLS: zenoh's access control, matched by
the common name of the certificate a peer presented.

TLS alone admits every holder of a certificate the project's CA issued — a monitor's as much as
the console's — and any of them could then command the arm. With these rules (default: deny):

* a **follower** takes motion commands (``nima/*/motion``) only from peers whose certificate
  names a commander (``leader`` by default), and models, forces and status go out to anyone
  authenticated, who may watch;
* a **leader** takes models and forces (``nima/*/impedance``, ``nima/*/force``) only from its
  followers (``follower`` by default), so a watcher cannot push a force into the surgeon's hand;
* presence is guarded like the streams it vouches for: a follower takes ``nima/*/alive/leader``
  only from a commander's certificate and a leader takes ``nima/*/alive/follower`` only from a
  follower's, because a token coming back resets the receiver's sequence filters (a restarted
  peer counts from 0 again), and a watcher that could declare one could reset them at will and
  replay; each side's own token goes out to everyone;
* everyone may stop (``nima/estop``, fail-safe), publish status and subscribe.
"""

from __future__ import annotations

from shared import keys

WATCH = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "declare_queryable", "query", "reply"]
"""The messages that subscribe or query: allowed for every authenticated peer."""

DEFAULT_TRUSTED = {"follower": ("leader",), "leader": ("follower",)}
"""Whose certificates may command a follower / feed a leader, unless configured otherwise."""


def access_control(role: str, trusted_cns: tuple[str, ...] | None = None) -> dict:
    """The ``access_control`` section of a follower's or a leader's zenoh configuration."""
    if role not in DEFAULT_TRUSTED:
        raise ValueError(f"role must be follower or leader, got {role!r}")
    trusted = list(trusted_cns or DEFAULT_TRUSTED[role])
    if not trusted or not all(isinstance(cn, str) and cn for cn in trusted):
        raise ValueError(f"trusted certificate names must be non-empty strings, got {trusted_cns!r}")
    every_arm = lambda kind: f"{keys.PREFIX}/*/{kind}"  # noqa: E731
    peer = "leader" if role == "follower" else "follower"
    if role == "follower":
        guarded_in, sent_out = [every_arm("motion")], [every_arm("impedance"), every_arm("force")]
    else:
        guarded_in, sent_out = [every_arm("impedance"), every_arm("force")], [every_arm("motion")]
    rules = [
        {"id": "guarded", "permission": "allow", "flows": ["ingress"], "messages": ["put", "delete"], "key_exprs": guarded_in},
        {"id": "peer presence", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
         "key_exprs": [every_arm(f"alive/{peer}")]},
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": ["put"], "key_exprs": sent_out},
        {"id": "own presence", "permission": "allow", "flows": ["egress"], "messages": ["liveliness_token"],
         "key_exprs": [every_arm(f"alive/{role}")]},
        {"id": "stop", "permission": "allow", "flows": ["ingress", "egress"], "messages": ["put"], "key_exprs": [keys.ESTOP]},
        {"id": "status", "permission": "allow", "flows": ["ingress", "egress"], "messages": ["put"], "key_exprs": [every_arm("status/*")]},
        {"id": "watch", "permission": "allow", "flows": ["ingress", "egress"], "messages": WATCH, "key_exprs": [f"{keys.PREFIX}/**"]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "trusted", "cert_common_names": trusted}, {"id": "authenticated"}],
        "policies": [
            {"id": "trusted peers", "rules": ["guarded", "peer presence"], "subjects": ["trusted"]},
            {"id": "every peer", "rules": ["send", "own presence", "stop", "status", "watch"], "subjects": ["authenticated"]},
        ],
    }
