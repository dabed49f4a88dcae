#!/usr/bin/env bash
# Certificates for mutual TLS between the NIMA services: a private CA and one leaf per service.
# See docs/security.md for what they protect and how to handle them.
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: deploy/make-certs.sh [OPTIONS] [NAME...]

Generates a private certificate authority and, signed by it, a certificate and key for each
service: "follower" and "leader", plus every NAME given (e.g. monitor). Zenoh peers both
listen and connect, so every leaf carries extendedKeyUsage serverAuth and clientAuth.

Each leaf names only its own hosts (subjectAltName), so that a peer dialling an address can tell
the follower's certificate from any other the CA issued: every leaf DNS:<name>; the follower's
also DNS:localhost and IP:127.0.0.1 (a follower on the same machine as its leader); then each
--san on the leaf it is given to.

Options:
  --out DIR          output directory (default: deploy/certs next to this script)
  --san SAN          an extra subjectAltName on the follower's leaf: the address or host name
                     the leader connects to (DNS:host, IP:addr, or a bare address or host
                     name, classified automatically), e.g. --san 10.0.0.2; repeatable
  --san NAME=SAN     the same on leaf NAME's certificate only, e.g. --san monitor=10.0.0.5 for a
                     monitor that listens; repeatable
  --leaf-days N      validity of the leaf certificates in days (default 365)
  --ca-days N        validity of the CA in days (default 3650, ten years)
  --use-existing-ca  issue leaves from the CA already in DIR (ca.crt + ca.key), to rotate
                     them or add a service: only the NAMEs given (follower and leader if
                     none), replacing their files; the CA is left untouched
  --force            replace an existing CA (every certificate it issued stops being trusted
                     once the peers load the new ca.crt)
  -h, --help         show this help

Writes into DIR: ca.crt, ca.key, and <name>.crt, <name>.key per leaf (keys mode 0600).
Keys are EC P-256 in PKCS#8 PEM; certificates are PEM.
EOF
}

die() { echo "make-certs.sh: error: $*" >&2; exit 2; }

command -v openssl >/dev/null 2>&1 || die "openssl is not installed"

script_dir="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="$script_dir/certs"
leaf_days=365
ca_days=3650
force=0
use_existing=0
sans=()
names=()

while [[ $# -gt 0 ]]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --out) [[ $# -ge 2 ]] || die "--out needs a directory"; out="$2"; shift 2 ;;
        --out=*) out="${1#*=}"; shift ;;
        --san) [[ $# -ge 2 ]] || die "--san needs a value"; sans+=("$2"); shift 2 ;;
        --san=*) sans+=("${1#*=}"); shift ;;
        --leaf-days) [[ $# -ge 2 ]] || die "--leaf-days needs a number"; leaf_days="$2"; shift 2 ;;
        --leaf-days=*) leaf_days="${1#*=}"; shift ;;
        --ca-days) [[ $# -ge 2 ]] || die "--ca-days needs a number"; ca_days="$2"; shift 2 ;;
        --ca-days=*) ca_days="${1#*=}"; shift ;;
        --use-existing-ca) use_existing=1; shift ;;
        --force) force=1; shift ;;
        --) shift; names+=("$@"); break ;;
        -*) die "unknown option $1 (see --help)" ;;
        *) names+=("$1"); shift ;;
    esac
done

[[ "$leaf_days" =~ ^[1-9][0-9]*$ ]] || die "--leaf-days must be a positive whole number, got '$leaf_days'"
[[ "$ca_days" =~ ^[1-9][0-9]*$ ]] || die "--ca-days must be a positive whole number, got '$ca_days'"
[[ $force -eq 1 && $use_existing -eq 1 ]] && die "--force and --use-existing-ca contradict each other"

# A new CA gets the two services plus the names given; an existing CA issues only the names
# given (rotating one leaf leaves the others alone), or both services if none is.
if [[ $use_existing -eq 0 ]]; then
    names=(follower leader "${names[@]+"${names[@]}"}")
