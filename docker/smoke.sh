#!/usr/bin/env bash
# The container route on a real Docker engine, end to end (docs/containers.md):
# build the images, start the stack, check that the plant and the controller reach RUNNING
# and exchange frames, that `hil tune --show` works from the host through the published
# admin port and that the viewer serves HTTP, then tear the stack down. Prints the measured
# build and start-up times. Exit 0 = pass.
#
#   docker/smoke.sh [--local-base] [--ca FILE] [--keep]
#
#   --local-base  build the base image here with debootstrap (docker/base-image.sh, once;
#                 then reused) instead of pulling python:3.11-slim / debian:bookworm-slim:
#                 for machines that reach no image registry
#   --ca FILE     extra CA bundle for pip in the build (a TLS-intercepting proxy); default
#                 $PIP_CERT when set. Copied to docker/ca/ for the build, removed after.
#   --keep        leave the stack running (docker-compose down to stop it)
#
# Environment: HIL_COMPOSE (the compose command; default `docker compose` if that works,
# else `docker-compose`), HIL_PIP_INDEX_URL, HIL_PIP_EXTRA_INDEX_URL (passed to the build),
# HIL (the hil command on the host; default .venv/bin/hil, else hil, else the app image's
# hil on the host network), HIL_SMOKE_TIMEOUT (seconds to wait for RUNNING; default 180).
set -euo pipefail
cd "$(dirname "$0")/.."

LOCAL_BASE=0 KEEP=0 CA_FILE=${PIP_CERT:-}
while [ $# -gt 0 ]; do
    case "$1" in
        --local-base) LOCAL_BASE=1 ;;
        --ca) CA_FILE=${2:?--ca needs a FILE}; shift ;;
        --keep) KEEP=1 ;;
        -h|--help) sed -n '2,/^set -e/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "smoke: unknown argument $1 (expected --local-base, --ca FILE, --keep)" >&2; exit 2 ;;
    esac
    shift
done

say() { echo "smoke: $*" >&2; }
fail() { say "FAIL: $*"; exit 1; }

docker info >/dev/null 2>&1 || fail "no Docker engine answers (docker info); start dockerd"
if [ -n "${HIL_COMPOSE:-}" ]; then
    read -r -a COMPOSE <<<"$HIL_COMPOSE"
elif docker compose version >/dev/null 2>&1; then
    COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null; then
    COMPOSE=(docker-compose)
else
    fail "neither 'docker compose' (v2) nor 'docker-compose' (v1) is installed"
fi
say "compose: ${COMPOSE[*]} ($("${COMPOSE[@]}" version --short 2>/dev/null || echo '?'))"

for port in 50001 50002 9090 9876; do
    if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
        fail "port 127.0.0.1:$port is in use (a hil up, or a stack left running?); stop it first"
    fi
done

if [ "$LOCAL_BASE" = 1 ]; then
    export HIL_BASE_IMAGE=hil-base:bookworm HIL_VIEWER_BASE_IMAGE=hil-base:bookworm
    if ! docker image inspect "$HIL_BASE_IMAGE" >/dev/null 2>&1; then
        t=$SECONDS
        docker/base-image.sh "$HIL_BASE_IMAGE"
        say "base image $HIL_BASE_IMAGE built in $((SECONDS - t)) s"
    fi
fi

CA_COPY=docker/ca/smoke-extra-ca.crt
cleanup() {
    rm -f "$CA_COPY"
    if [ "$KEEP" = 0 ]; then
        "${COMPOSE[@]}" down --remove-orphans >/dev/null 2>&1 || true
    fi
}
trap cleanup EXIT
if [ -n "$CA_FILE" ]; then
    [ -r "$CA_FILE" ] || fail "--ca $CA_FILE: not a readable file"
    cp "$CA_FILE" "$CA_COPY"
    say "pip in the build trusts $CA_FILE too"
fi

t_build=$SECONDS
"${COMPOSE[@]}" build || fail "the build failed (behind a proxy: --ca FILE, HIL_PIP_INDEX_URL)"
build_s=$((SECONDS - t_build))
say "built in ${build_s} s"

t_up=$SECONDS
"${COMPOSE[@]}" up -d || fail "docker-compose up failed"

if [ -n "${HIL:-}" ]; then
    read -r -a HILCMD <<<"$HIL"
elif [ -x .venv/bin/hil ]; then
    HILCMD=(.venv/bin/hil)
elif command -v hil >/dev/null; then
    HILCMD=(hil)
else
    HILCMD=(docker run --rm --network host hil-workbench:app hil)
fi

logs() { "${COMPOSE[@]}" logs --no-color "$@" 2>&1; }
# the whole log first, then grep: `logs | grep -q` would end logs with SIGPIPE (pipefail)
log_has() { local text; text=$(logs "$1"); grep -q -- "$2" <<<"$text"; }
deadline=$((SECONDS + ${HIL_SMOKE_TIMEOUT:-180}))
until log_has controller "-> RUNNING"; do
    if [ $SECONDS -ge $deadline ]; then
        logs | tail -n 40 >&2
        fail "the controller did not reach RUNNING within ${HIL_SMOKE_TIMEOUT:-180} s"
    fi
    sleep 1
done
running_s=$((SECONDS - t_up))
say "controller RUNNING ${running_s} s after up"
log_has plant "controller connected" || { logs plant | tail -n 20 >&2; fail "the plant log shows no controller connection"; }

# frames flow: the controller's tick count grows between two status requests
status() { "${HILCMD[@]}" tune --show --json --admin 127.0.0.1:50002; }
ticks() { status | python3 -c 'import json, sys; print(json.load(sys.stdin)["timing"]["ticks"])'; }
a=$(ticks) || fail "hil tune --show --json from the host failed"
sleep 1
b=$(ticks) || fail "hil tune --show --json from the host failed"
[ "$b" -gt "$a" ] || fail "the controller's ticks did not advance ($a -> $b)"
show=$("${HILCMD[@]}" tune --show --admin 127.0.0.1:50002) || fail "hil tune --show from the host failed"
head -n 3 <<<"$show" >&2
say "frames exchanged: controller ticks $a -> $b between two status requests; hil tune --show works from the host"

# healthchecks: every service healthy
deadline=$((SECONDS + 90))
for svc in viewer plant controller; do
    until [ "$(docker inspect -f '{{.State.Health.Status}}' "$("${COMPOSE[@]}" ps -q "$svc")")" = healthy ]; do
        [ $SECONDS -lt $deadline ] || fail "service $svc is not healthy"
        sleep 1
    done
done
say "healthchecks: viewer, plant and controller healthy"

python3 - <<'EOF' || fail "the viewer's HTTP port 127.0.0.1:9090 does not serve"
import urllib.request
with urllib.request.urlopen("http://127.0.0.1:9090/", timeout=5) as r:
    assert r.status == 200 and r.read(1 << 16), r.status
EOF
for svc in plant controller; do
    log_has "$svc" "recording to viewer rerun+http://viewer:9876/proxy" \
        || fail "the $svc does not stream to the viewer (record.viewer in docker/session.toml)"
done
say "viewer serves http://127.0.0.1:9090/ and both programs stream to it"

# still up: nothing restarted
restarts=0
for id in $("${COMPOSE[@]}" ps -q); do
    restarts=$((restarts + $(docker inspect -f '{{.RestartCount}}' "$id")))
done
[ "$restarts" = 0 ] || say "note: $restarts container restart(s) during the test"

say "PASS: build ${build_s} s, up -> controller RUNNING ${running_s} s (${COMPOSE[*]})"
