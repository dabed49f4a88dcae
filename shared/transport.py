"""Zenoh sessions from the command line, with the flags of zenoh's own examples.

``--mode``, ``--connect``, ``--listen``, ``--config`` and ``--cfg KEY:VALUE`` mean what they
mean in zenoh-python's examples. Multicast scouting is off unless asked for: services name their
peers by explicit endpoints (containers and hospital networks rarely carry multicast), and two
services on one machine must not find strangers.

Mutual TLS (``--tls-ca``, ``--tls-cert``, ``--tls-key``, see ``docs/security.md``): every link is
``tls/``, both ends present a certificate issued by the private CA, and a peer without one never
gets a session, so it can neither publish motion nor read forces. A session is **secure** when TLS
is configured in any way: by those flags, by ``--require-tls``, or by a ``--config`` file or
``--cfg`` change that names a ``tls/`` or ``quic/`` endpoint or a TLS certificate, key or CA. A
secure session refuses to open with any non-``tls/`` endpoint, tells zenoh to accept and open TLS
links only (so one stray ``tcp/`` listener cannot reopen the door that TLS closes), gossips no
peers' addresses (it links only where it is told to), and applies its program's access rules
(``shared/acl.py``); without rules it refuses to open, so no way of starting a service leaves a
TLS link without them.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
from dataclasses import dataclass, field

import zenoh

from shared import keys, protocol

TLS_KEY = "transport/link/tls"
REAL_TIME_QUEUE_BATCHES = 16
REAL_TIME = {"express": False, "priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.DROP}
"""Publisher options of the control streams: ahead of other traffic, dropped rather than blocking.

Not ``express``: an express message is a batch of its own, so a link's queue of
``REAL_TIME_QUEUE_BATCHES`` holds only that many messages, 16 ms of 1 kHz motion. One peer that
stops reading for longer (a monitor kept off the CPU) then fills its queue, and every publish
waits zenoh's ``wait_before_drop`` (1 ms) before dropping for it, which slows the publishing loop
and, through it, the links to every other peer. Without ``express`` zenoh sends each message at
once while the link keeps up and gathers messages into batches only while it is backed up, so
the same queue holds seconds of motion. ``bench/bench_stalled_peer.py`` measures both: no extra
latency when the link keeps up, no loss on either link behind a peer stopped for 200 ms."""


SIZE_FILTER = [{"id": "nima message size", "flows": ["ingress"], "messages": ["put"], "key_exprs": [f"{keys.PREFIX}/**"],
                "size_limit": protocol.MAX_MESSAGE_BYTES}]
"""zenoh's ``low_pass_filter``: a sample on a ``nima/`` key with a payload larger than any valid
message is dropped as it arrives, in zenoh's own threads, so garbage of any size costs no
memory in a subscriber's ring and no time in a loop. Before ``--cfg``: overridable."""

MAX_REASSEMBLED_BYTES = 1 << 16
"""The largest message zenoh reassembles from fragments (its default: 1 GiB): a peer sending
messages of megabytes would otherwise make a service hold each whole before the size filter
drops it. Every message of the project's, and of zenoh's own, is far smaller. Before ``--cfg``:
overridable."""

RING_CAPACITY = 512
"""Samples a ``RingSubscriber`` holds: half a second of a 1 kHz stream, five times any staleness
limit (after 0.1 s the follower holds and the leader fades), so a loop the host starved comes
back to the newest commands and the count of what it missed. Taking a sample out costs 0.5–2 µs
on a 2-core host, so a drain of a full ring costs at most about 1 ms, whatever the rate it
filled at."""
DRAIN_KEEP = 4
"""Samples one ``drain`` hands on at most, the newest; the older ones it took are superseded.
Each stream's sender publishes at most one per millisecond (motion, force; models every 10 ms),
so more waiting at a tick than this is a backlog (the host kept the loop off the CPU) or a
flood, whose older samples the newest supersede anyway; reading, counting and decoding every one
(about 40 µs for a motion command on a 2-core host) would let a flood's rate set the tick's
cost."""


