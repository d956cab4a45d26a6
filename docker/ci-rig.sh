#!/usr/bin/env bash
# The container rig end to end, as CI runs it (no Docker engine, no container registry):
#
#   1. tools: podman, mmdebstrap, runc, catatonit (apt) and podman-compose (PyPI, own venv)
#      when missing, and the project's .venv (./dev setup) for the checks;
#   2. a CONTAINERS_CONF of its own (runc runtime, default_ulimits = []);
#   3. the base image localhost/canflock-base:bookworm (mmdebstrap minbase, python3 3.11,
#      the host's extra CA certificates) unless it exists;
#   4. the node image (docker/Dockerfile with BASE = that image) through podman-compose;
#   5. the rig of docker/compose.yaml for CANFLOCK_CI_RUN_S seconds (supervisor --duration),
#      then `stop`: every container must exit 0 (none killed);
#   6. checks of the data folder: rig.rrd opens (`rerun rrd verify --check-footers false`:
#      the recorder writes no footer; and read back with canflock.recording.read: angles/theta_i and sync/E of all 4 followers), bus.log decodes,
#      every CAN node wrote its statistics;
#   7. always: `down -v` (containers and volumes of this run), phase durations.
#
#   bash docker/ci-rig.sh          (as root; measured here: 2.5 min cold, base included; 36 s warm)
#
# Settings: CANFLOCK_CI_RUN_S (15), CANFLOCK_BASE_IMAGE, CANFLOCK_IMAGE, ZENOH_PORT (default: a
# free port), CANFLOCK_DEBIAN_MIRROR, CANFLOCK_CI_KEEP=1 keeps the data folder.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=${CANFLOCK_VENV:-$ROOT/.venv}
TOOLS=${CANFLOCK_CI_TOOLS:-$ROOT/build/ci-tools}
BASE_IMAGE=${CANFLOCK_BASE_IMAGE:-localhost/canflock-base:bookworm}
IMAGE=${CANFLOCK_IMAGE:-localhost/canflock:ci}
RUN_S=${CANFLOCK_CI_RUN_S:-15}
MIRROR=${CANFLOCK_DEBIAN_MIRROR:-http://deb.debian.org/debian}
PODMAN_COMPOSE_VERSION=1.6.0
PROJECT=canflock-ci-$$
WORK=$(mktemp -d /tmp/canflock-ci.XXXXXX)
DATA=$WORK/data
PC=$TOOLS/venv/bin/podman-compose
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
# what docker/compose.yaml reads
export CANFLOCK_IMAGE=$IMAGE CANFLOCK_DATA=$DATA SUPERVISE_DURATION=$RUN_S START_TIMEOUT=120
# CI judges on data that nobody died, not on timing: on a loaded 2-core machine the 10 processes
# of the rig starve each other and heartbeats arrive seconds late (measured with two busy loops
# beside the rig: gaps up to 6.7 s, broker queueing p99 0.88 s). A node silent for the whole run
# is dead; the supervisor prints every node's longest gap (a figure, not a verdict).
export SILENT_AFTER=$RUN_S
export ZENOH_PORT=${ZENOH_PORT:-$(free_port)}
T_ALL=$EPOCHREALTIME
PHASES=()
CURRENT=start
FAILED=1

say() { printf 'ci-rig: %s\n' "$*" >&2; }
die() { say "FAILED: $*"; exit 1; }
# every podman step is bounded: SIGTERM after $1 seconds, SIGKILL 10 s later
bounded() { local s=$1; shift; timeout --kill-after=10 "$s" "$@"; }
elapsed() { awk -v a="$1" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }'; }
phase() {
    local name=$1 t0=$EPOCHREALTIME
    shift
    CURRENT=$name
    say "== $name"
    "$@"
    PHASES+=("$(printf '%-10s %7s s' "$name" "$(elapsed "$t0")")")
}
compose() { bounded "$1" "$PC" -p "$PROJECT" -f "$ROOT/docker/compose.yaml" "${@:2}"; }
containers() {
    podman ps -a --filter "label=io.podman.compose.project=$PROJECT" --format "$1"
}

cleanup() {
    local code=$?
    set +e
    if [ -x "$PC" ] && [ -n "$(containers '{{.Names}}' 2>/dev/null)" ]; then
        if [ "$FAILED" = 1 ]; then
            for c in $(containers '{{.Names}}'); do
                say "--- last lines of $c"
                podman logs --tail 15 "$c" 2>&1 | sed 's/^/    /' >&2
            done
        fi
        compose 120 down -v -t 5 >/dev/null 2>&1 || say "down failed"
    fi
    podman volume rm -f "${PROJECT}_run" >/dev/null 2>&1
    PHASES+=("$(printf '%-10s %7s s' total "$(elapsed "$T_ALL")")")
    say "phase durations:"
    printf '    %s\n' "${PHASES[@]}" >&2
    [ "$FAILED" = 1 ] && say "FAILED in phase $CURRENT (exit code $code)"
    if [ "$FAILED" = 1 ] || [ "${CANFLOCK_CI_KEEP:-0}" = 1 ]; then
        say "data and logs kept in $DATA"
    else
        rm -rf "$WORK"
    fi
    [ "$FAILED" = 1 ] && [ "$code" = 0 ] && code=1
    exit "$code"
}
trap cleanup EXIT

tools() {
    local missing=()
    command -v podman >/dev/null || missing+=(podman)
    command -v mmdebstrap >/dev/null || missing+=(mmdebstrap)
    command -v runc >/dev/null || missing+=(runc)  # crun fails on this cgroup setup
    command -v catatonit >/dev/null || missing+=(catatonit)  # compose's init: true
    [ "$(id -u)" = 0 ] || command -v newuidmap >/dev/null || missing+=(uidmap)
    if [ ${#missing[@]} -gt 0 ]; then
        [ "$(id -u)" = 0 ] || die "missing ${missing[*]}: install them (apt-get) or run as root"
        say "installing ${missing[*]}"
        bounded 300 apt-get update -qq
        DEBIAN_FRONTEND=noninteractive bounded 600 apt-get install -y -qq "${missing[@]}" >/dev/null
    fi
    if [ ! -x "$VENV/bin/python" ]; then
        CANFLOCK_VENV=$VENV ./dev setup
    fi
    if ! "$PC" version >/dev/null 2>&1; then
        say "installing podman-compose $PODMAN_COMPOSE_VERSION into $TOOLS/venv"
        python3 -m venv "$TOOLS/venv"
        bounded 300 "$TOOLS/venv/bin/pip" install -q "podman-compose==$PODMAN_COMPOSE_VERSION"
    fi
    "$VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true
}

engine() {
    # the file replaces the system one: both tables are needed
    cat >"$WORK/containers.conf" <<'EOF'
[containers]
default_ulimits = []

[engine]
runtime = "runc"
EOF
    export CONTAINERS_CONF=$WORK/containers.conf
    bounded 60 podman info --format '{{.Host.OCIRuntime.Name}} {{.Version.Version}}' >&2
}

base_image() {
    if podman image exists "$BASE_IMAGE"; then
        say "$BASE_IMAGE exists"
        return
    fi
    local hooks=(--hook-dir=/usr/share/mmdebstrap/hooks/merged-usr)
    local certs=()
    shopt -s nullglob
    certs=(/usr/local/share/ca-certificates/*.crt)
    shopt -u nullglob
    if [ ${#certs[@]} -gt 0 ]; then  # a TLS-inspecting proxy: pip in the image must trust it
        say "adding ${#certs[@]} local CA certificate(s) to the base"
        hooks+=(--customize-hook="copy-in ${certs[*]} /usr/local/share/ca-certificates/"
                --customize-hook='chroot "$1" update-ca-certificates')
    fi
    # into a file first: a failed or cut-off build must never be imported as the base
    bounded 600 mmdebstrap --variant=minbase --format=tar --quiet \
        --include=python3,python3-venv,python3-pip,ca-certificates \
        --dpkgopt='path-exclude=/usr/share/doc/*' --dpkgopt='path-exclude=/usr/share/man/*' \
        --dpkgopt='path-exclude=/usr/share/locale/*' \
        "${hooks[@]}" bookworm "$WORK/base.tar" "$MIRROR"
    bounded 300 podman import --quiet \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["/bin/bash"]' "$WORK/base.tar" "$BASE_IMAGE" >/dev/null
    rm -f "$WORK/base.tar"
    if ! bounded 60 podman run --rm "$BASE_IMAGE" python3 --version >&2; then
        podman rmi -f "$BASE_IMAGE" >/dev/null
        die "the base image $BASE_IMAGE has no working python3"
    fi
}

image() {
    CANFLOCK_BASE=$BASE_IMAGE compose 900 --podman-build-args=--network=host build zenoh-router
}

rig() {
    mkdir -p "$DATA"
    compose 180 up -d
    local sup
    sup=$(podman ps -a --filter "label=io.podman.compose.project=$PROJECT" \
        --filter label=io.podman.compose.service=supervisor --format '{{.Names}}')
    [ -n "$sup" ] || die "no supervisor container"
    say "waiting for $sup (a ${RUN_S} s run after every node is up)"
    local code
    code=$(bounded $((RUN_S + 240)) podman wait "$sup") || die "the supervisor did not end"
    say "supervisor exited with $code"
    podman logs "$sup" 2>&1 | sed 's/^/    /' >&2
    [ "$code" = 0 ] || die "supervisor exit code $code"
    local t0=$EPOCHREALTIME
    compose 120 stop >/dev/null  # SIGTERM, SIGKILL after each stop_grace_period
    say "stop took $(elapsed "$t0") s"
    local bad
    containers '{{.Names}} exit {{.ExitCode}}' | sed 's/^/    /' >&2
    bad=$(containers '{{.Names}} {{.ExitCode}}' | awk '$2 != 0 {print $1 " (" $2 ")"}')
    [ -z "$bad" ] || die "did not stop cleanly (exit code; 137 = killed): $bad"
    mkdir -p "$DATA/logs"
    for c in $(containers '{{.Names}}'); do podman logs "$c" >"$DATA/logs/$c.log" 2>&1; done
}

verify() {
    ls -l "$DATA" "$DATA/nodes" >&2
    if "$VENV/bin/rerun" rrd --help 2>/dev/null | grep -q '^ *verify'; then
        bounded 120 "$VENV/bin/rerun" rrd verify --check-footers false "$DATA/rig.rrd"  # no footer: see recording/writer.py
    else
        say "this rerun has no 'rrd verify': the Python check only"
    fi
    bounded 300 "$VENV/bin/python" - "$DATA" <<'EOF'
"""rig.rrd, bus.log and the nodes' statistics of the container run."""

import json
import math
import sys
from pathlib import Path

import can

from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.recording.read import read_rrd

data = Path(sys.argv[1])
n = 4
rec = read_rrd(data / "rig.rrd")
for i in range(1, n + 1):
    rows = rec.get(f"/angles/theta_{i}", {}).get("Scalars:scalars", [])
    assert len(rows) > 100, f"angles/theta_{i}: {len(rows)} rows"
    assert all(math.isfinite(r[0]) for r in rows), f"angles/theta_{i}: not finite"
sync = rec.get("/sync/E", {})
rows = sync.get("Scalars:scalars", [])
names = sync.get("static:SeriesLines:names", [[]])[0]
assert len(rows) > 100, f"sync/E: {len(rows)} rows"
assert all(len(r) == len(names) and all(map(math.isfinite, r)) for r in rows), "sync/E rows"
assert all(any(f"theta_{i}" in s for s in names) for i in range(1, n + 1)), names
print(f"rig.rrd: {len(rec)} entities, sync/E {len(rows)} x {len(names)}, theta_1..{n} ok")

db = codec()
frames = kinds = 0
seen: set[tuple[str, int | None]] = set()
for f in can.LogReader(data / "bus.log"):
    kind, node = ids.classify(f.arbitration_id)
    assert kind != ids.FrameKind.UNKNOWN, hex(f.arbitration_id)
    db.by_id(f.arbitration_id).decode(bytes(f.data))
    seen.add((kind.value, node))
    frames += 1
need = {("reference", None), ("nmt", None)} | {("state", i) for i in range(1, n + 1)}
assert frames > 1000 and need <= seen, (frames, sorted(seen, key=str))
print(f"bus.log: {frames} frames decoded, {len(seen)} kinds of frame")

for name in ["leader", *(f"motor-{i}" for i in range(1, n + 1))]:
    st = json.loads((data / "nodes" / f"{name}.json").read_text())
    assert st["frames"]["sent"] > 100, (name, st["frames"])
print("nodes: statistics of the leader and every motor")
EOF
}

phase tools tools
phase engine engine
phase base base_image
phase image image
phase rig rig
phase verify verify
FAILED=0
say "passed"
