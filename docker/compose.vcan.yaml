# Override of compose.yaml for a SocketCAN interface of the host (vcan0 by default, or a real
# CAN adapter): no simulated bus broker; every CAN node opens socketcan:${CAN_IF}, which host
# networking (network_mode: host) gives the containers; the supervisor logs the whole bus to
# /data/bus.log in candump format (the broker did that on the simulated bus).
#
#   sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
#   (or: sudo .venv/bin/canflock vcan up vcan0)
#   podman-compose -f docker/compose.yaml -f docker/compose.vcan.yaml up
#   CAN_IF=can0 podman-compose -f docker/compose.yaml -f docker/compose.vcan.yaml up
#
# Needs a kernel with CAN (not the CI machines': there `canflock vcan-vm` runs the SocketCAN
# path in a VM instead). `!reset` and `!override` need podman-compose >= 1.1 or docker compose
# >= 2.24.

services:
  broker: !reset null

  supervisor:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["supervise", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--log", "/data/bus.log",
              "--rig", "${RIG:-canflock}", "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}",
              "--wait-for", "bridge", "--wait-for", "recorder",
              "--duration", "${SUPERVISE_DURATION:-0}", "--start-timeout", "${START_TIMEOUT:-60}",
              "--silent-after", "${SILENT_AFTER:-5}"]

  leader:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["leader", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  motor-1:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["motor", "--id", "1", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  motor-2:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["motor", "--id", "2", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  motor-3:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["motor", "--id", "3", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  motor-4:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["motor", "--id", "4", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]

  bridge:
    depends_on: !override {zenoh-router: {condition: service_healthy}}
    command: ["bridge", "${SCENARIO:-set-a}", "--bus", "socketcan:${CAN_IF:-vcan0}",
              "--out", "/data/nodes", "--rig", "${RIG:-canflock}",
              "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-17447}"]
