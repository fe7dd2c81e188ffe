# Multi-stage build of both PrefView nodes.
#   docker build -f deploy/Dockerfile -t prefview:latest .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin control-node --bin sim-arm --bin learner-node

FROM debian:bookworm-slim
RUN useradd --system --create-home --home-dir /var/lib/prefview prefview
COPY --from=build /src/target/release/control-node /src/target/release/sim-arm /src/target/release/learner-node /usr/local/bin/
COPY deploy/config /etc/prefview
USER prefview
WORKDIR /var/lib/prefview
ENTRYPOINT []
CMD ["learner-node", "--help"]
