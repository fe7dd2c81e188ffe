# PrefView's image: both nodes and sim-arm on one shared runtime stage.
#
#   target `host`    the binaries built on this host (target/docker/bin, staged
#                    by scripts/docker-images, which also makes the base image
#                    from Debian's packages): for machines with no registry.
#   target `source`  built from source in a Rust image (the last stage, so the
#                    default): for machines that can pull rust and debian.
#       docker build -f deploy/Dockerfile -t prefview:latest .
#
# The classic builder builds every stage up to the target, so `host` comes
# before the Rust stage and never needs it.
ARG BASE=debian:bookworm-slim

FROM ${BASE} AS runtime
# A fixed non-root uid/gid (10001): the containers of one deployment share
# iceoryx2's files and the session volume, so they must agree on it.
RUN set -eu; \
    groupadd --system --gid 10001 prefview; \
    useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/prefview --no-create-home --shell /usr/sbin/nologin prefview; \
    mkdir -p /var/lib/prefview/sessions /tmp/iceoryx2 /etc/prefview; \
    chown -R 10001:10001 /var/lib/prefview /tmp/iceoryx2; \
    chmod 0750 /var/lib/prefview
# The shipped configs, read-only (root-owned); compose mounts its own over them.
COPY deploy/config /etc/prefview
USER prefview
WORKDIR /var/lib/prefview
CMD ["learner-node", "--help"]

FROM runtime AS host
COPY target/docker/bin/control-node target/docker/bin/sim-arm target/docker/bin/learner-node /usr/local/bin/

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin control-node --bin sim-arm --bin learner-node

FROM runtime AS source
COPY --from=build /src/target/release/control-node /src/target/release/sim-arm /src/target/release/learner-node /usr/local/bin/
