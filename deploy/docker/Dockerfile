# hydra-server on a CUDA GPU. Build from the repository root:
#   docker build -f deploy/docker/Dockerfile -t hydra-server .
# The PyTorch runtime image already holds a CUDA build of torch (and CUDA/cuDNN), so installing
# '.[server]' keeps it (torch>=2.3 is satisfied) instead of pulling another multi-GB wheel.
# Another base needs `python` and `pip` on PATH (the HEALTHCHECK runs `python`).
ARG BASE_IMAGE=pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/hydra
# Metadata and sources only (see /.dockerignore): no venv, no data, no git history.
# The server imports the generated stubs from hydra_client; hydra_sim (pybullet) is not needed.
COPY pyproject.toml README.md ./
COPY hydra_server ./hydra_server
COPY hydra_client ./hydra_client
RUN pip install '.[server]'

# A fixed numeric uid, so Kubernetes' runAsNonRoot can verify it without reading /etc/passwd.
RUN groupadd --gid 10001 hydra \
    && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin hydra
USER 10001:10001
WORKDIR /tmp

# 50051: gRPC (HydraPlanner, grpc.health.v1, reflection); 9100: Prometheus /metrics.
EXPOSE 50051 9100

# The server reports SERVING only after its warm-up plan; model load can take a while, hence
# the long start period.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-m", "hydra_server.grpc_health_probe", "--address", "127.0.0.1:50051"]

# SIGTERM starts the drain (health NOT_SERVING, calls in flight get --grace seconds).
STOPSIGNAL SIGTERM
# Flags given to `docker run IMAGE ...` (or Kubernetes args) are appended; a repeated flag
# overrides the one here, e.g. `--checkpoint /models/hydra.safetensors`.
ENTRYPOINT ["hydra-server", "--host", "0.0.0.0", "--metrics-host", "0.0.0.0", "--checkpoint", "demo"]
