# syntax=docker/dockerfile:1.7
#
# GLFeat feature-extraction service. One Dockerfile, two variants picked by build arguments:
#
#   GPU (default; CUDA runtime base, torch's CUDA build from PyPI):
#     docker build -f docker/Dockerfile -t glfeat:gpu .
#   CPU (plain Ubuntu base, torch's CPU build):
#     docker build -f docker/Dockerfile -t glfeat:cpu \
#       --build-arg BASE_IMAGE=ubuntu:24.04 \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu \
#       --build-arg GLFEAT_DEVICE=cpu .
#
# One container runs one server process on one device: give each container one GPU (docker run --gpus device=N, or the
# compose file's device_ids) and run one container per GPU. The trained weights are package data of glfeat
# (glfeat/weights/glfeat.pth), so they are inside the image; GLFEAT_WEIGHTS=/path/in/a/volume.pth serves another
# checkpoint instead.
#
# API keys: the image binds 0.0.0.0, so the service refuses to start without a keys file. Make one with
# `glfeat keys add KEY_ID --file FILE` (it prints the new token once) and mount it read-only:
#   docker run --gpus device=0 -p 8000:8000 -v "$PWD/secrets/api-keys:/run/secrets/glfeat_api_keys:ro" \
#     -e GLFEAT_API_KEYS_FILE=/run/secrets/glfeat_api_keys glfeat:gpu
# The file must be readable by uid 10001 (it holds hashes only: chmod 0644 is fine). Clients then send
# `Authorization: Bearer <token>`; /healthz and /readyz (the health check below) stay open.
#
# The tree holds four distributions, all installed into the image's virtual environment: glfeat-contract (contract/,
# the wire format and options), glfeat (., the model library), glfeat-service (service/, the server) and
# glfeat-client (clients/, the client and its command line).

ARG BASE_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04

# ---------------------------------------------------------------------------------------------------------- builder
FROM ${BASE_IMAGE} AS builder

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://pypi.org/simple

ENV DEBIAN_FRONTEND=noninteractive \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_INPUT=1 \
    PATH=/opt/venv/bin:$PATH

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv

# 1. torch alone: the largest layer, rebuilt only when TORCH_VERSION or the index changes.
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

# 2. the other dependencies, read from the four pyproject files only (docker/deps.py leaves out torch and the four
#    in-tree distributions): editing the code or a README does not invalidate this layer.
COPY docker/deps.py /src/docker/deps.py
COPY pyproject.toml /src/
COPY contract/pyproject.toml /src/contract/
COPY service/pyproject.toml /src/service/
COPY clients/pyproject.toml /src/clients/
RUN --mount=type=cache,target=/root/.cache/pip \
    python /src/docker/deps.py /src/contract/pyproject.toml /src/pyproject.toml /src/service/pyproject.toml \
        /src/clients/pyproject.toml > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt

# 3. the four distributions from the source (weights included, see .dockerignore), into site-packages, not editable,
#    without dependencies (all installed above; `pip check` proves it). `glfeat serve --help` and `glfeat keys --help`
#    find the service's sub-commands through their entry points; `glfeat info` loads the shipped weights, so a broken
#    checkpoint fails the build here.
COPY README.md /src/
COPY contract/README.md /src/contract/
COPY contract/glfeat_contract/ /src/contract/glfeat_contract/
COPY glfeat/ /src/glfeat/
COPY service/README.md /src/service/
COPY service/glfeat_service/ /src/service/glfeat_service/
COPY clients/README.md /src/clients/
COPY clients/glfeat_client/ /src/clients/glfeat_client/
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install --no-deps /src/contract /src /src/service /src/clients \
    && pip check \
    && python -c "import glfeat, glfeat_contract, glfeat_client, glfeat_service.app, glfeat_service.cli" \
    && glfeat serve --help > /dev/null \
    && glfeat keys --help > /dev/null \
    && glfeat info --device cpu

# ---------------------------------------------------------------------------------------------------------- runtime
FROM ${BASE_IMAGE} AS runtime

ARG GLFEAT_DEVICE=cuda

ENV DEBIAN_FRONTEND=noninteractive

RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 glfeat \
    && useradd --system --uid 10001 --gid glfeat --create-home --home-dir /home/glfeat --shell /usr/sbin/nologin glfeat

COPY --from=builder /opt/venv /opt/venv
COPY --chmod=0755 docker/healthcheck.py /usr/local/bin/glfeat-healthcheck

# The service's settings are GLFEAT_* variables (see service/glfeat_service/settings.py); override any of them with
# docker run -e.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    GLFEAT_HOST=0.0.0.0 \
    GLFEAT_PORT=8000 \
    GLFEAT_DEVICE=${GLFEAT_DEVICE}

USER 10001:10001
WORKDIR /home/glfeat
EXPOSE 8000

# Ready = model loaded and warmed up; the start period covers the weights load and the first CUDA context.
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 CMD ["glfeat-healthcheck"]

# Exec form: the server is PID 1's only child under `docker run --init` (compose: init: true) and gets SIGTERM for a
# graceful drain. One process, one device per container: scale with more containers, not more workers.
ENTRYPOINT ["python", "-m", "glfeat_service"]
