"""Every documented way of starting the services over TLS applies the access rules, attacked with
a monitor's certificate.

deploy/README-deploy.md and docs/security.md start a secure follower and leader four ways: the
``--tls-*`` flags; a zenoh ``--config`` file (with ``--require-tls``, and without it, which must
be as safe); ``--cfg`` keys; and the compose TLS override (``deploy/docker-compose.tls.yml``),
whose commands run here as processes, with the paths it mounts pointed at this test's files. For
each, a peer holding the CA-issued ``monitor`` certificate publishes motion at the follower and
forged models at the leader (the leader listens too, so that the attacker has a link to it), with
sequence numbers far above the real ones: none of them may arrive. The control: the same attack
holding the leader's and the follower's certificates gets through.
"""

from __future__ import annotations

import json
import re
import shutil
import threading
import time
from pathlib import Path

import pytest
import zenoh
from compose_tools import COMPOSE, COMPOSE_TLS, DEPLOY, REQUIRED, normalized
from nimaproc import finish_then_interrupt, run_nima, spawn, stop_all, wait_listening
from pki import holder, make_pki, tls_flags
from wire_tools import forged_model, forged_motion

from nima_app.services_demo import free_port
from shared import keys
from shared.transport import ZenohOptions, open_session

FORGED_SEQ = 10**9
"""Where the attacker's sequence numbers start: far above what a run of seconds reaches, so that
any of its messages a receiver took shows in the receiver's highest seq."""


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    return make_pki(tmp_path_factory.mktemp("pki"), "monitor")


def _json5_with_certs(role: str, certs: Path, folder: Path) -> Path:
    """deploy/zenoh-<role>-tls.json5 with its /etc/nima/certs paths pointed at ``certs``."""
    text = (DEPLOY / f"zenoh-{role}-tls.json5").read_text().replace("/etc/nima/certs", str(certs))
    path = folder / f"zenoh-{role}-tls.json5"
    path.write_text(text)
    return path


def _cfg_flags(certs: Path, role: str) -> list[str]:
    """The guide's --cfg form: the CA, mutual TLS and this role's files, listen and connect."""
    flags = [f"--cfg=transport/link/tls/root_ca_certificate:\"{certs / 'ca.crt'}\"", "--cfg=transport/link/tls/enable_mtls:true"]
    for side in ("listen", "connect"):
        flags += [f"--cfg=transport/link/tls/{side}_certificate:\"{certs / f'{role}.crt'}\"",
                  f"--cfg=transport/link/tls/{side}_private_key:\"{certs / f'{role}.key'}\""]
    return flags


def _compose_tls_commands(mounts: dict[str, Path]) -> dict[str, list[str]]:
    """The follower's and the leader's commands in deploy/docker-compose.tls.yml laid over the
    compose file (its variables at their defaults), each path it mounts replaced by ``mounts``'."""
    services = normalized(files=(COMPOSE, COMPOSE_TLS))["services"]
    commands = {}
    for role in ("follower", "leader"):
        command = []
        for arg in services[role]["command"]:
            for target, local in mounts.items():
                arg = arg.replace(target, str(local))
            command.append(arg)
        commands[role] = command
    return commands


def _ways(pki: dict, folder: Path) -> dict[str, dict[str, list[str]]]:
    """Each documented start: the follower's and the leader's arguments, endpoints still to be
    filled in (``{listen}``, ``{connect}``)."""
    certs = pki["dir"]
    follower_file, leader_file = _json5_with_certs("follower", certs, folder), _json5_with_certs("leader", certs, folder)
    ways = {
        "--tls-* flags": {"follower": ["follower", "--listen={listen}", *tls_flags(pki, "follower")],
                          "leader": ["leader", "--connect={connect}", *tls_flags(pki, "leader")]},
        "--config file and --require-tls": {"follower": ["follower", f"--config={follower_file}", "--require-tls", "--listen={listen}"],
                                            "leader": ["leader", f"--config={leader_file}", "--require-tls", "--connect={connect}"]},
        "--config file alone": {"follower": ["follower", f"--config={follower_file}", "--listen={listen}"],
                                "leader": ["leader", f"--config={leader_file}", "--connect={connect}"]},
        "--cfg keys": {"follower": ["follower", *_cfg_flags(certs, "follower"), "--listen={listen}"],
                       "leader": ["leader", *_cfg_flags(certs, "leader"), "--connect={connect}"]},
    }
    if shutil.which("docker-compose") or REQUIRED:  # required: fails naming what to install
        toml = folder / "nima.toml"
        toml.write_text((DEPLOY / "nima.toml").read_text())
        compose = _compose_tls_commands({"/etc/nima/certs": certs, "/etc/nima/zenoh-follower-tls.json5": follower_file,
                                         "/etc/nima/zenoh-leader-tls.json5": leader_file, "/etc/nima/nima.toml": toml})
        ways["compose TLS override"] = {
            "follower": [re.sub(r"^--listen=tls/0\.0\.0\.0:7447$", "--listen={listen}", a) for a in compose["follower"]],
            "leader": [re.sub(r"^--connect=tls/relay:7448$", "--connect={connect}", a) for a in compose["leader"]],
        }
    return ways


def _attack(options: ZenohOptions, seconds: float) -> int:
    """Publish forged motion and models, REMOTE only, for ``seconds``; returns how many of each."""
    sent = 0
    with open_session(options) as session:
        motion = session.declare_publisher(keys.motion("left"), allowed_destination=zenoh.Locality.REMOTE)
        models = session.declare_publisher(keys.impedance("left"), allowed_destination=zenoh.Locality.REMOTE)
        time.sleep(0.8)  # a legitimate peer's routes form within this
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            motion.put(forged_motion(FORGED_SEQ + sent))
            models.put(forged_model(FORGED_SEQ + sent))
            sent += 1
            time.sleep(0.004)
    return sent


