# syntax=docker/dockerfile:1.7
#
# cvp images (see deploy/README.md):
#   docker build -t cvp-server .                     # GPU server (default, last stage: runtime)
#   docker build --target client -t cvp-client .     # controller-PC client, no libtorch
#
# The builder uses the same scripts as CI: scripts/setup-venv.sh (project venv with
# torch==2.13.0 from PyPI, which provides libtorch) and scripts/build.sh --release.
# scripts/check-deploy.sh checks that, and that every COPY source exists.

ARG RUST_IMAGE=rust:1.95-bookworm
ARG CUDA_IMAGE=nvidia/cuda:13.0.2-base-ubuntu24.04
ARG CLIENT_IMAGE=debian:bookworm-slim

# ---------------------------------------------------------------------------------------------
FROM ${RUST_IMAGE} AS builder
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv python3-pip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# The venv layer only depends on the set-up scripts, so code changes do not reinstall torch.
COPY scripts/setup-venv.sh scripts/env.sh scripts/net.sh scripts/
RUN --mount=type=cache,target=/root/.cache/pip \
    bash scripts/setup-venv.sh
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/usr/local/cargo/git \
    bash scripts/build.sh --release
# Lay out binaries, the libtorch/CUDA libraries from the venv and the demo bundle under /stage,
# then check that everything resolves and that cvp-server links libtorch_cuda (NOTES: with
# --as-needed it gets dropped and CUDA reports unavailable); CVP_REQUIRE_TORCH_CUDA=0 skips that.
ARG CVP_REQUIRE_TORCH_CUDA=1
RUN bash deploy/docker/stage-runtime.sh stage \
      "$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
      target/release bundles/demo /stage \
 && bash deploy/docker/stage-runtime.sh verify /stage

# ---------------------------------------------------------------------------------------------
# Client only: the gRPC client for the controller PC. No libtorch, no CUDA.
FROM ${CLIENT_IMAGE} AS client
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 cvp \
 && useradd --system --uid 10001 --gid cvp --home-dir /nonexistent --shell /usr/sbin/nologin cvp
COPY --from=builder /stage/client/cvp-client /usr/local/bin/cvp-client
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/cvp-client"]
CMD ["--help"]

# ---------------------------------------------------------------------------------------------
# GPU server: CUDA base (driver libraries come from the NVIDIA container runtime), the binaries,
# libtorch and the CUDA 13 user-space libraries from the torch wheel, the demo bundle.
FROM ${CUDA_IMAGE} AS runtime
RUN groupadd --system --gid 10001 cvp \
 && useradd --system --uid 10001 --gid cvp --home-dir /opt/cvp --shell /usr/sbin/nologin cvp
COPY --from=builder /stage/opt/ /opt/
COPY --chown=root:root deploy/docker/server.toml /etc/cvp/server.toml
COPY deploy/docker/stage-runtime.sh /opt/cvp/libexec/stage-runtime.sh
RUN bash /opt/cvp/libexec/stage-runtime.sh verify /
ENV PATH=/opt/cvp/bin:${PATH} \
    LD_LIBRARY_PATH=/opt/cvp/lib:/opt/nvidia/cu13/lib:/opt/nvidia/cudnn/lib:/opt/nvidia/cusparselt/lib:/opt/nvidia/nccl/lib:/opt/nvidia/nvshmem/lib \
    CVP_CONFIG=/etc/cvp/server.toml \
    CUDA_CACHE_PATH=/tmp/cuda-cache \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
# Bundle, ports and device come from /etc/cvp/server.toml; override them with CVP_BUNDLE,
# CVP_LISTEN, CVP_METRICS_LISTEN, CVP_DEVICE (see docs/operations.md).
WORKDIR /opt/cvp
USER 10001:10001
EXPOSE 50051 9400
STOPSIGNAL SIGTERM
# gRPC health (grpc.health.v1): exits 0 only when the server reports SERVING (after warm-up,
# not while draining). Follows CVP_LISTEN's port when it is set.
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
  CMD ["/bin/sh", "-c", "port=\"${CVP_LISTEN:-0.0.0.0:50051}\"; exec cvp-client health --server \"http://127.0.0.1:${port##*:}\""]
ENTRYPOINT ["/opt/cvp/bin/cvp-server"]
CMD ["--config", "/etc/cvp/server.toml"]
