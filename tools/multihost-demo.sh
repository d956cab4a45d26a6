#!/usr/bin/env bash
# The multi-host rig on one machine (issue 8): a router namespace R and hosts A, B, C joined by
# veth pairs (python -m canflock.host.netns), each host on its own simulated CAN segment,
# the segments joined over zenoh by `canflock gateway`.
#
#   R  zenoh router on 10.77.1.1, 10.77.2.1, 10.77.3.1 port 7447 (no multicast scouting)
#   A  10.77.1.2  bus a, leader, gateway, supervise
#   B  10.77.2.2  bus b, motor 1 and motor 2, gateway
#   C  10.77.3.2  bus c, gateway, bridge, record -> OUT/rig.rrd
#
# Usage (root, iproute2):  tools/multihost-demo.sh [OUT] [SECONDS]
#   default OUT runs/multihost-<timestamp>, SECONDS 20. While it runs, cut host B off with
#     .venv/bin/python -m canflock.host.netns link b-<suffix> to-r down   (and ... up)
#   (the suffix is printed at the start). Everything is removed at exit, Ctrl-C included.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=${1:-runs/multihost-$(date +%Y%m%d-%H%M%S)}
SECONDS_RUN=${2:-20}
SFX=mh$$
RIG=multihost$$
PORT=7447
mkdir -p "$OUT/logs"
OUT=$(cd "$OUT" && pwd)
NETNS=("$PY" -m canflock.host.netns)
PIDS=()

cleanup() {
    for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true  # the record node finishes its .rrd on SIGTERM
    "${NETNS[@]}" down "$SFX" || true
}
trap cleanup EXIT INT TERM

"${NETNS[@]}" up "$SFX" r a b c >"$OUT/netns.json"
echo "namespaces r-$SFX a-$SFX b-$SFX c-$SFX (layout in $OUT/netns.json)"

# a 2-follower set-a (like `canflock demo --followers 2`), long enough for SECONDS_RUN
"$PY" - "$OUT/scenario.toml" <<'EOF'
import sys, tomli_w
from canflock.rig import scenario_file
_, data = scenario_file.load_raw("set-a")
data = scenario_file.scale_followers(data, 2)
data.setdefault("scenario", {})["duration_s"] = 3600.0
open(sys.argv[1], "wb").write(tomli_w.dumps(data).encode())
EOF
cat >"$OUT/router.json5" <<EOF
{ mode: "router",
  listen: { endpoints: ["tcp/10.77.1.1:$PORT", "tcp/10.77.2.1:$PORT", "tcp/10.77.3.1:$PORT"] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }
EOF
SCEN=$OUT/scenario.toml

# start NAME HOST ARGS...: a canflock command inside namespace HOST-SFX, its own run dir
start() {
    local name=$1 host=$2
    shift 2
    mkdir -p "$OUT/run-$host"
    CANFLOCK_RUN_DIR=$OUT/run-$host "${NETNS[@]}" exec "$host-$SFX" -- \
        "$PY" -m canflock.cli "$@" >"$OUT/logs/$name.log" 2>&1 &
    PIDS+=($!)
}
declare -A ROUTER=([a]=10.77.1.1 [b]=10.77.2.1 [c]=10.77.3.1)

start router r zenoh-router --zenoh-config "$OUT/router.json5"
for h in a b c; do start "bus-$h" "$h" bus serve "$h" "$SCEN" --quiet; done
for h in a b c; do
    until [ -S "$OUT/run-$h/$h.sock" ]; do sleep 0.1; done
done
for h in a b c; do
    start "gateway-$h" "$h" gateway "$SCEN" --bus "simbus:$h" --segment "$h" \
        --rig "$RIG" --connect "tcp/${ROUTER[$h]}:$PORT"
done
ZC=(--rig "$RIG" --connect "tcp/${ROUTER[c]}:$PORT")
start bridge c bridge "$SCEN" --bus simbus:c "${ZC[@]}"
start record c record "$SCEN" "${ZC[@]}" --out "$OUT/rig.rrd"
for n in 1 2; do start "motor-$n" b motor "$SCEN" --id "$n" --bus simbus:b --out "$OUT/b"; done
start leader a leader "$SCEN" --bus simbus:a --out "$OUT/a"
echo "supervise on A for $SECONDS_RUN s (cut B: ${NETNS[*]} link b-$SFX to-r down)"
CANFLOCK_RUN_DIR=$OUT/run-a "${NETNS[@]}" exec "a-$SFX" -- "$PY" -m canflock.cli \
    supervise "$SCEN" --bus simbus:a --rig "$RIG" --connect "tcp/${ROUTER[a]}:$PORT" \
    --wait-for bridge --wait-for recorder --duration "$SECONDS_RUN" || true
sleep 2  # the nodes end on STOP and write their outputs; then cleanup stops the services
echo "recording $OUT/rig.rrd, follower samples $OUT/b/motor-{1,2}.{json,npz}, logs $OUT/logs"