elif [[ ${#names[@]} -eq 0 ]]; then
    names=(follower leader)
fi

# Names become file names and DNS names: letters, digits and inner dots or hyphens only.
declare -A seen=()
unique=()
for name in "${names[@]}"; do
    [[ "$name" =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ && "$name" != ca ]] \
        || die "invalid certificate name '$name': use letters, digits, '.' or '-' (and not 'ca')"
    [[ -n "${seen[$name]:-}" ]] && continue
    seen[$name]=1
    unique+=("$name")
done
names=("${unique[@]}")

# Every --san is checked before anything is written, and goes to one leaf: NAME=SAN to NAME's,
# a bare SAN to the follower's (the host the leader dials).
declare -A extra_san=()
for given in "${sans[@]+"${sans[@]}"}"; do
    leaf=follower
    san="$given"
    if [[ "$given" == *=* ]]; then
        leaf="${given%%=*}"
        san="${given#*=}"
    fi
    [[ -n "${seen[$leaf]:-}" ]] \
        || die "--san '$given' is for leaf '$leaf', which is not being issued (issuing: ${names[*]}); write --san NAME=SAN"
    case "$san" in
        DNS:*|IP:*) entry="$san" ;;
        *) if [[ "$san" =~ ^[0-9.]+$ || "$san" == *:* ]]; then entry="IP:$san"; else entry="DNS:$san"; fi ;;
    esac
    value="${entry#*:}"
    case "$entry" in
        IP:*) [[ "$value" =~ ^([0-9]{1,3}\.){3}[0-9]{1,3}$ || "$value" =~ ^[0-9A-Fa-f:]+$ ]] \
                  || die "--san '$san' is not an IPv4 or IPv6 address" ;;
        DNS:*) [[ "$value" =~ ^[A-Za-z0-9*]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]] || die "--san '$san' is not a host name" ;;
    esac
    extra_san[$leaf]="${extra_san[$leaf]:-},$entry"
done

own_names() {  # own_names NAME: the subjectAltName list of leaf NAME
    local list="DNS:$1"
    [[ "$1" == follower ]] && list+=",DNS:localhost,IP:127.0.0.1"
    printf '%s' "$list${extra_san[$1]:-}"
}

ca_key="$out/ca.key"
ca_crt="$out/ca.crt"
if [[ $use_existing -eq 1 ]]; then
    [[ -r "$ca_key" && -r "$ca_crt" ]] || die "--use-existing-ca needs $ca_crt and $ca_key (bring the CA key back from offline storage)"
elif [[ -e "$ca_key" || -e "$ca_crt" ]] && [[ $force -eq 0 ]]; then
    die "a CA already exists in $out; pass --use-existing-ca to issue leaves from it, or --force to replace it"
fi

mkdir -p "$out"
# Keys are created 0600 from the first byte, and everything is generated aside and moved into
# place at the end, so a failure leaves the directory as it was.
umask 077
work="$(mktemp -d "$out/.make-certs.XXXXXX")"
trap 'rm -rf "$work"' EXIT

written=()
if [[ $use_existing -eq 1 ]]; then
    openssl x509 -in "$ca_crt" -noout -checkend 0 >/dev/null || die "the CA certificate $ca_crt has expired"
    sign_key="$ca_key"; sign_crt="$ca_crt"
else
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$work/ca.key" 2>/dev/null
    openssl req -x509 -new -key "$work/ca.key" -sha256 -days "$ca_days" -subj "/O=NIMA teleoperation/CN=NIMA private CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$work/ca.crt"
    sign_key="$work/ca.key"; sign_crt="$work/ca.crt"
fi

for name in "${names[@]}"; do
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$work/$name.key" 2>/dev/null
    openssl req -new -key "$work/$name.key" -subj "/O=NIMA teleoperation/CN=$name" -out "$work/$name.csr"
    cat >"$work/$name.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$(own_names "$name")
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid,issuer
EOF
    openssl x509 -req -in "$work/$name.csr" -CA "$sign_crt" -CAkey "$sign_key" -CAcreateserial -CAserial "$work/ca.srl" \
        -days "$leaf_days" -sha256 -extfile "$work/$name.ext" -out "$work/$name.crt" 2>/dev/null
    openssl verify -CAfile "$sign_crt" -purpose sslserver "$work/$name.crt" >/dev/null
    openssl verify -CAfile "$sign_crt" -purpose sslclient "$work/$name.crt" >/dev/null
done

move() {  # move() FILE MODE: into place with its final mode
    chmod "$2" "$work/$1"
    mv -f "$work/$1" "$out/$1"
    written+=("$out/$1")
}
if [[ $use_existing -eq 0 ]]; then
    move ca.crt 0644
    move ca.key 0600
fi
for name in "${names[@]}"; do
    move "$name.crt" 0644
    move "$name.key" 0600
done

echo "wrote:"
for f in "${written[@]}"; do
    printf '  %s  %s\n' "$(stat -c '%A' "$f")" "$f"
done
echo "subjectAltName, valid $leaf_days days:"
for name in "${names[@]}"; do
    list="$(own_names "$name")"
    printf '  %s: %s\n' "$name" "${list//,/, }"
done
cat <<EOF
next:
  - give each machine ca.crt and its own <name>.crt and <name>.key, nothing else;
  - move ca.key off this machine to offline storage (it is needed again only to issue or rotate leaves);
  - run, e.g.
      nima follower --listen tls/0.0.0.0:7447 --tls-ca ca.crt --tls-cert follower.crt --tls-key follower.key
      nima leader --connect tls/FOLLOWER-HOST:7447 --tls-ca ca.crt --tls-cert leader.crt --tls-key leader.key
    where FOLLOWER-HOST is localhost, 127.0.0.1, follower or a name/address given with --san:
    the leader checks that the certificate it is shown names the host it dialled, and only
    the follower's does.
EOF
