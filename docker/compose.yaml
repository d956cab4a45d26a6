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
  volumes:
    - run:/run/canflock
    - ${CANFLOCK_DATA:-../runs/containers}:/data

services:
  zenoh-router:
    <<: *node
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE: ${CANFLOCK_BASE:-python:3.12-slim}
    command: ["zenoh-router", "--listen", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  broker:
    <<: *node
    command: ["bus", "serve", "canflock", "--scenario", "${SCENARIO:-set-a}",
              "--log", "/data/bus.log", "--stats-out", "/data/bus.json", "--quiet"]

  supervisor:
    <<: *node
    command: ["supervise", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--rig", "${RIG:-canflock}", "--zenoh", "tcp/127.0.0.1:${ZENOH_PORT:-17447}",
              "--wait-for", "bridge", "--wait-for", "recorder",
              "--duration", "${SUPERVISE_DURATION:-0}", "--start-timeout", "${START_TIMEOUT:-60}",
              "--silent-after", "${SILENT_AFTER:-5}"]
    depends_on: [zenoh-router, broker]

  leader:
    <<: *node
    command: ["leader", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--zenoh", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    depends_on: [zenoh-router, broker]

  motor-1: &motor
    <<: *node
    command: ["motor", "--id", "1", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--zenoh", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    depends_on: [zenoh-router, broker]

  motor-2:
    <<: *motor
    command: ["motor", "--id", "2", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--zenoh", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  motor-3:
    <<: *motor
    command: ["motor", "--id", "3", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--zenoh", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  motor-4:
    <<: *motor
    command: ["motor", "--id", "4", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--zenoh", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  bridge:
    <<: *node
    command: ["bridge", "${SCENARIO:-set-a}", "--bus", "${BUS:-simbus:canflock}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
    depends_on: [zenoh-router, broker]

  recorder:
    <<: *node
    command: ["record", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}",
              "--scenario", "${SCENARIO:-set-a}", "--out", "/data/rig.rrd"]
    depends_on: [zenoh-router]

volumes:
  run: {}
