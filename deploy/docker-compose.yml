# NIMA teleoperation on one host, for trying a delayed link:
#
#   follower (simulated arm, sensor, tissue)  <-  relay (delay, jitter)  <-  leader (simulated console)
#
#   docker compose -f deploy/docker-compose.yml up --build
#   NIMA_ROUND_TRIP_MS=300 docker compose -f deploy/docker-compose.yml up  # 150 ms each way
#   docker compose -f deploy/docker-compose.yml down                     # stops in about a second
#
# Variables (all optional):
#   NIMA_ROUND_TRIP_MS  round-trip delay the relay adds, half each way [ms]  (default 0)
#   NIMA_JITTER_MS      extra delay each way, uniform in [0, J], order kept [ms] (default 0)
#   NIMA_ARM            arm name, namespaces the zenoh keys nima/<arm>/...   (default left)
#   NIMA_METHOD         nima | ima | dfr                                      (default nima)
#   NIMA_IMAGE          image to run                                          (default nima-teleop:latest)
# NIMA_DELAY_MS, the one-way delay of earlier versions, is no longer read: set
# NIMA_ROUND_TRIP_MS to twice it.
# Message loss is not injected: the relay carries zenoh's TCP stream, and dropping bytes from a
# stream breaks its framing rather than losing messages (the lab, `nima eval`, simulates loss).
#
# Peers are named by explicit endpoints (multicast scouting is off in the services), so the
# leader reaches the follower only through the relay, and every delay the leader sees is the
# relay's. Two real machines: see deploy/README-deploy.md.

x-nima: &nima
  image: ${NIMA_IMAGE:-nima-teleop:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  # A real init as PID 1 forwards the stop signal and reaps; with the services' SIGINT
  # cleanup a stop takes about a second instead of the 10 s kill timeout.
  init: true
  stop_signal: SIGINT
  stop_grace_period: 5s
  restart: "no"
  volumes:
    - ./nima.toml:/etc/nima/nima.toml:ro

services:
  follower:
    <<: *nima
    # The 1 kHz loop asks for SCHED_FIFO (shared/realtime.py); without this capability it runs
    # under the ordinary scheduler and says so on stderr and in status (loop_fifo_priority 0).
    cap_add: [SYS_NICE]
    command:
      - follower
      - --config-file=/etc/nima/nima.toml
      - --arm=${NIMA_ARM:-left}
      - --method=${NIMA_METHOD:-nima}
      - --listen=tcp/0.0.0.0:7447
    healthcheck:
      test: ["CMD", "nima-healthcheck", "--listening", "7447"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 20s

  relay:
    <<: *nima
    command:
      - relay
      - --listen=0.0.0.0:7448
      - --target=follower:7447
      - --round-trip-ms=${NIMA_ROUND_TRIP_MS:-0}
      - --jitter-ms=${NIMA_JITTER_MS:-0}
    depends_on:
      follower:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "nima-healthcheck", "--listening", "7448"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 10s

  leader:
    <<: *nima
    cap_add: [SYS_NICE]  # the haptic loop's SCHED_FIFO, as for the follower
    command:
      - leader
      - --config-file=/etc/nima/nima.toml
      - --arm=${NIMA_ARM:-left}
      - --method=${NIMA_METHOD:-nima}
      - --connect=tcp/relay:7448
      - --wait-follower-s=60
    depends_on:
      relay:
        condition: service_healthy
    healthcheck:
      # Healthy while its link to the relay is up: the leader listens on nothing.
      test: ["CMD", "nima-healthcheck", "--connected", "7448"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 20s

# --- TLS variant -----------------------------------------------------------------------
# Mutual TLS between the peers, with access rules by certificate: docker-compose.tls.yml, laid
# over this file:
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.tls.yml up
