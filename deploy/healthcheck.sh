#!/bin/sh
# t2h-healthcheck [FILE] [MAX_AGE_S]: the containers' healthcheck (installed in the image).
#
# Healthy when FILE (default $T2H_HEALTH_FILE) was rewritten in the last MAX_AGE_S seconds (default
# 3). A service rewrites it at every health tick (1 Hz) while its loop runs and its Zenoh session has
# a router; the router rewrites it every second while its Zenoh runtime answers
# (services/runtime/healthfile.py). So a fresh file proves what `t2h health <service>` proves
# without opening a Zenoh session: a few processes and no Python, about 1-2 ms of CPU instead
# of ~0.4 s.
f=${1:-${T2H_HEALTH_FILE:-}}
max=${2:-3}
[ -n "$f" ] || { echo "t2h-healthcheck: no file (T2H_HEALTH_FILE is unset)"; exit 1; }
mtime=$(stat -c %Y "$f" 2>/dev/null) || { echo "t2h-healthcheck: $f does not exist (yet)"; exit 1; }
age=$(( $(date +%s) - mtime ))
if [ "$age" -gt "$max" ]; then
    echo "t2h-healthcheck: $f is $age s old (more than $max s)"
    exit 1
fi
exec cat "$f"
