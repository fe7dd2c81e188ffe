# Both nodes on one host, in two containers, linked by iceoryx2 shared memory.
#
#   scripts/docker-images                       # once: the images, from Debian's packages
#   docker-compose -f deploy/docker-compose.yml up --exit-code-from learner-node
#   docker-compose -f deploy/docker-compose.yml run --rm inspect cat sessions/compose/report.md
#   docker-compose -f deploy/docker-compose.yml run --rm inspect learner-node record check sessions/compose/session.mcap
#   docker-compose -f deploy/docker-compose.yml down -v   # -v also drops the session volume
#
# What iceoryx2 needs shared, and nothing more:
# - the same /dev/shm: the `ipc` service owns an IPC namespace (`ipc:
#   shareable`, with its /dev/shm of shm_size) and both nodes join it. A holder
#   of its own, not a node, so a node restarted by its restart policy joins the
#   same /dev/shm again (a restarted owner would get a new, empty one);
# - the same /tmp/iceoryx2 (its node and service files): the named volume
#   `iceoryx2`;
# - the same uid (10001, the image's `prefview` user) and the same prefix in
#   both configs (shm.prefix = link.prefix).
# No `ipc: host`, no host /dev/shm or /tmp bind.
#
# Environment (all optional): PREFVIEW_CONFIG (the folder with control.toml and
# learner.toml, default ./config/one-host), PREFVIEW_UI_PUBLISH (where the
# operator's page is published on the host, default 127.0.0.1:8765).
x-node: &node
  image: prefview:latest
  ipc: "service:ipc"
  read_only: true
  # No capabilities and no privilege gained through exec (setuid and the
  # like): the nodes need none, running as the image's prefview user.
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  tmpfs:
    - /tmp
  volumes:
    - iceoryx2:/tmp/iceoryx2
    - ${PREFVIEW_CONFIG:-./config/one-host}:/etc/prefview:ro

services:
  ipc:
    image: prefview:latest
    command: ["sleep", "infinity"]
    init: true
    ipc: shareable
    # A 640×480 rgba frame is 1.2 MB; iceoryx2 keeps a few per port.
    shm_size: 256m
    network_mode: none
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]

  control-node:
    <<: *node
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      target: source
    command: ["control-node", "serve", "--config", "/etc/prefview/control.toml"]
    network_mode: none
    restart: on-failure
    stop_signal: SIGTERM
    # The learner starts once this has passed (the first check runs one
    # interval after the start); a ping over iceoryx2 costs well under 0.1 s.
    healthcheck:
      test: ["CMD", "control-node", "ping", "--config", "/etc/prefview/control.toml", "--timeout-s", "20"]
      interval: 5s
      timeout: 25s
      start_period: 60s
      retries: 3

  learner-node:
    <<: *node
    depends_on:
      control-node:
        condition: service_healthy
    volumes:
      - iceoryx2:/tmp/iceoryx2
      - ${PREFVIEW_CONFIG:-./config/one-host}:/etc/prefview:ro
      - sessions:/var/lib/prefview/sessions
    command: ["learner-node", "session", "--config", "/etc/prefview/learner.toml", "--session-dir", "/var/lib/prefview/sessions/compose"]
    # A restarted learner resumes the same session directory.
    restart: on-failure
    healthcheck:
      test: ["CMD", "learner-node", "status", "--session-dir", "/var/lib/prefview/sessions/compose"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 3
    # The operator's page (operator.kind = "web"): published on the host's
    # loopback only; the container binds 0.0.0.0 (see learner.toml [ui]).
    ports:
      - "${PREFVIEW_UI_PUBLISH:-127.0.0.1:8765}:8765"

  # Tools on the session volume, no link: `run --rm inspect <command>`.
  inspect:
    image: prefview:latest
    profiles: ["tools"]
    network_mode: none
    read_only: true
    working_dir: /var/lib/prefview
    volumes:
      - sessions:/var/lib/prefview/sessions

volumes:
  iceoryx2:
  sessions:
