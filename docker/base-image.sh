#!/bin/sh
# Build the base image locally, for machines that reach no image registry (air-gapped labs):
# a minimal Debian bookworm made with debootstrap from the Debian mirror (the same one apt
# uses), with what the application and viewer images need (python3 + venv, libgomp1 for
# Pinocchio, CA certificates, useradd), imported with `docker import`.
#
#   docker/base-image.sh [TAG]        default TAG: hil-base:bookworm
#
# Then build with it: docker-compose build --build-arg BASE_IMAGE=hil-base:bookworm
# (docker/smoke.sh does this for you). Needs root, debootstrap and a Docker engine;
# takes about 1.5 min (debootstrap) + 0.5 min (import) here.
set -eu
TAG=${1:-hil-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
PACKAGES=python3,python3-venv,libgomp1,ca-certificates,passwd,netbase
command -v debootstrap >/dev/null || { echo "base-image.sh: debootstrap not found; apt-get install debootstrap" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "base-image.sh: debootstrap needs root" >&2; exit 2; }
ROOT=$(mktemp -d /tmp/hil-base.XXXXXX)
trap 'rm -rf "$ROOT"' EXIT
debootstrap --variant=minbase --include="$PACKAGES" bookworm "$ROOT" "$MIRROR"
chroot "$ROOT" apt-get clean
rm -rf "$ROOT"/var/lib/apt/lists/* "$ROOT"/var/cache/apt/*.bin
tar -C "$ROOT" -c . | docker import --change 'CMD ["/bin/bash"]' - "$TAG"
echo "base-image.sh: built $TAG"
