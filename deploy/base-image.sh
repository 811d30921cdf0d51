#!/bin/sh
# A base image for deploy/Dockerfile built from Debian's own packages, for machines that reach a
# Debian mirror but no container registry:  sudo deploy/base-image.sh [TAG] [MIRROR]
# then build with --build-arg BASE=TAG. Needs debootstrap and podman (or buildah).
set -eu
TAG=${1:-localhost/fedgrasp-base:bookworm}
PODMAN=${PODMAN:-podman}  # e.g. "podman --root DIR --storage-driver overlay"
MIRROR=${2:-http://deb.debian.org/debian}
ROOTFS=$(mktemp -d "${TMPDIR:-/tmp}/fedgrasp-rootfs.XXXXXX")
trap 'rm -rf "$ROOTFS"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$ROOTFS" "$MIRROR"
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
tar -C "$ROOTFS" -c . | $PODMAN import --change 'CMD ["/bin/bash"]' - "$TAG"
echo "built $TAG" >&2