class RingSubscriber:
    """A subscriber whose samples zenoh keeps in a bounded ring (``zenoh.handlers.RingChannel``)
    in its own threads without running any Python: a loop drains it at the start of each tick, so
    delivering a sample never takes the GIL from the loop (a callback would, at any moment).

    A drain empties the ring, and what a tick does with the samples is bounded whatever their
    rate: only the newest ``keep`` are handed on (read, counted by seq, decoded), the older ones
    are counted as ``superseded`` and left unread, so a flood costs a tick at most the ring's
    capacity in cheap takes. Every sample taken is counted here, whoever sent it: ``taken ==
    superseded + handed on``. The ring itself overflows only when more than ``capacity``
    samples arrive between two drains (a loop kept off the CPU for half a second at 1 kHz); zenoh
    then drops the oldest without a count, so a drain that finds the ring full is counted
    (``full_drains``): some samples may have gone before it."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int = RING_CAPACITY) -> None:
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self.capacity = capacity
        self.taken = 0
        self.superseded = 0
        self.full_drains = 0

    def drain(self, on_payload, keep: int = DRAIN_KEEP, on_superseded=None) -> int:
        """Take every waiting sample, hand the newest ``keep`` payloads, oldest first, to
        ``on_payload(bytes)``, and count the rest (``on_superseded(n)``, if given, is told how
        many before the first is handed on). Returns how many were handed on."""
        samples = []
        while len(samples) < self.capacity:
            sample = self._subscriber.try_recv()
            if sample is None:
                break
            samples.append(sample)
        self.taken += len(samples)
        self.full_drains += len(samples) == self.capacity
        skipped = max(len(samples) - keep, 0)
        if skipped:
            self.superseded += skipped
            if on_superseded is not None:
                on_superseded(skipped)
        for sample in samples[skipped:]:
            on_payload(sample.payload.to_bytes())
        return len(samples) - skipped

    def counts(self) -> dict[str, int]:
        return {"taken": self.taken, "superseded": self.superseded, "full_drains": self.full_drains}

    def undeclare(self) -> None:
        self._subscriber.undeclare()


@dataclass(frozen=True)
class ZenohOptions:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    cfg: tuple[str, ...] = ()
    """``KEY:VALUE`` pairs, VALUE in JSON5, applied last."""
    multicast_scouting: bool = False
    extra: dict = field(default_factory=dict)
    tls_ca: str | None = None
    """The private CA's certificate (PEM): peers must present a certificate it issued."""
    tls_cert: str | None = None
    """This service's certificate (PEM), presented both when listening and when connecting."""
    tls_key: str | None = None
    """The private key of ``tls_cert`` (PEM)."""
    access_control: dict | None = None
    """zenoh's ``access_control`` section (``shared/acl.py``), applied when the session is secure
    (the module's docstring); a secure session without it refuses to open, unless a
    ``--config`` file brings its own."""
    require_tls: bool = False
    """Refuse to open unless mutual TLS is configured and every endpoint is ``tls/``; implied
    by the three ``tls_*`` files."""

    @property
    def tls(self) -> bool:
        return any((self.tls_ca, self.tls_cert, self.tls_key))


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", "-m", choices=("peer", "client"), default="peer", help="zenoh session mode (default peer)")
    g.add_argument("--connect", "-e", metavar="ENDPOINT", action="append", default=[], help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("--listen", "-l", metavar="ENDPOINT", action="append", default=[], help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--config", metavar="FILE", help="a zenoh configuration file (JSON5)")
    g.add_argument("--cfg", metavar="KEY:VALUE", action="append", default=[],
                   help="a configuration change, VALUE in JSON5, e.g. --cfg='transport/unicast/max_links:2' (repeatable)")
    g.add_argument("--multicast-scouting", action="store_true", help="let zenoh find peers by multicast (off by default)")
    t = parser.add_argument_group("zenoh mutual TLS (all three together; every endpoint must then be tls/, e.g. tls/0.0.0.0:7447). "
                                  "TLS set up by these, by --config or by --cfg alike makes the session secure: TLS links only, "
                                  "no gossip, and the program's access rules by certificate name (docs/security.md)")
    t.add_argument("--tls-ca", metavar="FILE", help="the private CA's certificate (PEM); peers must hold a certificate it issued")
    t.add_argument("--tls-cert", metavar="FILE", help="this service's certificate (PEM), used to listen and to connect")
    t.add_argument("--tls-key", metavar="FILE", help="the private key of --tls-cert (PEM)")
    t.add_argument("--require-tls", action="store_true",
                   help="refuse to start unless mutual TLS is configured (by --tls-*, --config or --cfg) and every endpoint "
                        "is tls/: a --config file that does not set it up is an error, not a session in the clear "
                        "(implied by --tls-*)")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    return ZenohOptions(mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen), config_file=args.config,
                        cfg=tuple(args.cfg), multicast_scouting=args.multicast_scouting,
                        tls_ca=getattr(args, "tls_ca", None), tls_cert=getattr(args, "tls_cert", None),
                        tls_key=getattr(args, "tls_key", None), require_tls=getattr(args, "require_tls", False))


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """A ``zenoh.Config`` from the options; a bad ``--cfg`` or TLS setting raises ValueError naming it.

    A session with TLS configured by ``--config`` or ``--cfg`` alone is secure as much as one
    started with ``--tls-*`` (the module's docstring): the configuration is built again with
    everything that implies."""
    if options.tls:
        return _build(options, "with --tls-*")
    if options.require_tls:
        return _build(options, "with --require-tls")
    conf = _build(options, None)
    if _configures_tls(conf, options.mode):
        return _build(options, "with TLS configured")
    return conf


def _build(options: ZenohOptions, secure: str | None) -> zenoh.Config:
    """The configuration; ``secure``, if given, says how TLS came to be required (for errors)."""
    tls = _tls_section(options) if options.tls else None  # bad files fail before anything else
    for flag, endpoints in (("--connect", options.connect), ("--listen", options.listen)):
        for endpoint in endpoints:
            _check_endpoint(flag, endpoint)
    conf = _config_file(options.config_file) if options.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(options.mode))
    if options.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
    if options.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    conf.insert_json5("scouting/multicast/enabled", "true" if options.multicast_scouting else "false")
    # The control streams (motion, impedance) go at real-time priority and are dropped rather
    # than ever blocking a loop (REAL_TIME). zenoh's default of 2 queued batches for that
    # priority leaves no room while the sending thread is kept off the CPU (two arms and a monitor
    # on two cores do that); 16 is the largest that works (from 17 on, zenoh 1.10 opens the session
    # but delivers nothing over the link). Before --cfg: overridable.
    conf.insert_json5("transport/link/tx/queue/size/real_time", str(REAL_TIME_QUEUE_BATCHES))
    conf.insert_json5("low_pass_filter", json.dumps(SIZE_FILTER))
    conf.insert_json5("transport/link/rx/max_message_size", str(MAX_REASSEMBLED_BYTES))
    rules = None
    if secure:
        if not options.listen and _effective(conf, "listen/endpoints", options.mode) == \
                _effective(zenoh.Config(), "listen/endpoints", options.mode):
            # zenoh's default peer listener is plain TCP on every interface: a TLS service
            # listens only where it is told to.
            conf.insert_json5("listen/endpoints", "[]")
        # zenoh itself then refuses other protocols, also for endpoints learnt from peers.
        conf.insert_json5("transport/link/protocols", '["tls"]')
        # No gossip: a secure session links only to the endpoints it was given, never to a peer
        # another one told it of (a monitor listening beside the follower would otherwise get a
        # link from the leader and hear its motion). Before --cfg: overridable.
        conf.insert_json5("scouting/gossip/enabled", "false")
        rules = _access_rules(conf, options)
    if tls is not None:
        conf.insert_json5(TLS_KEY, json.dumps(tls))
    for item in options.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg takes KEY:VALUE, got {item!r}")
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            reason = _zenoh_reason(str(exc))
            if reason == "unknown key":
                raise ValueError(f"--cfg {key}: no such zenoh configuration key") from None
            raise ValueError(f"--cfg {key}: bad value {value}: {reason}") from None
    for side in ("listen", "connect"):  # the endpoints a --config file or --cfg gave, too
        for endpoint in _effective(conf, f"{side}/endpoints", options.mode):
            _check_endpoint(_endpoint_label(side, str(endpoint), options), str(endpoint))
    if secure:  # last, so that no --cfg or file can undo it unnoticed
        _check_tls_only(conf, options, secure)
        if rules is None:
            raise ValueError(f"{secure} the session needs access rules (shared/acl.py), and none were given: "
                             "every holder of a certificate from the CA could publish on every key")
        if json.loads(conf.get_json(ACL_KEY)) != rules:
            raise ValueError(f"{secure} the access rules are nima's own (shared/acl.py): --cfg may not change {ACL_KEY}")
    return conf


