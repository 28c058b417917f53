# air2 container image. Docker cannot run on the project's machines, so this
# file is not built in CI yet (the deployment issue adds hadolint and the
# manifest checks); its build step is the same `cargo build` CI runs, and
# build.rs fetches the pinned ONNX Runtime wheel from PyPI as it does there.

FROM rust:1.95-slim-bookworm AS builder
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-pip \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin air2

FROM debian:bookworm-slim AS runtime
RUN useradd --system --uid 10001 --no-create-home air2
# runtime::locate looks in ../lib from the executable.
COPY --from=builder /src/.ort/onnxruntime-1.31.1/libonnxruntime.so.1.31.1 /usr/local/lib/
COPY --from=builder /src/target/release/air2 /usr/local/bin/air2
COPY --from=builder /src/tests/fixtures/intersections.tfrecord /usr/local/share/air2/fixtures/
USER 10001
ENTRYPOINT ["/usr/local/bin/air2"]
CMD ["--help"]
