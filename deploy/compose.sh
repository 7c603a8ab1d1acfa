#!/bin/sh
# deploy/compose.sh COMMAND [STACK] [ARGS...]: run T2H's compose files with whichever engine is here.
#
# Engine: Docker Compose when a Docker daemon answers (`docker info`), else podman with
# podman-compose and this folder's containers.conf (CONTAINERS_CONF; no system file is changed).
# T2H_ENGINE=docker|podman forces one. `make compose-up` / `make compose-down` call this.
#
# Commands:
#   engine              print the engine found
#   base                make sure a base image exists and print its name: $T2H_BASE_IMAGE if it is
#                       here or can be pulled, else localhost/t2h-base:bookworm, made from Debian's
#                       packages (deploy/base-image.sh) when missing
#   build               build the one image ($T2H_IMAGE, default t2h:latest) from this checkout
#   up [STACK]          build, start the stack and wait until every container is healthy
#   down [STACK]        stop it and remove its containers, networks and volumes
#   status [STACK]      each container's health (runs each healthcheck once)
#   compose STACK ARGS  the engine's compose with the stack's files and project, e.g. `compose sim logs -f`
# Stacks:
#   sim (default)       robot site + operator at one machine, simulated: compose.yaml + compose.sim.yaml,
#                       profile operator (the Quest bridge)
#   hardware            the same with DIGITs and a Panda: compose.yaml + compose.hardware.yaml, profile operator
#   robot-site          the robot site of a remote operator: compose.yaml + compose.hardware.yaml
#   sim-robot-site      the same, simulated: compose.yaml + compose.sim.yaml
#   operator-site       the operator site: compose.wan.yaml
# Environment: T2H_PROJECT (compose project name; default t2h, or t2h-operator for the operator site),
# T2H_OVERLAYS (more compose files laid over the stack's, e.g. a site's own settings),
# T2H_IMAGE, T2H_BASE_IMAGE, T2H_EXTRAS (the image's extras), BUILD_CA (a CA bundle pip trusts during
# the build: deploy/build-ca/README.md), PIP_INDEX_URL (a package index of the lab's own, for the
# build), T2H_UP_TIMEOUT_S (180), and every variable of deploy/.env.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
: "${T2H_IMAGE:=t2h:latest}"
: "${T2H_BASE_IMAGE:=docker.io/library/python:3.12-slim}"
LOCAL_BASE=localhost/t2h-base:bookworm
export T2H_IMAGE T2H_BASE_IMAGE

say() { echo "[compose] $*" >&2; }
die() { echo "deploy/compose.sh: $*" >&2; exit 1; }

find_podman_compose() {
    if command -v podman-compose >/dev/null; then command -v podman-compose
    elif [ -x "$repo/.venv/bin/podman-compose" ]; then echo "$repo/.venv/bin/podman-compose"
    else return 1; fi
}

engine() {
    case "${T2H_ENGINE:-}" in
        docker|podman) echo "$T2H_ENGINE"; return ;;
        "") ;;
        *) die "T2H_ENGINE must be docker or podman, not $T2H_ENGINE" ;;
    esac
    if command -v docker >/dev/null && docker info >/dev/null 2>&1 && docker compose version >/dev/null 2>&1; then
        echo docker
    elif command -v podman >/dev/null && find_podman_compose >/dev/null; then
        echo podman
    else
        die "no container engine: Docker with its compose plugin (and a running daemon), or podman and
podman-compose (apt-get install podman runc netavark aardvark-dns; pip install podman-compose)"
    fi
}

ENGINE=$(engine)
if [ "$ENGINE" = podman ]; then
    : "${CONTAINERS_CONF:=$here/containers.conf}"
    export CONTAINERS_CONF
    PODMAN_COMPOSE=$(find_podman_compose) || die "podman-compose is missing (pip install podman-compose)"
fi

# The containers run as uid/gid 10001 (deploy/Dockerfile); `t2h certs` makes the private files
# 0600 for the user who ran it. Each file a container mounts is given to group 10001, mode 0640:
# still the owner's, and readable in the containers, by no one else.
CONTAINER_GID=10001
share_secrets() {
    certs="$here/certs"
    [ -f "$certs/robot.password" ] || [ -f "$certs/operator.password" ] \
        || die "no $certs: make them with: t2h certs --out deploy/certs --robot-host <this host> (docs/deployment.md)"
    todo=""
    for f in "$certs"/*.password "$certs"/*-key.pem "$certs"/*-users.txt; do
        [ -f "$f" ] || continue
        case "$f" in */ca-key.pem) continue ;; esac  # the CA's key never goes into a container
        [ "$(stat -c '%g %a' "$f")" = "$CONTAINER_GID 640" ] || todo="$todo $f"
    done
    [ -n "$todo" ] || return 0
    if [ "$(id -u)" = 0 ]; then
        # shellcheck disable=SC2086
        chgrp "$CONTAINER_GID" $todo && chmod 0640 $todo
        say "secrets readable by the containers' group $CONTAINER_GID (mode 0640):$todo"
    else
        die "the containers (uid/gid $CONTAINER_GID) cannot read the secrets; once, as root:
  sudo chgrp $CONTAINER_GID$todo && sudo chmod 0640$todo"
    fi
}

image_exists() { "$ENGINE" image inspect "$1" >/dev/null 2>&1; }