ACL_KEY = "access_control"
TLS_FILE_KEYS = ("root_ca_certificate", "listen_private_key", "listen_certificate", "connect_private_key",
                 "connect_certificate", "enable_mtls")
"""Keys of ``transport/link/tls`` whose presence means TLS is being set up."""
TLS_PROTOCOLS = ("tls", "quic")
"""Link protocols that run over TLS: an endpoint of one means TLS is configured."""


def _configures_tls(conf: zenoh.Config, mode: str) -> bool:
    """Whether the configuration sets up TLS: a ``tls/`` or ``quic/`` endpoint to listen on or
    connect to, or a certificate, key, CA or ``enable_mtls`` in ``transport/link/tls``."""
    for side in ("listen", "connect"):
        if any(str(e).partition("/")[0] in TLS_PROTOCOLS for e in _effective(conf, f"{side}/endpoints", mode)):
            return True
    section = json.loads(conf.get_json(TLS_KEY)) or {}
    return any(section.get(key) is not None for key in TLS_FILE_KEYS)


def _access_rules(conf: zenoh.Config, options: ZenohOptions) -> dict | None:
    """The access control a secure session runs with, put into ``conf``: the program's own
    (``options.access_control``), or a ``--config`` file's when the caller brings none; None if
    there is neither. A file whose rules would be overridden is refused."""
    from_file = json.loads(conf.get_json(ACL_KEY)) or {}
    if options.access_control is None:
        return from_file if from_file.get("enabled") is True else None
    if from_file.get("enabled") is True:
        raise ValueError(f"--config {options.config_file}: sets {ACL_KEY}, but under TLS nima applies its own rules "
                         "(shared/acl.py; --tls-trust names who may command or feed a service): remove the section")
    conf.insert_json5(ACL_KEY, json.dumps(options.access_control))
    return json.loads(conf.get_json(ACL_KEY))