def _run_way(pki: dict, args: dict[str, list[str]], tmp: Path, name: str, commander: str, feeder: str) -> dict:
    """Start the follower and the leader as ``args`` say, attack the follower with a peer holding
    ``commander``'s certificate and the leader with one holding ``feeder``'s, at once; returns
    both sides' statistics and how many forged messages each attacker sent."""
    port, leader_port = free_port(), free_port()
    fill = {"listen": f"tls/localhost:{port}", "connect": f"tls/localhost:{port}"}
    stats = {role: tmp / f"{name}-{role}.json" for role in ("follower", "leader")}
    follower = spawn(*(a.format(**fill) for a in args["follower"]), "--duration-s", "9", "--stats", str(stats["follower"]))
    leader = None
    sent: dict[str, int] = {}
    try:
        wait_listening(follower, port)
        # The leader listens too, with its own certificate, so that the attacker has a link to it.
        listener = [f"--listen=tls/localhost:{leader_port}"]
        if "--tls-cert" not in args["leader"]:
            listener += [f"--cfg=transport/link/tls/listen_certificate:\"{pki['dir'] / 'leader.crt'}\"",
                         f"--cfg=transport/link/tls/listen_private_key:\"{pki['dir'] / 'leader.key'}\""]
        leader = spawn(*(a.format(**fill) for a in args["leader"]), *listener, "--duration-s", "5",
                       "--wait-follower-s", "20", "--stats", str(stats["leader"]))
        line = leader.stdout.readline()
        assert line.startswith("nima leader: follower found"), line + leader.stderr.read()
        attackers = {"at the follower": holder(pki, f"tls/localhost:{port}", commander),
                     "at the leader": holder(pki, f"tls/localhost:{leader_port}", feeder)}
        threads = [threading.Thread(target=lambda k=k, o=o: sent.__setitem__(k, _attack(o, 2.5))) for k, o in attackers.items()]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        finish_then_interrupt(leader, follower)
    finally:
        stop_all(follower, leader)
    out = {role: json.loads(path.read_text()) for role, path in stats.items()}
    out["sent"] = sent
    return out


def _forged_taken(seq_summary: dict) -> bool:
    """Whether a receiver's ``SeqGaps`` saw any of the attacker's sequence numbers."""
    return (seq_summary.get("seq_highest") or 0) >= FORGED_SEQ


def test_every_documented_secure_start_refuses_a_monitor(pki, tmp_path) -> None:
    ways = _ways(pki, tmp_path)
    results = {name: _run_way(pki, args, tmp_path, f"way{i}", "monitor", "monitor") for i, (name, args) in enumerate(ways.items())}
    motion, impedance = keys.motion("left"), keys.impedance("left")
    for name, r in results.items():
        f, lead = r["follower"], r["leader"]
        moved = f["motion_seq"]
        print(f"{name}: the monitor's peers sent {r['sent']} (motion at the follower, models at the leader); the follower received "
              f"{moved['received']} motion (the leader sent {lead['sent'][motion][0]}), the leader received "
              f"{lead['received'][impedance][0]} models (the follower sent {f['sent'][impedance][0]})")
        assert min(r["sent"].values()) > 100, name
        assert not _forged_taken(moved), (name, moved)
        assert moved["received"] <= lead["sent"][motion][0], name
        assert lead["accounting"][impedance]["accepted"] > 0, name  # the real models flowed
        assert not _forged_taken(lead["impedance_seq"]), (name, lead["impedance_seq"])
        assert lead["received"][impedance][0] <= f["sent"][impedance][0], name


def test_the_same_attack_with_the_services_certificates_gets_through(pki, tmp_path) -> None:
    """The control: the attack code, holding the leader's certificate at the follower and the
    follower's at the leader, is taken by both (so the test above could fail)."""
    r = _run_way(pki, _ways(pki, tmp_path)["--tls-* flags"], tmp_path, "control", "leader", "follower")
    print(f"leader's and follower's certificates: follower's highest motion seq {r['follower']['motion_seq']['seq_highest']}, "
          f"leader's highest model seq {r['leader']['impedance_seq']['seq_highest']}")
    assert _forged_taken(r["follower"]["motion_seq"])
    assert _forged_taken(r["leader"]["impedance_seq"])


@pytest.mark.parametrize("how", ["--cfg", "--config"])
def test_rules_cannot_be_switched_off(pki, tmp_path, how) -> None:
    """A secure service whose rules a --cfg change or a --config file's own section would replace
    refuses to start, in one line."""
    port = free_port()
    if how == "--cfg":
        extra = [*tls_flags(pki, "follower"), "--cfg=access_control/enabled:false"]
        message = "--cfg may not change access_control"
    else:
        path = tmp_path / "open.json5"
        text = _json5_with_certs("follower", pki["dir"], tmp_path).read_text()
        path.write_text(text.replace('  mode: "peer",', '  mode: "peer",\n  access_control: { enabled: true, default_permission: "allow" },', 1))
        extra = [f"--config={path}"]
        message = "sets access_control"
    proc = run_nima("follower", f"--listen=tls/localhost:{port}", *extra, "--duration-s", "1")
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("nima follower: error:"), proc.stderr
    assert message in proc.stderr
