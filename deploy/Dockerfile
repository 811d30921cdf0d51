# fedgrasp images: `--target server` (the SuperLink and the ServerApp) and `--target client` (one site).
# Build from the repository root:  docker build -f deploy/Dockerfile --target server -t fedgrasp-server .
# Certificates and keys are never baked in: they are mounted at run time (see deploy/compose.yaml).
FROM python:3.11-slim-bookworm AS base
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
# torch first, pinned as in the Makefile; pass --build-arg TORCH_INDEX_URL=... for a CPU-only wheel index
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
RUN pip install "torch==${TORCH_VERSION}" ${TORCH_INDEX_URL:+--index-url "${TORCH_INDEX_URL}"}
WORKDIR /app
COPY pyproject.toml README.md ./
COPY scenarios scenarios
COPY shared shared
COPY server server
COPY client client
COPY deploy/federations deploy/federations
COPY deploy/__init__.py deploy/certs.py deploy/
# editable: `server` submits this folder (it holds pyproject.toml) as the Flower app
RUN pip install -e . \
 && useradd --uid 1000 --create-home fedgrasp \
 && mkdir -p /data /runs /ycb \
 && chown fedgrasp /data /runs
USER fedgrasp

FROM base AS server
# one HTTP port carries Flower's Fleet, Control and runtime APIs: publish it on a private network only
EXPOSE 9092
VOLUME ["/runs"]
CMD ["server", "--help"]

FROM base AS client
ENV FEDGRASP_YCB_ROOT=/ycb
VOLUME ["/data"]
CMD ["client", "--help"]
