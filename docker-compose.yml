# The streaming service across containers, over a mesh of two zenoh routers
# (`emloc router`, no zenoh image needed): two daemon shards, one per
# scenario (the built-in paper scenario; config/scenarios/distant.toml),
# their receivers and a watcher, all zenoh clients of one router or the
# other, so samples, estimates and health cross the routers' link.
# docs/DEPLOY.md says more; tests/compose.rs runs this very file.
#
#   docker-compose up --build -d      # or `docker compose`; then:
#   docker-compose logs -f watch
#
# Without a registry (no rust:/debian: image to pull), from the binaries
# built on the host and a base image made from Debian's packages:
#
#   cargo build --release --bins && scripts/docker-host-image.sh
#   EMLOC_IMAGE=emloc:host docker-compose up --no-build -d
#
# Host networking: every process binds the host's own addresses, as it
# would without containers, and the routers listen on 127.0.0.1 only by
# default (emloc's rule: nothing reachable from another machine unless
# asked), so nothing is exposed and no port is published. That also lets
# the test run the stack on free loopback ports. To serve receivers on
# other hosts, set EMLOC_LISTEN_HOST=0.0.0.0 (or one interface's address);
# they connect with --mode client --connect tcp/<this host>:<port>.
# Host networking needs a Linux engine (Docker Desktop: enable it in the
# settings).
#
# Settings (environment or an .env file beside this one):
#   EMLOC_IMAGE           image of every service        (emloc:latest)
#   EMLOC_LISTEN_HOST     address the routers listen on (127.0.0.1)
#   EMLOC_ROUTER_A_PORT   router A's port               (7447)
#   EMLOC_ROUTER_B_PORT   router B's port               (7446)
#   EMLOC_RATE_HZ         samples per second per drone  (1: real time)
#
# Receivers publish their scenario's steps (paper: 100, distant: 150) once
# their daemon's subscription reaches them, then exit (restart: on-failure
# does not restart them). A client that starts before its router exits
# with an error and is restarted.
services:
  router-a:
    build: .
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc", "router", "--listen", "tcp/${EMLOC_LISTEN_HOST:-127.0.0.1}:${EMLOC_ROUTER_A_PORT:-7447}", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_B_PORT:-7446}"]
    restart: on-failure

  router-b:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc", "router", "--listen", "tcp/${EMLOC_LISTEN_HOST:-127.0.0.1}:${EMLOC_ROUTER_B_PORT:-7446}", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    # not for the mesh (it forms in any order) but so that router-a's
    # build: makes the image before any service needs it
    depends_on: [router-a]
    restart: on-failure

  # shard 1: the paper scenario, a client of router A
  filterd-paper:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-filterd", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    depends_on: [router-a]
    restart: on-failure

  # shard 2: the distant scenario, a client of router B
  filterd-distant:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-filterd", "--config", "/etc/emloc/scenarios/distant.toml", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_B_PORT:-7446}"]
    depends_on: [router-b]
    restart: on-failure

  # the paper's four drones, two on each router
  rx-drone1:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--receiver", "drone1", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    depends_on: [router-a, filterd-paper]
    restart: on-failure

  rx-drone2:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--receiver", "drone2", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    depends_on: [router-a, filterd-paper]
    restart: on-failure

  rx-drone3:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--receiver", "drone3", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_B_PORT:-7446}"]
    depends_on: [router-b, filterd-paper]
    restart: on-failure

  rx-drone4:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--receiver", "drone4", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_B_PORT:-7446}"]
    depends_on: [router-b, filterd-paper]
    restart: on-failure

  # the distant scenario's three drones, on router A: their samples cross
  # the mesh to their daemon on router B
  rx-distant-a:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--config", "/etc/emloc/scenarios/distant.toml", "--receiver", "a", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    depends_on: [router-a, filterd-distant]
    restart: on-failure

  rx-distant-b:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--config", "/etc/emloc/scenarios/distant.toml", "--receiver", "b", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    depends_on: [router-a, filterd-distant]
    restart: on-failure

  rx-distant-c:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc-rx", "--config", "/etc/emloc/scenarios/distant.toml", "--receiver", "c", "--rate", "${EMLOC_RATE_HZ:-1}", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_A_PORT:-7447}"]
    depends_on: [router-a, filterd-distant]
    restart: on-failure

  # every scenario's estimates, one line each
  watch:
    image: ${EMLOC_IMAGE:-emloc:latest}
    network_mode: host
    command: ["emloc", "watch", "--mode", "client", "--connect", "tcp/127.0.0.1:${EMLOC_ROUTER_B_PORT:-7446}"]
    depends_on: [router-b]
    restart: on-failure
