# fedgrasp images: `--target server` (the SuperLink and the ServerApp) and `--target client` (one site).
# Build from the repository root:  docker build -f deploy/Dockerfile --target server -t fedgrasp-server .
# Certificates and keys are never baked in: they are mounted at run time (see deploy/compose.yaml).
# BASE: any image with Python 3.11+ and its venv module (Debian's python3-venv); where no registry is
# reachable, deploy/base-image.sh builds one from Debian's packages.
ARG BASE=python:3.11-slim-bookworm
FROM ${BASE} AS base
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH
# torch first, pinned as in the Makefile; pass --build-arg TORCH_INDEX_URL=... for a CPU-only wheel index,
# or WHEELS=DIR with DIR mounted into the build (podman build --volume DIR:DIR:ro) for local wheels
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
ARG WHEELS=
# PIP_CERT: a CA bundle mounted into the build, behind a TLS-inspecting proxy (unset: the image's own)
ARG PIP_CERT
RUN python3 -m venv /opt/venv \
 && pip install ${WHEELS:+--find-links "$WHEELS"} "torch==${TORCH_VERSION}" ${TORCH_INDEX_URL:+--index-url "${TORCH_INDEX_URL}"}
WORKDIR /app
# the dependencies alone first: this layer stays cached until pyproject.toml changes
COPY pyproject.toml README.md ./
RUN python3 -c "import tomllib; print(chr(10).join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
      > /tmp/requirements.txt \
 && pip install ${WHEELS:+--find-links "$WHEELS"} -r /tmp/requirements.txt
# the sources (deploy/Dockerfile.dockerignore lets in scenarios, shared, server, client and
# deploy's federations and certs.py): one layer, since each layer is a full copy under vfs storage
COPY . ./
# editable: `server` submits this folder (it holds pyproject.toml) as the Flower app
RUN pip install --no-deps -e . \
 && useradd --uid 1000 --create-home fedgrasp \
 && mkdir -p /data /runs /ycb \
 && chown fedgrasp /data /runs /ycb
# started as root, the entry point copies the mounted keys to a tmpfs readable by `fedgrasp` alone
# and runs the command as `fedgrasp` (deploy/entrypoint.sh); the host's key files need not be readable by uid 1000
ENTRYPOINT ["/app/deploy/entrypoint.sh"]

FROM base AS server
# the sites' port is nginx passing Flower's Fleet API alone (server/proxy.py); the SuperLink, with its
# unauthenticated Control API, listens on the container's loopback
USER root
RUN apt-get update && apt-get install -y --no-install-recommends nginx && rm -rf /var/lib/apt/lists/* \
 && nginx -v
EXPOSE 9092
VOLUME ["/runs"]
CMD ["server", "--help"]

FROM base AS client
ENV FEDGRASP_YCB_ROOT=/ycb
VOLUME ["/data"]
CMD ["client", "--help"]
