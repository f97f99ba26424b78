#!/usr/bin/env bash
# Build the emloc image from the binaries built on this machine, without an
# image registry: Dockerfile.host on the base image of docker-base.sh
# (built first if missing), the engine started by dockerd.sh if none
# answers. Then the compose stack runs on it:
#
#   cargo build --release --bins
#   scripts/docker-host-image.sh                       # tags emloc:host
#   EMLOC_IMAGE=emloc:host docker-compose up --no-build
#
# The binaries come from EMLOC_BIN_DIR, else from the release directory of
# cargo's target directory (`cargo metadata`, so CARGO_TARGET_DIR and
# .cargo/config are honoured). They are stripped into a build context of
# their own (the debug info of the release profile is ~90 % of their size).
# EMLOC_IMAGE names the image (default emloc:host); the image it replaces
# is removed if nothing else uses it.
set -euo pipefail
cd "$(dirname "$0")/.."

image="${EMLOC_IMAGE:-emloc:host}"
base="${EMLOC_BASE_IMAGE:-emloc-base:bookworm}"
bins=(emloc emloc-rx emloc-filterd)

bin_dir="${EMLOC_BIN_DIR:-}"
if [ -z "$bin_dir" ]; then
  target=$(cargo metadata --format-version 1 --no-deps | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
  [ -n "$target" ] || { echo "error: cargo metadata names no target directory; set EMLOC_BIN_DIR" >&2; exit 1; }
  bin_dir="$target/release"
fi
for b in "${bins[@]}"; do
  [ -x "$bin_dir/$b" ] || { echo "error: no $bin_dir/$b (cargo build --release --bins, or set EMLOC_BIN_DIR)" >&2; exit 1; }
done

scripts/docker-base.sh

ctx=$(mktemp -d "${TMPDIR:-/tmp}/emloc-image.XXXXXX")
trap 'rm -rf "$ctx"' EXIT
for b in "${bins[@]}"; do
  strip -o "$ctx/$b" "$bin_dir/$b" 2>/dev/null || cp "$bin_dir/$b" "$ctx/$b"
done
cp -r config "$ctx/config"
cp Dockerfile.host "$ctx/Dockerfile"
old=$(docker image inspect -f '{{.Id}}' "$image" 2>/dev/null || true)
# the classic builder: BuildKit needs the buildx plugin, which Debian's
# docker.io lacks
DOCKER_BUILDKIT=0 docker build --build-arg "BASE=$base" -t "$image" "$ctx" >"$ctx.log" 2>&1 || {
  echo "error: docker build failed:" >&2
  cat "$ctx.log" >&2
  rm -f "$ctx.log"
  exit 1
}
rm -f "$ctx.log"
# every binary starts in the image: its shared libraries are there
docker run --rm --network none "$image" sh -c 'for b in "$@"; do "$b" --version >/dev/null || exit 1; done' sh "${bins[@]}" \
  || { echo "error: a binary does not run in $image (ldd $bin_dir/emloc: its libraries must be in $base)" >&2; exit 1; }
new=$(docker image inspect -f '{{.Id}}' "$image")
if [ -n "$old" ] && [ "$old" != "$new" ]; then
  docker rmi "$old" >/dev/null 2>&1 || true
fi
echo "built $image from $bin_dir on $base" >&2
