# syntax=docker/dockerfile:1
#
# air2 container images (docs/operations.md#the-container):
#   docker build -t air2:0.1.0 .                                  # the service (default target)
#   docker build --target trainer -t air2-train:0.1.0 .           # the trainer, for deploy/kubernetes/training
#   docker build --target trainer-gpu -t air2-train-gpu:0.1.0 .   # the trainer with Vulkan, for training/train-air-job.yaml
#
# Docker cannot run on the project's machines, so these images are not built
# in CI. What CI does check (scripts/check-deploy.sh): hadolint, and that every
# COPY source exists in the repository or is an output of the build command.
# The build commands are the ones CI and the README use; build.rs fetches the
# pinned ONNX Runtime wheel from PyPI (sha256-checked) during `cargo build`,
# as it does there. A failed fetch is only a warning in build.rs, but the
# COPY of the library below then fails, so no image ships without it.
#
# Base images are pinned by tag: the Rust toolchain the project requires
# (rust-version = 1.95) on Debian 12, and a dated Debian 12 slim snapshot for
# the runtime (same glibc as the builder; the ONNX Runtime wheel needs
# glibc >= 2.28 and libstdc++, which bookworm-slim has). Pin digests as well
# (`@sha256:…`) when publishing from a registry you can query.

# ---------------------------------------------------------------- sources ----
FROM rust:1.95.0-slim-bookworm AS source
# build.rs runs `python3 -m pip download onnxruntime==<pinned>` and checks the
# wheel's sha256, so the pip version cannot change what goes into the image;
# pinning the Debian package version would only break the build at the next
# bookworm point release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-pip \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# .dockerignore keeps target/, .git and local data out of the context.
COPY . .

# ---------------------------------------------------------------- builder ----
# build.rs puts the ONNX Runtime library in its OUT_DIR; /out/lib/ collects
# it for the runtime stages (the version is build.rs's, written once there).
FROM source AS builder
RUN cargo build --release --locked -p air2 \
    && mkdir -p /out/lib \
    && cp target/release/build/air2-*/out/onnxruntime/libonnxruntime.so.* /out/lib/

# -------------------------------------------------------- trainer builder ----
FROM source AS trainer-builder
RUN cargo build --release --locked -p air2-train \
    && mkdir -p /out/lib \
    && cp target/release/build/air2-*/out/onnxruntime/libonnxruntime.so.* /out/lib/

# ---------------------------------------------------------------- trainer ----
# Not built by default (BuildKit builds only the stages the target needs).
FROM debian:bookworm-20260824-slim AS trainer
RUN groupadd --system --gid 10001 air2 \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --no-log-init \
       --home-dir /nonexistent --shell /usr/sbin/nologin air2
COPY --from=trainer-builder /out/lib/ /usr/local/lib/
COPY --from=trainer-builder /src/target/release/air2-train /usr/local/bin/air2-train
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["air2-train"]
CMD ["--help"]

# ---------------------------------------------------- trainer-gpu builder ----
# The trainer with burn's Vulkan backend (`device = "vulkan:N"`); the feature
# builds from crates.io alone, no GPU SDK.
FROM source AS trainer-gpu-builder
RUN cargo build --release --locked -p air2-train --features vulkan \
    && mkdir -p /out/lib \
    && cp target/release/build/air2-*/out/onnxruntime/libonnxruntime.so.* /out/lib/

# ------------------------------------------------------------ trainer-gpu ----
# Not built by default. The image brings only the Vulkan loader (libvulkan1);
# the NVIDIA driver and its Vulkan ICD come from the host, mounted by the
# NVIDIA container runtime for the `graphics` capability (compute,utility
# alone brings no Vulkan ICD). NVIDIA_VISIBLE_DEVICES comes from the device
# plugin (Kubernetes) or `docker run --gpus`.
FROM debian:bookworm-20260824-slim AS trainer-gpu
# As in the source stage: pinning the Debian package version would only break
# the build at the next bookworm point release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libvulkan1 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 air2 \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --no-log-init \
       --home-dir /nonexistent --shell /usr/sbin/nologin air2
ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
COPY --from=trainer-gpu-builder /out/lib/ /usr/local/lib/
COPY --from=trainer-gpu-builder /src/target/release/air2-train /usr/local/bin/air2-train
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["air2-train"]
CMD ["--help"]

# ---------------------------------------------------------------- runtime ----
# The service: the default target (last stage).
FROM debian:bookworm-20260824-slim AS runtime
LABEL org.opencontainers.image.title="air2" \
      org.opencontainers.image.description="AIR² joint motion prediction gRPC service" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 air2 \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --no-log-init \
       --home-dir /nonexistent --shell /usr/sbin/nologin air2
# ONNX Runtime is loaded at run time (ort's load-dynamic); runtime::locate
# finds it in ../lib from the executable (/usr/local/bin -> /usr/local/lib).
# The default models are compiled into the binary.
COPY --from=builder /out/lib/ /usr/local/lib/
COPY --from=builder /src/target/release/air2 /usr/local/bin/air2
COPY deploy/air2.toml /etc/air2/air2.toml
# A few scenarios for `air2 loadtest` smoke tests against a running container.
COPY tests/fixtures/intersections.tfrecord /usr/local/share/air2/fixtures/intersections.tfrecord
USER 10001:10001
# gRPC (air2.v1.PredictionService, grpc.health.v1, reflection) and GET /metrics.
EXPOSE 50051 9090
# The server drains on SIGTERM (health NOT_SERVING, GOAWAY, in-flight requests
# answered) for up to server.drain_timeout_s = 20 s: give `docker stop` -t 30.
STOPSIGNAL SIGTERM
# Exits 0 only while the server reports SERVING (not while models load or
# during a drain). start-period covers model loading and warm-up.
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["air2", "health", "--addr", "127.0.0.1:50051", "--timeout", "3"]
ENTRYPOINT ["air2"]
CMD ["serve", "--config", "/etc/air2/air2.toml"]
