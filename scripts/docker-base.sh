#!/usr/bin/env bash
# Build the base image emloc-base:bookworm from Debian's own packages, for
# machines that reach a Debian mirror but no image registry (the CI and
# development machines): debootstrap a minimal bookworm (--variant=minbase)
# from the mirror apt uses here and import it as an image. Skipped when the
# image exists already, so CI pays for it once per machine (about a minute).
#
#   scripts/docker-base.sh            # then scripts/docker-host-image.sh
#
# EMLOC_DEBIAN_MIRROR overrides the mirror (default: the first URIs: of
# /etc/apt/sources.list.d/debian.sources, or the first deb line of
# /etc/apt/sources.list, or deb.debian.org). EMLOC_BASE_IMAGE overrides the
# image name. Needs root (debootstrap), debootstrap and a Docker engine
# (started by scripts/dockerd.sh if none answers).
set -euo pipefail
cd "$(dirname "$0")/.."

image="${EMLOC_BASE_IMAGE:-emloc-base:bookworm}"
scripts/dockerd.sh
if docker image inspect "$image" >/dev/null 2>&1; then
  echo "$image exists; not rebuilt (docker rmi $image to rebuild)" >&2
  exit 0
fi
command -v debootstrap >/dev/null || { echo "error: debootstrap is not installed (apt-get install debootstrap)" >&2; exit 1; }

mirror="${EMLOC_DEBIAN_MIRROR:-}"
if [ -z "$mirror" ] && [ -f /etc/apt/sources.list.d/debian.sources ]; then
  mirror=$(awk '/^URIs:/ { print $2; exit }' /etc/apt/sources.list.d/debian.sources)
fi
if [ -z "$mirror" ] && [ -f /etc/apt/sources.list ]; then
  mirror=$(awk '$1 == "deb" && $2 !~ /^\[/ { print $2; exit } $1 == "deb" { print $3; exit }' /etc/apt/sources.list)
fi
mirror="${mirror:-http://deb.debian.org/debian}"

root=$(mktemp -d "${TMPDIR:-/tmp}/emloc-base.XXXXXX")
trap 'rm -rf "$root" "$root.log"' EXIT
echo "debootstrap bookworm from $mirror into $root" >&2
debootstrap --variant=minbase bookworm "$root" "$mirror" >"$root.log" 2>&1 || {
  echo "error: debootstrap failed; the end of $root.log:" >&2
  tail -n 20 "$root.log" >&2
  exit 1
}
# what a container does not need: package caches and lists
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import -c 'CMD ["/bin/bash"]' - "$image" >/dev/null
echo "imported $image ($(docker image inspect -f '{{.Size}}' "$image") bytes)" >&2
