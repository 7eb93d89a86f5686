#!/usr/bin/env bash
# Build a Debian bookworm base image with Python 3.11 from Debian's own packages, for machines that
# cannot pull images from a registry (air-gapped sites, CI here). Only apt's Debian mirror is used.
#
#   docker/build-debian-base.sh [IMAGE]        # default IMAGE: agentvln-base:bookworm
#   docker build --network host --build-arg BASE_IMAGE=agentvln-base:bookworm -t agentvln:latest .
#
# The image is what the official python:3.11-slim gives the Dockerfile: python3, pip, CA
# certificates, and pip allowed to install into the system Python (Debian marks it "externally
# managed"; the official image has no such marker). Needs root (debootstrap), docker and debootstrap.
set -euo pipefail

image="${1:-agentvln-base:bookworm}"
suite="${DEBIAN_SUITE:-bookworm}"
# the mirror apt already uses on this host (its deb822 URIs: line), else Debian's default
mirror="${DEBIAN_MIRROR:-$(sed -n 's/^URIs: *//p' /etc/apt/sources.list.d/debian.sources 2>/dev/null | head -n1)}"
mirror="${mirror:-http://deb.debian.org/debian}"

if docker image inspect "$image" >/dev/null 2>&1 && [ -z "${REBUILD:-}" ]; then
    echo "$image exists (REBUILD=1 to build it again)"
    exit 0
fi

rootfs="$(mktemp -d)"
trap 'rm -rf "$rootfs"' EXIT
debootstrap --variant=minbase --include=python3,python3-pip,ca-certificates \
    "$suite" "$rootfs" "$mirror" >/dev/null
# pip inside builds trusts what pip on this host trusts (a site's own CA, if it has one)
if [ -f /etc/ssl/certs/ca-certificates.crt ]; then
    cp /etc/ssl/certs/ca-certificates.crt "$rootfs/etc/ssl/certs/ca-certificates.crt"
fi
# apt inside builds uses the same mirror and settings as this host
if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    rm -f "$rootfs/etc/apt/sources.list"
    cp /etc/apt/sources.list.d/debian.sources "$rootfs/etc/apt/sources.list.d/debian.sources"
fi
for conf in /etc/apt/apt.conf.d/*; do
    case "$(basename "$conf")" in *proxy*|*Proxy*|99artifact-registry) cp "$conf" "$rootfs/etc/apt/apt.conf.d/";; esac
done
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
tar -C "$rootfs" -c . | docker import \
    --change 'ENV PIP_BREAK_SYSTEM_PACKAGES=1' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' \
    - "$image" >/dev/null
echo "built $image ($(docker image inspect -f '{{.Size}}' "$image" | awk '{printf "%.0f MB", $1/1e6}'))"