def open_session(options: ZenohOptions) -> zenoh.Session:
    """The session the options describe; a session zenoh cannot open raises ValueError naming why."""
    conf = zenoh_config(options)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ValueError(_open_failure(str(exc), conf, options)) from None


PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
"""The link protocols zenoh-python's build carries (others fail with "Unicast not supported")."""
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
ENDPOINT_FORM = "expected PROTOCOL/ADDRESS, e.g. tcp/10.0.0.2:7447"


def _endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with ``endpoint`` as ``PROTOCOL/ADDRESS[?METADATA][#CONFIG]``, or None.

    Checked here because zenoh takes some malformed endpoints without a word (a connect to
    ``tcp/host:notaport`` retries for ever) and names others only in a Rust debug dump."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    protocol, sep, address = locator.partition("/")
    if not sep or not protocol or not address:
        return f"not an endpoint ({ENDPOINT_FORM})"
    if protocol not in PROTOCOLS:
        return f"unknown protocol {protocol} (one of {', '.join(PROTOCOLS)})"
    if protocol in _HOST_PORT_PROTOCOLS:
        host, sep, port = address.rpartition(":")
        if not sep or not host or host == "[]":
            return f"{protocol} needs HOST:PORT, e.g. {protocol}/10.0.0.2:7447"
        if not (port.isdigit() and int(port) <= 65535):
            return f"port {port!r} is not a number in 0..65535"
    return None


def _check_endpoint(label: str, endpoint: str) -> None:
    problem = _endpoint_problem(endpoint)
    if problem:
        raise ValueError(f"{label} {endpoint}: {problem}")


def _endpoint_label(side: str, endpoint: str, options: ZenohOptions) -> str:
    """How the user gave ``endpoint``: its flag, or (from --config or --cfg) the config's side."""
    given = options.listen if side == "listen" else options.connect
    return f"--{side}" if endpoint in given else f"{side} endpoint"


def _config_file(path: str) -> zenoh.Config:
    try:
        with open(path, "rb"):  # zenoh's own message for these carries no file name
            pass
    except OSError as exc:
        raise ValueError(f"--config {path}: cannot read: {exc.strerror or exc}") from None
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        text = str(exc)
        where = re.search(r"line: (\d+), column: (\d+)", text)
        at = f" (line {where[1]}, column {where[2]})" if where else ""
        raise ValueError(f"--config {path}: not a zenoh configuration: {_zenoh_reason(text)}{at}") from None


_RUST_LOCATION = re.compile(r"\s*\bat \S+\.rs:\d+\.?")
_OS_ERROR = re.compile(r"([A-Za-z][A-Za-z ,']*?) \(os error \d+\)")
_PLAIN_OS_REASONS = {"Cannot assign requested address": "not an address of this machine"}


def _zenoh_reason(text: str) -> str:
    """The reason inside one of zenoh's error texts, on one line, without Rust's debug wrapping
    (``Json5Err(Message { msg: ... })``, ``Str(...)``, ``Os { ... }``) or source locations."""
    text = _RUST_LOCATION.sub("", text)
    quoted = re.search(r'\b(?:msg|message): "((?:[^"\\]|\\.)*)"', text) or re.fullmatch(r'Str\("(.*)"\)', text.strip())
    if quoted:
        text = quoted[1].replace("\\n", "\n").replace('\\"', '"')
    form = re.search(r"Endpoints must be of the form .*?: (.*)", text)
    if form:
        return f"{form[1].strip()} is not an endpoint ({ENDPOINT_FORM})"
    field = re.search(r"unknown field (`[^`]*`)", text)
    if field:
        return f"unknown key {field[1]}"
    os_error = _OS_ERROR.search(text)
    if os_error:
        reason = os_error[1].strip()
        return _PLAIN_OS_REASONS.get(reason, reason[0].lower() + reason[1:])
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    for line in lines:  # a JSON5 syntax error draws the spot and says "= expected ..." below it
        if line.startswith("= "):
            return line[2:]
    return " ".join(" ".join(lines).split()).rstrip(".!") or "zenoh gave no reason"


def _open_failure(text: str, conf: zenoh.Config, options: ZenohOptions) -> str:
    """One line for a ``zenoh.open`` that failed: the endpoints concerned and why."""
    if "No peer specified and multicast scouting deactivated" in text:
        return f"--mode {options.mode} needs --connect ENDPOINT (or --multicast-scouting): it has no peer to start with"
    if text.startswith("Unable to connect to any of"):  # a client's router or peer did not answer
        side, reason = "connect", f"nothing answered (in --mode {options.mode} a peer or router must be reachable at start)"
    else:
        side, reason = "listen", _zenoh_reason(text)
        if "lookup address information" in text:
            reason = "cannot resolve the host name"
        elif "Missing TLS private key" in text:
            reason = "a tls/ or quic/ listener needs --tls-ca, --tls-cert and --tls-key"
    endpoints = [str(e) for e in _effective(conf, f"{side}/endpoints", options.mode)]
    # zenoh names the endpoint, or only its address (ws/), or neither (a failed name lookup):
    # the first of these that picks out some endpoints, else every endpoint of that side.
    named = ([e for e in endpoints if e in text]
             or [e for e in endpoints if _address(e) in text]
             or ([e for e in endpoints if not _is_ip(_host(e))] if "lookup address" in text else [])
             or endpoints)
    if not named:
        return f"cannot open the zenoh session: {reason}"
    return ", ".join(f"{_endpoint_label(side, e, options)} {e}" for e in named) + f": {reason}"


def _address(endpoint: str) -> str:
    return endpoint.split("#", 1)[0].split("?", 1)[0].partition("/")[2]


def _host(endpoint: str) -> str:
    return _address(endpoint).rpartition(":")[0].strip("[]")


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _tls_section(options: ZenohOptions) -> dict:
    """The ``transport/link/tls`` section for the three files, each checked to exist and hold PEM."""
    given = {"--tls-ca": options.tls_ca, "--tls-cert": options.tls_cert, "--tls-key": options.tls_key}
    missing = [flag for flag, path in given.items() if not path]
    if missing:
        raise ValueError(f"--tls-ca, --tls-cert and --tls-key go together: missing {', '.join(missing)}")
    ca = _pem_file("--tls-ca", options.tls_ca, "CERTIFICATE-----")
    cert = _pem_file("--tls-cert", options.tls_cert, "CERTIFICATE-----")
    key = _pem_file("--tls-key", options.tls_key, "PRIVATE KEY-----")
    # The same identity both ways: a zenoh peer listens and connects, and either end may be the
    # one that dials. enable_mtls makes the listener demand a CA-issued certificate from every
    # peer that connects; the connecting side always checks the listener's against the CA and
    # its name against the endpoint's host (verify_name_on_connect, true by default, also for
    # IP endpoints: the address must be an IP subjectAltName of the listener's certificate).
    return {"root_ca_certificate": ca, "enable_mtls": True,
            "listen_private_key": key, "listen_certificate": cert,
            "connect_private_key": key, "connect_certificate": cert}


def _pem_file(flag: str, path: str, marker: str) -> str:
    try:
        with open(path, "rb") as handle:
            text = handle.read(1 << 20).decode("ascii", errors="replace")
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot read: {exc.strerror or exc}") from None
    if marker not in text:
        what = "a PEM private key" if "KEY" in marker else "a PEM certificate"
        raise ValueError(f"{flag} {path}: not {what} (no '-----BEGIN ...{marker}' line)")
    return os.path.abspath(path)  # zenoh reads the file itself, possibly after a chdir


def _effective(conf: zenoh.Config, key: str, mode: str) -> list:
    """The endpoints ``key`` gives the session in ``mode``: a list, or a per-mode map."""
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):
        value = value.get(mode) or []
    return list(value or [])


