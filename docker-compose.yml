# The streaming service across containers: a zenoh router, the filter
# daemon, the paper's four receivers and a watcher, all zenoh clients of
# the router. Untested here (no Docker engine in the development
# environment); tests/compose.rs parses this file and checks every command
# against the binaries' own flags.
#
#   docker compose up --build            # then: docker compose logs -f watch
#
# Scenario: the built-in paper scenario (give `--config /etc/emloc/<file>`
# to every emloc service for another). Receivers publish in real time (1 Hz,
# 100 steps) once the daemon's subscription reaches them.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"

  filterd:
    build: .
    image: emloc:latest
    command: ["emloc-filterd", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router]
    restart: on-failure

  rx-drone1:
    image: emloc:latest
    command: ["emloc-rx", "--receiver", "drone1", "--rate", "1", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router, filterd]
    restart: on-failure

  rx-drone2:
    image: emloc:latest
    command: ["emloc-rx", "--receiver", "drone2", "--rate", "1", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router, filterd]
    restart: on-failure

  rx-drone3:
    image: emloc:latest
    command: ["emloc-rx", "--receiver", "drone3", "--rate", "1", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router, filterd]
    restart: on-failure

  rx-drone4:
    image: emloc:latest
    command: ["emloc-rx", "--receiver", "drone4", "--rate", "1", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router, filterd]
    restart: on-failure

  watch:
    image: emloc:latest
    command: ["emloc", "watch", "--scenario", "paper", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router]
    restart: on-failure
