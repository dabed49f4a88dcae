# One image for every role; the role is the command:
#   docker run IMAGE follower --listen tcp/0.0.0.0:7447
#   docker run IMAGE leader --connect tcp/10.0.0.2:7447
#   docker run IMAGE relay --listen 0.0.0.0:7448 --target follower:7447 --round-trip-ms 300
# Build from the repository root: docker build -f deploy/Dockerfile -t nima-teleop .
# Without access to an image registry, deploy/build-image.py makes the base from Debian's
# packages and passes it as BASE (see deploy/README-deploy.md).
ARG BASE=python:3.11-slim
FROM ${BASE}

# Unbuffered so the services' one-line status and errors reach `docker logs` at once.
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/var/cache/nima/numba \
    PATH=/opt/nima/bin:$PATH

# Only what `pip install .` reads; the project's own venv, tests and outputs stay out
# (see .dockerignore), so the image does not change when they do.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY follower ./follower
COPY leader ./leader
COPY nima_app ./nima_app
# A venv keeps the project's dependencies apart from the base image's Python.
# python3, not python: Debian's own Python (a debootstrapped base) has no `python`.
RUN python3 -m venv /opt/nima \
 && /opt/nima/bin/pip install . \
 && rm -rf /src

COPY deploy/healthcheck.py /opt/nima/bin/nima-healthcheck
COPY deploy/nima.toml /etc/nima/nima.toml
# The identification's compiled kernels (shared/nima/kernels.py) are compiled here, once, into
# NUMBA_CACHE_DIR, which the services' user may read and write: no container compiles at start.
RUN chmod 0755 /opt/nima/bin/nima-healthcheck \
 && useradd --system --uid 10001 --user-group --home-dir /var/lib/nima --create-home --shell /usr/sbin/nologin nima \
 && /opt/nima/bin/python -c "import shared.nima.kernels" \
 && chown -R nima:nima /var/cache/nima

# The services need no privilege: they open TCP sockets above 1024 and, on the real rig,
# serial devices the host grants with --device and the dialout group.
USER nima
WORKDIR /var/lib/nima

# 7447: the follower's zenoh listener; 7448: the relay's.
EXPOSE 7447 7448

# SIGINT is the services' Ctrl-C: the follower undeclares its liveliness token and the leader
# fades its force out before exiting, in well under a second (SIGTERM would kill them
# without that cleanup).
STOPSIGNAL SIGINT

# Healthy while a TCP link is listening or connected; compose narrows this per role.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 CMD ["nima-healthcheck"]

ENTRYPOINT ["nima"]
CMD ["--help"]
