"""Zenoh sessions from the command line, with the flags of zenoh's own examples.

``--mode``, ``--connect``, ``--listen``, ``--config`` and ``--cfg KEY:VALUE`` mean what they
mean in zenoh-python's examples. Multicast scouting is off unless asked for: services name their
peers by explicit endpoints (containers and hospital networks rarely carry multicast), and two
services on one machine must not find strangers.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field

import zenoh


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


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", "-m", choices=("peer", "client"), default="peer", help="zenoh session mode (default peer)")
    g.add_argument("--connect", "-e", metavar="ENDPOINT", action="append", default=[], help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("--listen", "-l", metavar="ENDPOINT", action="append", default=[], help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--config", metavar="FILE", help="a zenoh configuration file (JSON5)")
    g.add_argument("--cfg", metavar="KEY:VALUE", action="append", default=[],
                   help="a configuration change, VALUE in JSON5, e.g. --cfg='transport/unicast/max_links:2' (repeatable)")
    g.add_argument("--multicast-scouting", action="store_true", help="let zenoh find peers by multicast (off by default)")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    return ZenohOptions(mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen), config_file=args.config,
                        cfg=tuple(args.cfg), multicast_scouting=args.multicast_scouting)


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """A ``zenoh.Config`` from the options; a bad ``--cfg`` raises ValueError naming it."""
    conf = zenoh.Config.from_file(options.config_file) if options.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(options.mode))
    if options.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
    if options.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    conf.insert_json5("scouting/multicast/enabled", "true" if options.multicast_scouting else "false")
    for item in options.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg takes KEY:VALUE, got {item!r}")
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh raises its own ZError for bad keys or values
            raise ValueError(f"--cfg {item!r}: {exc}") from None
    return conf


def open_session(options: ZenohOptions) -> zenoh.Session:
    return zenoh.open(zenoh_config(options))
