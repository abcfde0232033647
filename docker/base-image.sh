#!/usr/bin/env bash
# The base image every qspm image starts from, built here: no registry is needed.
# A minimal Debian root file system made with debootstrap (Debian's packages are the one
# source), with Python 3.11 (the interpreter the host's wheelhouse is built for), imported
# as an image. Idempotent: an existing tag is kept (pass --rebuild to replace it).
#   docker/base-image.sh [--rebuild]        tag: qspm-base:bookworm (QSPM_BASE_IMAGE overrides)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
tag="${QSPM_BASE_IMAGE:-qspm-base:bookworm}"
suite=bookworm
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
packages=python3,python3-venv,ca-certificates,tini,iproute2,procps

if [ "${1:-}" != "--rebuild" ] && docker image inspect "$tag" >/dev/null 2>&1; then
  echo "base image $tag: present" >&2
  exit 0
fi
command -v docker >/dev/null || { echo "base-image: docker is not installed" >&2; exit 2; }
if ! command -v debootstrap >/dev/null; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "base-image: debootstrap is missing (sudo apt-get install debootstrap)" >&2
    exit 2
  fi
  echo "base-image: installing debootstrap" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
fi

work="$root/.cache/docker"
mkdir -p "$work"
rootfs="$(mktemp -d "$work/rootfs.XXXXXX")"
trap 'rm -rf "$rootfs"' EXIT
echo "base-image: debootstrap $suite (minbase + $packages) into $rootfs" >&2
debootstrap --variant=minbase --include="$packages" "$suite" "$rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 || {
  tail -20 "$work/debootstrap.log" >&2
  echo "base-image: debootstrap failed (log: $work/debootstrap.log)" >&2
  exit 1
}
# Smaller and reproducible: no package lists, caches or docs in the image.
rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb \
  "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/*
tar -C "$rootfs" --numeric-owner -c . | docker import \
  --change 'ENV LANG=C.UTF-8 PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["/bin/bash"]' - "$tag" >/dev/null
echo "base image $tag: built ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}'))" >&2
