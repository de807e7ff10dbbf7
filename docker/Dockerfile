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
# compose file's device_ids) and run one container per GPU. The trained weights ship inside the glfeat package
# (glfeat/weights/glfeat.pth) and so inside the image; the build fails without them unless REQUIRE_WEIGHTS=0 (then
# run with GLFEAT_WEIGHTS=/path/in/a/volume.pth, or GLFEAT_ALLOW_RANDOM_WEIGHTS=1 for smoke tests only).

ARG BASE_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04

# ---------------------------------------------------------------------------------------------------------- builder
FROM ${BASE_IMAGE} AS builder

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://pypi.org/simple
ARG REQUIRE_WEIGHTS=1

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

# 2. the other dependencies, read from the two pyproject files only: code changes do not invalidate this layer.
COPY docker/deps.py /src/docker/deps.py
COPY pyproject.toml README.md /src/
COPY clients/pyproject.toml clients/README.md /src/clients/
RUN --mount=type=cache,target=/root/.cache/pip \
    python /src/docker/deps.py /src/pyproject.toml /src/clients/pyproject.toml > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt

# 3. the source (weights included, see .dockerignore), installed into site-packages, not editable; `glfeat info`
#    loads the shipped weights, so a build without them (or with a broken checkpoint) fails here.
COPY clients/glfeat_client/ /src/clients/glfeat_client/
COPY glfeat/ /src/glfeat/
COPY service/ /src/service/
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install --no-deps /src/clients /src \
    && pip check \
    && python -c "import glfeat, glfeat_client, glfeat_service.app, glfeat_service.cli" \
    && if [ "${REQUIRE_WEIGHTS}" = "1" ]; then glfeat info --device cpu; fi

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

# The service's settings are GLFEAT_* variables (see service/settings.py); override any of them with docker run -e.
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
