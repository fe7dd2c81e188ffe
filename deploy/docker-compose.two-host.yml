# The lab's two hosts as two containers: the control node (simulated arm) and
# the learner, linked by ROS 2 over a bridge network that stands for the arm
# LAN, each with its own address there, and discovery kept on it
# (--interface sets ros2.interfaces).
#
#   scripts/docker-images                       # once: the images, from Debian's packages
#   docker-compose -f deploy/docker-compose.two-host.yml up --exit-code-from learner-node
#   docker-compose -f deploy/docker-compose.two-host.yml run --rm inspect cat sessions/two-host/report.md
#   docker-compose -f deploy/docker-compose.two-host.yml down -v
#
# Networks: `arm-lan` is not NATed out (as a lab's arm LAN); the learner is
# also on `office`, where its operator page is published. arm-lan is not
# `internal: true`: Docker's rule for internal networks drops every packet
# whose destination is outside the subnet, so DDS discovery's multicast
# (239.255.0.1) never arrives (measured: 223 SPDP packets dropped by
# DOCKER-ISOLATION-STAGE-1, no peer ever discovered).
# Environment (all optional): PREFVIEW_CONFIG (default ./config/two-host-compose),
# PREFVIEW_LAN_SUBNET / PREFVIEW_CONTROL_ADDR / PREFVIEW_LEARNER_ADDR
# (default 10.56.0.0/24, .10, .20: pick a free range if that one is taken),
# ROS_DOMAIN_ID (default 42), PREFVIEW_UI_PUBLISH (default 127.0.0.1:8765).
x-node: &node
  image: prefview:latest
  read_only: true
  # No capabilities and no privilege gained through exec (setuid and the
  # like): the nodes need none, running as the image's prefview user.
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  tmpfs:
    - /tmp
  environment:
    ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-42}

services:
  control-node:
    <<: *node
    command: ["control-node", "serve", "--config", "/etc/prefview/control.toml", "--interface", "${PREFVIEW_CONTROL_ADDR:-10.56.0.10}"]
    volumes:
      - ${PREFVIEW_CONFIG:-./config/two-host-compose}:/etc/prefview:ro
    networks:
      arm-lan:
        ipv4_address: ${PREFVIEW_CONTROL_ADDR:-10.56.0.10}
    # Brought back after a crash (a process killed from outside: `docker
    # kill` and `docker stop` count as an operator's stop and are not undone).
    restart: on-failure
    healthcheck:
      test: ["CMD", "control-node", "ping", "--config", "/etc/prefview/control.toml", "--timeout-s", "20"]
      interval: 10s
      timeout: 25s
      start_period: 60s
      retries: 3

  learner-node:
    <<: *node
    depends_on:
      control-node:
        condition: service_healthy
    command: ["learner-node", "session", "--config", "/etc/prefview/learner.toml", "--interface", "${PREFVIEW_LEARNER_ADDR:-10.56.0.20}", "--session-dir", "/var/lib/prefview/sessions/two-host"]
    volumes:
      - ${PREFVIEW_CONFIG:-./config/two-host-compose}:/etc/prefview:ro
      - sessions:/var/lib/prefview/sessions
    networks:
      arm-lan:
        ipv4_address: ${PREFVIEW_LEARNER_ADDR:-10.56.0.20}
      office: {}
    restart: on-failure
    healthcheck:
      test: ["CMD", "learner-node", "status", "--session-dir", "/var/lib/prefview/sessions/two-host"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 3
    ports:
      - "${PREFVIEW_UI_PUBLISH:-127.0.0.1:8765}:8765"

  inspect:
    image: prefview:latest
    profiles: ["tools"]
    network_mode: none
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    working_dir: /var/lib/prefview
    volumes:
      - sessions:/var/lib/prefview/sessions

networks:
  arm-lan:
    driver_opts:
      com.docker.network.bridge.enable_ip_masquerade: "false"
    ipam:
      config:
        - subnet: ${PREFVIEW_LAN_SUBNET:-10.56.0.0/24}
  office: {}

volumes:
  sessions:
