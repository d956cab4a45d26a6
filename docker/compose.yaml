# The canflock rig as containers: every node its own container of one image (docker/Dockerfile).
#
#   podman-compose -f docker/compose.yaml up                      (Ctrl-C or `down` stops it)
#   SUPERVISE_DURATION=15 podman-compose -f docker/compose.yaml up -d   (a 15 s run, then idle)
#
# Host networking (network_mode: host): zenoh on tcp/127.0.0.1:${ZENOH_PORT}, and the host's
# CAN interfaces for the vcan variant (compose.vcan.yaml). The simulated bus is a Unix socket in
# CANFLOCK_RUN_DIR, shared by the named volume `run`; /data (bind mount, ${CANFLOCK_DATA}) gets
# bus.log and bus.json (broker), nodes/*.json and *.npz (each node at exit) and rig.rrd (recorder).
#
# Settings (environment or an .env file next to this one):
#   CANFLOCK_IMAGE      image of every node                    localhost/canflock:latest
#   CANFLOCK_BASE       base image of the build (BASE arg)     python:3.12-slim
#   CANFLOCK_DATA       host folder mounted at /data           ../runs/containers
#   SCENARIO            preset name or a file under /data      set-a
#   BUS                 bus URL of every CAN node              simbus:canflock
#   RIG                 rig name (zenoh keys canflock/RIG/...) canflock
#   ZENOH_PORT          the zenoh router's port (127.0.0.1)    17447
#   SUPERVISE_DURATION  seconds the supervisor runs the rig    0 (until stopped)
#   START_TIMEOUT       seconds to wait for every node         60
#   SILENT_AFTER        seconds without a heartbeat before the 5
#                       supervisor counts a node silent (exit 1); the rig's 10 containers on
#                       a quiet 2-core host showed gaps up to 1.45 s (the supervisor prints
#                       every node's longest gap at the end)
#
# Set A has 4 followers (motor-1..4); a scenario with more needs more motor services.
#
# Health (what `depends_on: {condition: service_healthy}` waits for): the zenoh router answers
# on its port; the broker's segment accepts a connection on its socket; a CAN node, the bridge
# and the recorder are healthy once built, on their bus and announced (each writes
# /run/canflock/ready/<name> then, and removes it when it stops: CANFLOCK_READY_DIR); the
# supervisor, which nothing waits for, while it runs. Every check is a stat or a connect from
# python3's standard library: no interpreter start-up of canflock every few seconds.

name: canflock

x-podman:
  in_pod: false  # podman-compose: no pod (containers on the host network, as docker compose)

x-node: &node
  image: ${CANFLOCK_IMAGE:-localhost/canflock:latest}
  network_mode: host
  init: true  # an init process as PID 1 forwards SIGTERM to the node (podman: catatonit)
  stop_grace_period: 20s  # the recorder finishes its .rrd, the broker its log
  environment:
    CANFLOCK_RUN_DIR: /run/canflock
    CANFLOCK_READY_DIR: /run/canflock/ready
  volumes:
    - run:/run/canflock
    - ${CANFLOCK_DATA:-../runs/containers}:/data

x-health: &health  # every 2 s; a cold start (numba's cache, zenoh) may take a minute
  interval: 2s
  timeout: 5s
  retries: 30
  start_period: 120s

x-infrastructure: &infrastructure
  zenoh-router: {condition: service_healthy}
  broker: {condition: service_healthy}

services:
  zenoh-router:
    <<: *node
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE: ${CANFLOCK_BASE:-python:3.12-slim}
    command: ["zenoh-router", "--listen", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', ${ZENOH_PORT:-17447}), 1).close()"]

  broker:
    <<: *node
    command: ["bus", "serve", "canflock", "${SCENARIO:-set-a}",
              "--log", "/data/bus.log", "--stats-out", "/data/bus.json", "--quiet"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "-c", "import socket; s = socket.socket(socket.AF_UNIX); s.settimeout(1); s.connect('/run/canflock/canflock.sock'); s.close()"]

  supervisor:
    <<: *node
    command: ["supervise", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--rig", "${RIG:-canflock}", "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}",
              "--wait-for", "bridge", "--wait-for", "recorder",
              "--duration", "${SUPERVISE_DURATION:-0}", "--start-timeout", "${START_TIMEOUT:-60}",
              "--silent-after", "${SILENT_AFTER:-5}"]
    healthcheck:
      <<: *health
      test: ["CMD", "kill", "-0", "1"]  # it runs (the init process that waits for it)
    depends_on: *infrastructure

  leader:
    <<: *node
    command: ["leader", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/leader"]}
    depends_on: *infrastructure

  motor-1: &motor
    <<: *node
    command: ["motor", "--id", "1", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/motor-1"]}
    depends_on: *infrastructure

  motor-2:
    <<: *motor
    command: ["motor", "--id", "2", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/motor-2"]}

  motor-3:
    <<: *motor
    command: ["motor", "--id", "3", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/motor-3"]}

  motor-4:
    <<: *motor
    command: ["motor", "--id", "4", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/motor-4"]}

  bridge:
    <<: *node
    command: ["bridge", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/bridge"]}
    depends_on: *infrastructure

  recorder:
    <<: *node
    command: ["record", "${SCENARIO:-set-a}", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}", "--out", "/data/rig.rrd"]
    healthcheck: {<<: *health, test: ["CMD", "test", "-f", "/run/canflock/ready/recorder"]}
    depends_on:
      zenoh-router: {condition: service_healthy}

volumes:
  run: {}
