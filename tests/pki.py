"""Certificates for the TLS tests: the project's own from ``deploy/make-certs.sh``, and an
attacker's from openssl, plus the attacker's side of a session.

An attacker's session obeys no access rules of its own (``UNRULED``) and checks no names, so
that what it reaches is what the attacked service lets through, not what its own configuration
kept back."""

from __future__ import annotations

import subprocess
from pathlib import Path

from shared.transport import ZenohOptions

MAKE_CERTS = Path(__file__).resolve().parents[1] / "deploy" / "make-certs.sh"

UNRULED = {"enabled": True, "default_permission": "allow", "rules": [], "subjects": [], "policies": []}
"""An attacker's own session obeys no rules: it may publish and hear whatever zenoh lets it."""


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def rogue_pki(folder: Path) -> dict[str, Path]:
    """A self-signed CA nobody trusts and a leaf it issued, with every name the real one has."""
    folder.mkdir()
    ca_key, ca_crt, key, csr, crt, ext = (folder / n for n in ("ca.key", "ca.crt", "leader.key", "leader.csr", "leader.crt", "leaf.ext"))
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(ca_key))
    _openssl("req", "-x509", "-new", "-key", str(ca_key), "-days", "30", "-subj", "/O=NIMA teleoperation/CN=NIMA private CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign", "-out", str(ca_crt))
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(key))
    _openssl("req", "-new", "-key", str(key), "-subj", "/O=NIMA teleoperation/CN=leader", "-out", str(csr))
    ext.write_text("basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n"
                   "subjectAltName=DNS:leader,DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
             "-days", "30", "-extfile", str(ext), "-out", str(crt))
    return {"ca": ca_crt, "cert": crt, "key": key}


def make_pki(root: Path, *names: str, sans: tuple[str, ...] = ()) -> dict[str, Path]:
    """The project's certificates for follower, leader and ``names`` in ``root/certs`` (the
    defaults of ``make-certs.sh``, plus its ``--san`` for each of ``sans``), and a rogue CA's
    leaf in ``root/rogue``."""
    certs = root / "certs"
    extra = [arg for san in sans for arg in ("--san", san)]
    proc = subprocess.run(["bash", str(MAKE_CERTS), "--out", str(certs), *extra, *names], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    rogue = rogue_pki(root / "rogue")
    return {"dir": certs, "rogue_ca": rogue["ca"], "rogue_cert": rogue["cert"], "rogue_key": rogue["key"]}


def tls_flags(pki: dict, name: str) -> tuple[str, ...]:
    d = pki["dir"]
    return ("--tls-ca", str(d / "ca.crt"), "--tls-cert", str(d / f"{name}.crt"), "--tls-key", str(d / f"{name}.key"))


def attacker_options(endpoint: str, ca: Path | None = None, cert: Path | None = None, key: Path | None = None,
                     listen: tuple[str, ...] = ()) -> ZenohOptions:
    """A peer that connects to ``endpoint`` with the given files (none: plain), obeys no rules and
    accepts any name the certificate it is shown carries."""
    tls = bool(ca or cert or key)
    return ZenohOptions(connect=(endpoint,), listen=listen, tls_ca=str(ca) if ca else None, tls_cert=str(cert) if cert else None,
                        tls_key=str(key) if key else None, access_control=UNRULED if tls else None,
                        cfg=("transport/link/tls/verify_name_on_connect:false",) if tls else ())


def holder(pki: dict, endpoint: str, name: str, listen: tuple[str, ...] = ()) -> ZenohOptions:
    """An attacker holding ``name``'s certificate and key from the project's CA."""
    d = pki["dir"]
    return attacker_options(endpoint, d / "ca.crt", d / f"{name}.crt", d / f"{name}.key", listen)