base() {
    if image_exists "$T2H_BASE_IMAGE"; then echo "$T2H_BASE_IMAGE"; return; fi
    if image_exists "$LOCAL_BASE"; then echo "$LOCAL_BASE"; return; fi
    say "pulling $T2H_BASE_IMAGE"
    if "$ENGINE" pull -q "$T2H_BASE_IMAGE" >/dev/null 2>&1; then echo "$T2H_BASE_IMAGE"; return; fi
    say "no registry reachable: building $LOCAL_BASE from Debian's packages (a few minutes, once)"
    sh "$here/base-image.sh" "$ENGINE" "$LOCAL_BASE" >&2
    echo "$LOCAL_BASE"
}

build() {
    b=$(base)
    ca_dir="$here/build-ca"
    if [ -n "${BUILD_CA:-}" ]; then
        [ -r "$BUILD_CA" ] || die "BUILD_CA=$BUILD_CA is not a readable file"
        cmp -s "$BUILD_CA" "$ca_dir/host.pem" 2>/dev/null || cp "$BUILD_CA" "$ca_dir/host.pem"
    fi
    say "building $T2H_IMAGE from $b with $ENGINE"
    # shellcheck disable=SC2086
    "$ENGINE" build -f "$here/Dockerfile" -t "$T2H_IMAGE" --build-arg "BASE=$b" \
        ${T2H_EXTRAS+--build-arg "EXTRAS=$T2H_EXTRAS"} ${PIP_INDEX_URL:+--build-arg "PIP_INDEX_URL=$PIP_INDEX_URL"} \
        "$repo" >&2
    T2H_BASE_IMAGE=$b
}

# the stack's files, profiles and default project name
stack() {
    case "${1:-sim}" in
        sim) FILES="-f $here/compose.yaml -f $here/compose.sim.yaml"; PROFILES="--profile operator"; PROJECT=t2h ;;
        hardware) FILES="-f $here/compose.yaml -f $here/compose.hardware.yaml"; PROFILES="--profile operator"; PROJECT=t2h ;;
        robot-site) FILES="-f $here/compose.yaml -f $here/compose.hardware.yaml"; PROFILES=""; PROJECT=t2h ;;
        sim-robot-site) FILES="-f $here/compose.yaml -f $here/compose.sim.yaml"; PROFILES=""; PROJECT=t2h ;;
        operator-site) FILES="-f $here/compose.wan.yaml"; PROFILES=""; PROJECT=t2h-operator ;;
        *) die "unknown stack ${1} (sim, hardware, robot-site, sim-robot-site, operator-site)" ;;
    esac
    for f in ${T2H_OVERLAYS:-}; do FILES="$FILES -f $f"; done
    PROJECT=${T2H_PROJECT:-$PROJECT}
}

compose() {
    # shellcheck disable=SC2086
    if [ "$ENGINE" = docker ]; then docker compose -p "$PROJECT" $FILES $PROFILES "$@"
    else "$PODMAN_COMPOSE" -p "$PROJECT" $FILES $PROFILES "$@"; fi
}

containers() {
    "$ENGINE" ps -a --filter "label=com.docker.compose.project=$PROJECT" --format '{{.Names}}'
}

# 0 if the container is healthy (one without a healthcheck: running). Docker runs the healthchecks
# itself; podman runs them from systemd timers, so where there is no systemd (CI, a container) the
# check is run here.
healthy() {
    if [ "$ENGINE" = podman ]; then
        out=$(podman healthcheck run "$1" 2>&1) && return 0
        case "$out" in
            *"no defined healthcheck"*) [ "$(podman inspect --format '{{.State.Running}}' "$1")" = true ] ;;
            *) return 1 ;;
        esac
    else
        s=$(docker inspect --format '{{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}' "$1")
        [ "$s" = healthy ] || [ "$s" = running ]
    fi
}

wait_healthy() {
    deadline=$(( $(date +%s) + ${T2H_UP_TIMEOUT_S:-180} ))
    while :; do
        waiting=""
        for c in $(containers); do healthy "$c" || waiting="$waiting $c"; done
        [ -n "$(containers)" ] || die "project $PROJECT has no containers"
        [ -z "$waiting" ] && return 0
        [ "$(date +%s)" -lt "$deadline" ] || { say "not healthy after ${T2H_UP_TIMEOUT_S:-180} s:$waiting"; return 1; }
        sleep 2
    done
}

status() {
    for c in $(containers); do
        if healthy "$c"; then echo "healthy    $c"; else echo "unhealthy  $c"; fi
    done
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
    engine) echo "$ENGINE" ;;
    base) base ;;
    build) build ;;
    up)
        stack "${1:-sim}"
        share_secrets
        build
        t0=$(date +%s)
        compose up -d --no-build >&2
        say "waiting until every container of $PROJECT is healthy"
        wait_healthy
        say "up and healthy after $(( $(date +%s) - t0 )) s"
        status
        ;;
    down)
        stack "${1:-sim}"
        compose down -v --remove-orphans -t 10 >&2
        ;;
    status) stack "${1:-sim}"; status ;;
    compose) stack "${1:-sim}"; [ $# -gt 0 ] && shift; compose "$@" ;;
    *) sed -n '2,/^set -eu/p' "$0" | sed '$d; s/^# \{0,1\}//'; [ -z "$cmd" ] || exit 2 ;;
esac
