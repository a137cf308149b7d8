# syntax=docker/dockerfile:1
# Multi-stage build of cac-server and cac-train on Debian 12 (bookworm), CPU libtorch 2.13.0 from PyPI wheels.
# Every RUN step below was executed by hand on Debian 12 (see README, "Docker image").

FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-pip binutils \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# libtorch first, in its own layer: it changes only with the torch version.
COPY scripts/setup-libtorch.sh scripts/setup-libtorch.sh
RUN CAC_LIBTORCH_DIR=/opt/libtorch CAC_WHEEL_CACHE=/tmp/wheels bash scripts/setup-libtorch.sh && rm -rf /tmp/wheels
ENV LIBTORCH=/opt/libtorch
# The whole workspace: the root manifest names every member and the facade's tests, benches and examples.
COPY Cargo.toml Cargo.lock ./
COPY build build
COPY crates crates
COPY proto proto
# sqlx::migrate! embeds the migrations at compile time.
COPY migrations migrations
COPY src src
COPY benches benches
COPY examples examples
COPY tests tests
# Each binary from its own crate: the server's build compiles no trainer code, and the other way round.
RUN cargo build --release --locked -p cac-server --bin cac-server \
 && cargo build --release --locked -p cac-train --bin cac-train

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates libstdc++6 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /srv/cac --create-home cac
# Only the runtime libraries libtorch_cpu.so needs, at the path the binaries' rpath names.
COPY --from=build /opt/libtorch/lib/libtorch_cpu.so /opt/libtorch/lib/libc10.so /opt/libtorch/lib/libgomp.so.1 \
     /opt/libtorch/lib/libcudart.so.13 /opt/libtorch/lib/libcupti.so.13 /opt/libtorch/lib/
COPY --from=build /src/target/release/cac-server /src/target/release/cac-train /usr/local/bin/
COPY --chown=cac:cac models /srv/cac/models
COPY migrations /srv/cac/migrations
# The SQLite store, the kept traffic snapshot and the versions the fleet deploys live in volumes the
# non-root user owns (Kubernetes mounts emptyDirs there, under a read-only root file system).
RUN mkdir -p /srv/cac/data /srv/cac/fleet-models && chown cac:cac /srv/cac/data /srv/cac/fleet-models
VOLUME ["/srv/cac/data", "/srv/cac/fleet-models"]
WORKDIR /srv/cac
USER cac
ENV CAC_MODEL=/srv/cac/models/default \
    CAC_MODEL_DIR=/srv/cac/fleet-models \
    CAC_HTTP_ADDR=0.0.0.0:8080 \
    CAC_GRPC_ADDR=0.0.0.0:50051 \
    CAC_DATA_DIR=/srv/cac/data \
    CAC_DATABASE_URL=sqlite:///srv/cac/data/features.db
EXPOSE 8080 50051 9090
# bash's /dev/tcp keeps the image free of curl.
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD bash -c 'exec 3<>/dev/tcp/127.0.0.1/8080 && printf "GET /healthz HTTP/1.0\r\n\r\n" >&3 && grep -q "200 OK" <&3'
ENTRYPOINT ["/usr/local/bin/cac-server"]
