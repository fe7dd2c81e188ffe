# Both nodes on one host, linked by iceoryx2 shared memory.
#   docker compose -f deploy/docker-compose.yml up --build
# iceoryx2 keeps its state in /dev/shm and /tmp/iceoryx2: both containers
# must see the same ones (ipc: host plus the two bind mounts), and the same
# shm.prefix / link.prefix in their configs.
x-prefview: &prefview
  image: prefview:latest
  ipc: host
  volumes:
    - /dev/shm:/dev/shm
    - /tmp/iceoryx2:/tmp/iceoryx2
    - ./config/one-host:/etc/prefview:ro
    - sessions:/var/lib/prefview/sessions
  environment:
    RUST_LOG: info

services:
  control-node:
    <<: *prefview
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["control-node", "serve", "--config", "/etc/prefview/control.toml"]
    restart: on-failure
    stop_signal: SIGTERM

  learner-node:
    <<: *prefview
    depends_on:
      - control-node
    command: ["learner-node", "session", "--config", "/etc/prefview/learner.toml"]
    restart: "no"
    # The operator's page (operator.kind = "web"): published on the host's
    # loopback only; the container binds 0.0.0.0 (see learner.toml [ui]).
    ports:
      - "127.0.0.1:8765:8765"

volumes:
  sessions:
