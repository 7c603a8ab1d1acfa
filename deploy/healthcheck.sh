#!/bin/sh
# t2h-healthcheck [FILE] [MAX_AGE_S]: the containers' healthcheck (installed in the image).
#
# Healthy when FILE (default $T2H_HEALTH_FILE) was written in the last MAX_AGE_S seconds (default
# 3) by a process of this start of the container. A service rewrites it at every health tick
# (1 Hz) while its loop runs and its Zenoh session has a router; the router every second while its
# Zenoh runtime answers (services/runtime/healthfile.py: first line "<born> <time_s>", born = the
# start time of this PID namespace's PID 1). So a fresh file proves what `t2h health <service>`
# proves without opening a Zenoh session: one `date` and no Python, a few ms of CPU instead of
# ~0.4 s.
f=${1:-${T2H_HEALTH_FILE:-}}
max=${2:-3}
[ -n "$f" ] || { echo "t2h-healthcheck: no file (T2H_HEALTH_FILE is unset)"; exit 1; }
{ read -r born wrote && read -r record; } < "$f" 2>/dev/null \
    || { echo "t2h-healthcheck: no $f (yet)"; exit 1; }
read -r stat < /proc/1/stat
# shellcheck disable=SC2086
set -- ${stat##*") "}  # the fields after the command name: field 22 (start time) is the 20th
if [ "$born" != "${20}" ]; then
    echo "t2h-healthcheck: $f is from an earlier start of this container"
    exit 1
fi
age=$(( $(date +%s) - ${wrote%.*} ))
if [ "$age" -gt "$max" ]; then
    echo "t2h-healthcheck: $f is $age s old (more than $max s)"
    exit 1
fi
echo "$record"
