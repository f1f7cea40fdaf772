# syntax=docker/dockerfile:1
# Equi-GSPR registration service: one `equigspr serve` (one uvicorn process) per container.
#
#   CPU (default):  docker build -t equigspr:0.1.0 .
#   CUDA:           docker build --build-arg VARIANT=cuda -t equigspr:0.1.0-cuda .
#   run:            docker run --rm -p 8000:8000 equigspr:0.1.0
#
# Stages: base-cpu / base-cuda (the interpreter) -> builder (creates /opt/venv from the locked
# requirements, then `pip install --no-deps .`) -> runtime (the base again, plus /opt/venv
# alone: no compiler, no pip cache, no sources, no torch). The shipped ONNX models are package
# data of `service`, so they live inside the venv. docs/deploy.md explains every knob.
#
# The builder's two RUN lines are also run, without Docker, by tests/deploy/test_image_env.py.

# cpu | cuda: picks the base image and the lock file (requirements/serve.txt | serve-cuda.txt)
ARG VARIANT=cpu
ARG CPU_BASE_IMAGE=python:3.11-slim-bookworm
# onnxruntime-gpu 1.31.1 (PyPI) is built for CUDA 13.x + cuDNN 9 (its wheel metadata names
# nvidia-cuda-runtime~=13.0 and nvidia-cudnn-cu13~=9.0); on a CUDA 12 image its CUDA provider
# fails to load and sessions fall back to CPU. CUDA 13 needs an NVIDIA driver >= 580 on the node.
# Ubuntu 22.04 ships python3.11 (universe); no PPA needed.
ARG CUDA_BASE_IMAGE=nvidia/cuda:13.0.2-cudnn-runtime-ubuntu22.04

# ---------------------------------------------------------------------------------------
FROM ${CPU_BASE_IMAGE} AS base-cpu
ENV EQUIGSPR_PROVIDERS=cpu

FROM ${CUDA_BASE_IMAGE} AS base-cuda
# the distribution's python3.11 follows the base image's security updates; pinning its
# Debian revision would break the build whenever Ubuntu publishes one
# hadolint ignore=DL3008
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3.11 python3.11-venv \
    && rm -rf /var/lib/apt/lists/*
ENV EQUIGSPR_PROVIDERS=cuda,cpu

# ---------------------------------------------------------------------------------------
# base-cpu or base-cuda: a stage of this file, not an image to tag (hadolint cannot tell)
# hadolint ignore=DL3006
FROM base-${VARIANT} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv

# ---------------------------------------------------------------------------------------
FROM base AS builder
ARG VARIANT
ENV PYTHON=python3.11 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# the locked third-party environment first: this layer is rebuilt only when a lock changes
COPY docker/install-runtime.sh docker/
COPY requirements/ requirements/
RUN --mount=type=cache,target=/root/.cache/pip \
    sh docker/install-runtime.sh "$VIRTUAL_ENV" "$VARIANT" . deps
# then the project itself (model/, export/ and service/ are one distribution; torch is only
# in its train extra, which is never installed here)
COPY pyproject.toml README.md ./
COPY model/ model/
COPY export/ export/
COPY service/ service/
RUN --mount=type=cache,target=/root/.cache/pip \
    sh docker/install-runtime.sh "$VIRTUAL_ENV" "$VARIANT" . project

# ---------------------------------------------------------------------------------------
FROM base AS runtime
ARG VARIANT
LABEL org.opencontainers.image.title="equigspr" \
      org.opencontainers.image.description="Equi-GSPR point cloud registration service (ONNX Runtime, FastAPI)" \
      org.opencontainers.image.version="0.1.0" \
      io.equigspr.variant="${VARIANT}"

# a fixed numeric non-root user, so that Kubernetes' runAsNonRoot can verify it
RUN groupadd --system --gid 10001 equigspr \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
       --shell /usr/sbin/nologin equigspr
COPY --from=builder /opt/venv /opt/venv

# Configuration is environment only (service/settings.py, prefix EQUIGSPR_; docs/settings.md).
# PORT, when a platform sets it, wins over EQUIGSPR_PORT. Thread counts: set
# EQUIGSPR_INTRA_OP_THREADS and EQUIGSPR_CPU_THREADS to the CPUs the container may use
# (onnxruntime's default counts the host's cores, not the container's quota); BLAS stays at
# one thread because the service parallelises across requests itself. MALLOC_ARENA_MAX=2:
# glibc's per-thread malloc arenas each keep their own freed memory, so the resident size
# grows to the sum of their peaks; two arenas keep it near the memory budget's (docs/deploy.md).
ENV PATH=/opt/venv/bin:$PATH \
    EQUIGSPR_HOST=0.0.0.0 \
    EQUIGSPR_PORT=8000 \
    EQUIGSPR_LOG_FORMAT=json \
    EQUIGSPR_LOG_LEVEL=INFO \
    EQUIGSPR_REQUIRE_CUDA=false \
    EQUIGSPR_WARMUP=true \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    MALLOC_ARENA_MAX=2

# nothing is written at run time except temporary upload spools: /tmp (a tmpfs or emptyDir
# when the root filesystem is read-only)
WORKDIR /tmp
USER 10001:10001
EXPOSE 8000
# ready = models loaded and warmed (urlopen raises on any non-2xx answer); no curl in the image
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % (os.environ.get('PORT') or os.environ.get('EQUIGSPR_PORT') or '8000'), timeout=4)"]
STOPSIGNAL SIGTERM
# one server process: `exec` replaces the shell, so uvicorn is PID 1 and gets SIGTERM itself.
# Scale with more containers (replicas), not more processes per container.
CMD ["sh", "-c", "exec equigspr serve --host \"${EQUIGSPR_HOST}\" --port \"${PORT:-${EQUIGSPR_PORT}}\""]
