# crowdpath service image.
#
#   docker build -t crowdpath .
#   docker run --rm -p 8000:8000 -v crowdpath-data:/data crowdpath
#
# BASE defaults to Debian bookworm slim; any bookworm-compatible root file system
# works (.ci/image-check builds on a debootstrap minbase image, since image
# registries are not reachable there).
# Runtime settings (environment): CROWDPATH_DATABASE_URL (PostgreSQL shared by replicas;
# unset: SQLite in CROWDPATH_DATA_DIR), CROWDPATH_DATA_DIR (default /data, a volume),
# CROWDPATH_WORKERS (uvicorn worker processes, default 1), CROWDPATH_LOG_LEVEL
# (default info), CROWDPATH_HOST / CROWDPATH_PORT (default 0.0.0.0 / 8000; read only
# by CMD and HEALTHCHECK).
ARG BASE=debian:bookworm-slim

# ---------------------------------------------------------------------------
# builder: a virtual environment with the project and its dependencies.
# ---------------------------------------------------------------------------
FROM ${BASE} AS builder

ARG DEBIAN_FRONTEND=noninteractive
ENV LANG=C.UTF-8 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_DEFAULT_TIMEOUT=120

RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/*

RUN python3 -m venv /opt/crowdpath

WORKDIR /src
# README* so that the copy works whether or not README.md exists yet.
COPY pyproject.toml constraints.txt README* ./
COPY core ./core
COPY service ./service

# PIP_CERT: optional CA bundle for pip (for builds behind a TLS-intercepting proxy,
# pass a path and bind-mount the bundle there). Declared here so that it exists only
# for this step and never ends up in the runtime image.
ARG PIP_CERT=
# pip byte-compiles what it installs; the .pyc files are kept (the runtime venv is
# read-only to the service user, so without them every start recompiles).
# `python -I` so that the import check sees the venv, not /src.
# constraints.txt pins every dependency: all replicas run the same code.
# The warm-up compiles core's numba kernels into NUMBA_CACHE_DIR, so a container's first
# plans load machine code instead of compiling it (tens of seconds). numba uses a cache
# directory only if it may write there (a read-only one is not even read), so the runtime
# stage hands it to the service user. The machine code is for the build host's CPU: on
# another CPU model numba compiles again at start, and /readyz answers 503 (reason
# warming_up) until it is done, heavy requests waiting meanwhile.
ENV NUMBA_CACHE_DIR=/var/cache/crowdpath-numba
RUN /opt/crowdpath/bin/pip install --no-cache-dir -c constraints.txt . \
    && /opt/crowdpath/bin/python -I -c "import core, service; core.warm_up()"

# ---------------------------------------------------------------------------
# runtime: python3 plus the venv, run as an unprivileged user.
# ---------------------------------------------------------------------------
FROM ${BASE} AS runtime

ARG DEBIAN_FRONTEND=noninteractive

RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 ca-certificates \
    && rm -rf /var/lib/apt/lists/*

RUN groupadd --system --gid 10001 crowdpath \
    && useradd --system --uid 10001 --gid crowdpath --home-dir /home/crowdpath \
       --create-home --shell /usr/sbin/nologin crowdpath \
    && mkdir -p /data \
    && chown crowdpath:crowdpath /data

COPY --from=builder /opt/crowdpath /opt/crowdpath
COPY --from=builder --chown=10001:10001 /var/cache/crowdpath-numba /var/cache/crowdpath-numba

ENV PATH=/opt/crowdpath/bin:$PATH \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/var/cache/crowdpath-numba \
    CROWDPATH_DATA_DIR=/data \
    CROWDPATH_LOG_LEVEL=info \
    CROWDPATH_HOST=0.0.0.0 \
    CROWDPATH_PORT=8000

USER 10001:10001
WORKDIR /home/crowdpath
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python3", "-c", "import os, sys, urllib.request; port = os.environ.get('CROWDPATH_PORT') or '8000'; r = urllib.request.urlopen('http://127.0.0.1:' + port + '/healthz', timeout=4); sys.exit(0 if r.status == 200 else 1)"]

CMD ["/bin/sh", "-c", "exec crowdpath serve --host \"${CROWDPATH_HOST:-0.0.0.0}\" --port \"${CROWDPATH_PORT:-8000}\" --workers \"${CROWDPATH_WORKERS:-1}\""]
