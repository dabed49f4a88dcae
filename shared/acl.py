"""Who may do what on the wire once every link is mutual TLS: zenoh's access control, matched by
the common name of the certificate a peer presented.

TLS alone admits every holder of a certificate the project's CA issued — a monitor's as much as
the console's — and any of them could then command the arm. ``shared.transport`` therefore
applies one of these rule sets (default: deny) to every session that has TLS configured, however
it was configured, and refuses to open such a session without one:

* a **follower** takes motion commands (``nima/*/motion``) only from peers whose certificate
  names a leader (``leader`` by default), and models, forces and status go out to anyone
  authenticated, who may watch;
* a **leader** takes models and forces (``nima/*/impedance``, ``nima/*/force``) only from its
  followers (``follower`` by default), so a watcher cannot push a force into the surgeon's hand;
* a **monitor** takes every key only from the role that may publish it: motion, the leader's
  status and token from a leader's certificate; models, forces, the follower's status and token
  from a follower's; it publishes nothing but ``nima/estop``;
* an **estop** sender only publishes ``nima/estop``;
* presence is guarded like the streams it vouches for: a follower takes ``nima/*/alive/leader``
  only from a leader's certificate and a leader takes ``nima/*/alive/follower`` only from a
  follower's, because a token coming back resets the receiver's sequence filters (a restarted
  peer counts from 0 again), and a watcher that could declare one could reset them at will and
  replay; each side's own token goes out to everyone;
* everyone may stop (``nima/estop``, fail-safe) and subscribe; a service takes status from anyone
  (it reads none), a monitor only from the role whose status it is.
"""

from __future__ import annotations

from shared import keys

WATCH = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "declare_queryable", "query", "reply"]
"""The messages that subscribe or query: allowed for every authenticated peer."""

ROLES = ("follower", "leader", "monitor", "estop")
"""The programs that open a session, each with its own rules."""

DEFAULT_LEADERS = ("leader",)
"""Certificate common names taken as a leader's (may command a follower), unless configured."""
DEFAULT_FOLLOWERS = ("follower",)
"""Certificate common names taken as a follower's (may feed a leader), unless configured."""


def _every_arm(kind: str) -> str:
    return f"{keys.PREFIX}/*/{kind}"


def _rule(rule_id: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": key_exprs}


def _names(what: str, names: tuple[str, ...] | None, default: tuple[str, ...]) -> list[str]:
    chosen = list(names or default)
    if not all(isinstance(cn, str) and cn for cn in chosen):
        raise ValueError(f"{what} certificate names must be non-empty strings, got {names!r}")
    return chosen


def _published_by(role: str) -> list[str]:
    """The keys only ``role`` may publish (its streams and its status), for a receiver's ingress."""
    streams = [_every_arm("motion")] if role == "leader" else [_every_arm("impedance"), _every_arm("force")]
    return streams + [_every_arm(f"status/{role}")]


def access_control(role: str, leaders: tuple[str, ...] | None = None, followers: tuple[str, ...] | None = None) -> dict:
    """The ``access_control`` section of ``role``'s zenoh configuration (``ROLES``).

    ``leaders`` / ``followers``: the certificate common names taken as a leader's and as a
    follower's (``DEFAULT_LEADERS``, ``DEFAULT_FOLLOWERS`` when None or empty)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    cns = {"leader": _names("leader", leaders, DEFAULT_LEADERS), "follower": _names("follower", followers, DEFAULT_FOLLOWERS)}
    rules = [_rule("stop", ["ingress", "egress"], ["put"], [keys.ESTOP]),
             _rule("watch", ["ingress", "egress"], WATCH, [f"{keys.PREFIX}/**"])]
    everyone = ["stop", "watch"]
    trusted: dict[str, list[str]] = {}  # a peer role -> the rules its certificate names get
    if role in ("follower", "leader"):
        peer = "leader" if role == "follower" else "follower"
        streams_in = [k for k in _published_by(peer) if "/status/" not in k]
        streams_out = [k for k in _published_by(role) if "/status/" not in k]
        rules += [
            _rule("from the peer", ["ingress"], ["put", "delete"], streams_in),
            _rule("peer presence", ["ingress"], ["liveliness_token"], [_every_arm(f"alive/{peer}")]),
            _rule("send", ["egress"], ["put"], streams_out),
            _rule("own presence", ["egress"], ["liveliness_token"], [_every_arm(f"alive/{role}")]),
            _rule("status", ["ingress", "egress"], ["put"], [_every_arm("status/*")]),
        ]
        everyone += ["send", "own presence", "status"]
        trusted[peer] = ["from the peer", "peer presence"]
    elif role == "monitor":
        for source in ("leader", "follower"):
            rules += [_rule(f"from a {source}", ["ingress"], ["put", "delete"], _published_by(source)),
                      _rule(f"{source} presence", ["ingress"], ["liveliness_token"], [_every_arm(f"alive/{source}")])]
            trusted[source] = [f"from a {source}", f"{source} presence"]
    subjects = [{"id": f"{source}s", "cert_common_names": cns[source]} for source in trusted] + [{"id": "authenticated"}]
    policies = [{"id": f"{source}s", "rules": rule_ids, "subjects": [f"{source}s"]} for source, rule_ids in trusted.items()]
    policies.append({"id": "every peer", "rules": everyone, "subjects": ["authenticated"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
