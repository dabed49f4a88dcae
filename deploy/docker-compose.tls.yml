# Mutual TLS for the compose stack, over the same three services:
#
#   deploy/make-certs.sh --san relay             # once: the follower's certificate names "relay",
#                                                # the host the leader dials (make-certs.sh --help)
#   chown 10001 deploy/certs/*.key               # the services run as uid 10001
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.tls.yml up
#
# The zenoh TLS keys are in the JSON5 files, the certificates in deploy/certs/ (mounted at
# /etc/nima/certs). --require-tls makes each service refuse to start unless the file sets up
# mutual TLS and every endpoint is tls/; with TLS configured the services also apply their access
# rules (shared/acl.py: only the leader's certificate commands the follower, only the follower's
# feeds the leader) and gossip no addresses, whether or not the flag is given. The relay only
# moves bytes, so TLS runs end to end through it, and the leader checks that the certificate it
# is shown names the host it dialled (relay), which only the follower's does.
# Without the relay: --connect=tls/follower:7447 for the leader (the follower's certificate
# names "follower" too).

services:
  follower:
    command:
      - follower
      - --config-file=/etc/nima/nima.toml
      - --arm=${NIMA_ARM:-left}
      - --method=${NIMA_METHOD:-nima}
      - --config=/etc/nima/zenoh-follower-tls.json5
      - --require-tls
      - --listen=tls/0.0.0.0:7447
    volumes:
      - ./zenoh-follower-tls.json5:/etc/nima/zenoh-follower-tls.json5:ro
      - ./certs:/etc/nima/certs:ro

  leader:
    command:
      - leader
      - --config-file=/etc/nima/nima.toml
      - --arm=${NIMA_ARM:-left}
      - --method=${NIMA_METHOD:-nima}
      - --config=/etc/nima/zenoh-leader-tls.json5
      - --require-tls
      - --connect=tls/relay:7448
      - --wait-follower-s=60
    volumes:
      - ./zenoh-leader-tls.json5:/etc/nima/zenoh-leader-tls.json5:ro
      - ./certs:/etc/nima/certs:ro
