# covplan planning service image: build the release binary, then run it as a non-root user on a slim base.
# Build from the repository root: `docker build -f docker/Dockerfile .` (see docker/test-image.sh for the
# podman recipe on machines without a registry).

FROM docker.io/library/rust:1-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs rustfmt.toml clippy.toml ./
COPY .cargo .cargo
COPY proto proto
COPY src src
COPY benches benches
COPY models models
COPY assets assets
# CARGO_NET_OFFLINE lets the build run without a network when the crate cache is mounted in.
ARG CARGO_NET_OFFLINE=false
RUN CARGO_NET_OFFLINE=${CARGO_NET_OFFLINE} cargo build --release --locked --bin covplan \
    && cp target/release/covplan /covplan \
    && strip /covplan

FROM docker.io/library/debian:bookworm-slim
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin covplan
COPY --from=build /covplan /usr/local/bin/covplan
# The models are embedded in the binary; their manifests and README ship alongside for reference.
COPY models /usr/share/covplan/models
# Missions and plan jobs live in /var/lib/covplan (covplan.db, SQLite): mount a volume there.
RUN mkdir -p /var/lib/covplan && chown 10001 /var/lib/covplan
VOLUME /var/lib/covplan
# gRPC and REST share this port. Listening on all interfaces needs a token
# (COVPLAN_AUTH_TOKEN_FILE=/run/secrets/covplan-token) or, knowingly, COVPLAN_INSECURE=true.
ENV COVPLAN_ADDR=0.0.0.0:8080 \
    COVPLAN_LOG_FORMAT=json \
    COVPLAN_DATA_DIR=/var/lib/covplan
USER 10001
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 CMD ["covplan", "healthcheck"]
ENTRYPOINT ["covplan"]
CMD ["serve"]
