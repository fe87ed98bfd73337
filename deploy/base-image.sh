#!/usr/bin/env bash
# Makes the base image locally when the engine does not have it (this machine reaches no
# container registry): a minimal Debian root file system by debootstrap, imported as an image.
# On a machine with a registry the image is pulled instead, or is already present.
#
#   deploy/base-image.sh [IMAGE]        (default: debian:bookworm-slim)
set -euo pipefail
image="${1:-${BASE_IMAGE:-debian:bookworm-slim}}"
if docker image inspect "$image" >/dev/null 2>&1; then
    echo "base image $image: present"
    exit 0
fi
if docker pull "$image" >/dev/null 2>&1; then
    echo "base image $image: pulled"
    exit 0
fi
suite="${image#*:}"
suite="${suite%-slim}"
case "$suite" in
    bookworm|trixie|bullseye) ;;
    *) echo "base-image.sh: cannot make $image here: only debian:<suite>[-slim] images can be built locally" >&2; exit 1 ;;
esac
command -v debootstrap >/dev/null || { echo "base-image.sh: debootstrap is needed (apt-get install debootstrap)" >&2; exit 1; }
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
root="$(mktemp -d)"
trap 'rm -rf "$root"' EXIT
echo "base image $image: debootstrap --variant=minbase $suite from $mirror"
debootstrap --variant=minbase "$suite" "$root" "$mirror" >/dev/null
# What a slim image leaves out: package lists, caches, documentation.
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/locale/*
tar -C "$root" -c . | docker import - "$image" >/dev/null
echo "base image $image: imported ($(docker image inspect -f '{{.Size}}' "$image") bytes)"
