#!/bin/sh
# deploy/base-image.sh ENGINE [NAME]: a base image for deploy/Dockerfile made from Debian's own
# packages, for hosts that reach a Debian mirror but no container registry (CI, a lab behind a
# proxy). Debian 12 "bookworm" (minbase) with its Python 3.11 and venv module: what the Dockerfile
# asks of BASE, like the official Python slim image.
#
#   deploy/base-image.sh podman localhost/t2h-base:bookworm
#
# Needs root and debootstrap (apt-get install debootstrap); the mirror is the one apt uses on this
# host (DEBIAN_MIRROR overrides it). About 5 minutes, mostly downloading; `make compose-up` and the
# compose tests build it only when no image of that name exists.
set -eu

engine=${1:?usage: deploy/base-image.sh ENGINE [NAME]}
name=${2:-localhost/t2h-base:bookworm}
suite=bookworm

mirror_of_apt() {
    # deb822 sources (Debian 12's default), then the one-line format; the main archive, not security
    for f in /etc/apt/sources.list.d/*.sources; do
        [ -f "$f" ] || continue
        awk '/^URIs:/ {print $2}' "$f"
    done
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
        [ -f "$f" ] || continue
        awk '$1 == "deb" {for (i = 2; i <= NF; i++) if ($i ~ /^(http|https|file):/) {print $i; break}}' "$f"
    done
}

if [ -z "${DEBIAN_MIRROR:-}" ]; then
    DEBIAN_MIRROR=$(mirror_of_apt | grep -E '/debian/?$' | head -n 1 || true)
fi
DEBIAN_MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

command -v debootstrap >/dev/null || { echo "base-image.sh: debootstrap is missing (apt-get install debootstrap)" >&2; exit 1; }
[ "$(id -u)" = 0 ] || { echo "base-image.sh: debootstrap needs root" >&2; exit 1; }

root=$(mktemp -d "${TMPDIR:-/var/tmp}/t2h-base.XXXXXX")
trap 'rm -rf "$root"' EXIT INT TERM
echo "[base-image] debootstrap $suite from $DEBIAN_MIRROR (minbase + python3, python3-venv)"
debootstrap --variant=minbase --include=python3,python3-venv "$suite" "$root" "$DEBIAN_MIRROR" >"$root.log" 2>&1 \
    || { tail -n 20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"
# what a container never needs: the downloaded packages and the package lists
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/var/log/*.log
echo "[base-image] importing as $name"
tar -C "$root" -c . | "$engine" import - "$name" >/dev/null
echo "[base-image] $name: $("$engine" image inspect --format '{{.Size}}' "$name" | awk '{printf "%.0f MB", $1 / 1e6}')"