def _check_tls_only(conf: zenoh.Config, options: ZenohOptions, how: str) -> None:
    for side in ("listen", "connect"):
        for endpoint in _effective(conf, f"{side}/endpoints", options.mode):
            if not str(endpoint).startswith("tls/"):
                raise ValueError(f"{side} endpoint {endpoint} is not a tls/ endpoint; {how} every endpoint must be tls/, "
                                 "e.g. tls/0.0.0.0:7447")
    tls = json.loads(conf.get_json(TLS_KEY))
    if tls.get("enable_mtls") is not True or not tls.get("root_ca_certificate"):
        raise ValueError(f"{how} mutual TLS must be on: {TLS_KEY} needs root_ca_certificate and enable_mtls: true "
                         f"(give --tls-ca/--tls-cert/--tls-key, or set them in --config)")
    for side, key in (("listen", "listen/endpoints"), ("connect", "connect/endpoints")):
        if _effective(conf, key, options.mode) and not (tls.get(f"{side}_certificate") and tls.get(f"{side}_private_key")):
            raise ValueError(f"{how} a {side}ing session needs {TLS_KEY}/{side}_certificate and {side}_private_key")
    protocols = json.loads(conf.get_json("transport/link/protocols"))
    if protocols != ["tls"]:
        raise ValueError(f"{how} transport/link/protocols must be [\"tls\"], got {json.dumps(protocols)}")
