#!/usr/bin/env bash
# Make sure a Docker engine answers on this machine: if `docker info`
# fails, start Debian's dockerd (package docker.io) in the background and
# wait for its socket. Used by docker-base.sh, docker-host-image.sh and CI
# (.ci/run), on machines where nothing (systemd) starts dockerd by itself.
#
#   scripts/dockerd.sh            # no-op when an engine already answers
#
# EMLOC_DOCKERD_FLAGS adds flags to dockerd, e.g. "--iptables=false
# --bridge=none --storage-driver=vfs" where the kernel lacks iptables,
# bridges or overlayfs (the compose stack of the test uses host networking
# and needs no bridge; `docker build` of Dockerfile.host runs one RUN step
# that needs no network). The engine's log: ${TMPDIR:-/tmp}/emloc-dockerd.log.
set -euo pipefail

if docker info >/dev/null 2>&1; then
  exit 0
fi
if ! command -v dockerd >/dev/null 2>&1; then
  echo "error: no Docker engine answers and dockerd is not installed (apt-get install docker.io)" >&2
  exit 1
fi
log="${TMPDIR:-/tmp}/emloc-dockerd.log"
# shellcheck disable=SC2086 # the flags are words
nohup dockerd ${EMLOC_DOCKERD_FLAGS:-} >"$log" 2>&1 &
pid=$!
for _ in $(seq 1 120); do
  if docker info >/dev/null 2>&1; then
    echo "started dockerd (pid $pid, log $log)" >&2
    exit 0
  fi
  if ! kill -0 "$pid" 2>/dev/null; then
    echo "error: dockerd exited at start; the end of $log:" >&2
    tail -n 20 "$log" >&2
    exit 1
  fi
  sleep 0.5
done
echo "error: dockerd (pid $pid) did not answer within 60 s; the end of $log:" >&2
tail -n 20 "$log" >&2
exit 1
