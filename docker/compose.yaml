# The distributed stringpose rig: a Zenoh router, the emulated board, the core, the control plane and a viewer,
# every Zenoh participant connected through the router (multicast scouting off everywhere). Compose v2 is
# required (`docker compose`; the old Python docker-compose 1.x rejects this file).
#
#   export STRINGPOSE_API_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')
#   docker compose -f docker/compose.yaml up --build -d
#   docker compose -f docker/compose.yaml exec api stringpose home                  # the emulated homing gesture
#   docker compose -f docker/compose.yaml exec api stringpose calibrate activate paper-table2
#   docker compose -f docker/compose.yaml logs -f viewer                            # the live poses, a line a second
#   docker compose -f docker/compose.yaml down -v
#
# The router: eclipse/zenoh (zenohd) by default; where that image cannot be pulled, the same router configuration
# runs from the project's own image (`stringpose router`): add `-f docker/compose.router-stringpose.yaml` to every
# command (or export COMPOSE_FILE=docker/compose.yaml:docker/compose.router-stringpose.yaml).
# No registry at all: build the base image locally and name it, e.g.
#   export STRINGPOSE_BASE_IMAGE=$(docker/base-image.sh)      (Debian's python3 with debootstrap; needs root)
# pip's index settings are passed to the build when set in the shell (PIP_INDEX_URL, PIP_EXTRA_INDEX_URL,
# PIP_TRUSTED_HOST; PIP_CERT's CA bundle as a build secret). The core's real-time budget on cgroup v1 kernels with
# real-time group scheduling: docker/compose.rt-budget.yaml (see the core's service below).
#
# From the host: the API on http://127.0.0.1:8000 (the console at /) and the router on tcp/127.0.0.1:7447 (both
# loopback only), e.g.  .venv/bin/stringpose watch --zenoh-connect tcp/127.0.0.1:7447
# A service that exits or is killed (a crash, `kill -9` of its process) is restarted (restart: unless-stopped);
# one stopped by `docker stop` or `docker kill` stays down until `docker compose -f docker/compose.yaml up -d NAME`.
# A real board: drop the emulator service, point the core's --board-host at the board's address, set the API's
# positioner (--positioner ur|none); see README.md "Real hardware".
# tests/integration/test_compose.py checks this file and runs every service's command locally on loopback;
# tests/integration/test_compose_engine.py runs the rig on a real engine.
name: stringpose

x-stringpose: &stringpose
  image: stringpose:0.1.0   # built once, by the emulator's build section, for every service
  init: true                # PID 1 is an init (docker-init): SIGTERM reaches the process, `down` needs no SIGKILL
  restart: unless-stopped   # a Zenoh client exits when the router is not up yet; it is restarted until it is
  volumes:
    - ../config:/app/config:ro
  depends_on:
    zenoh:
      condition: service_started

services:
  zenoh:
    # the Zenoh router; pinned to the version of the eclipse-zenoh Python package in pyproject.toml
    # (the image has no shell or stringpose to probe it with: the services depending on it retry instead).
    # docker/compose.router-stringpose.yaml runs the same configuration from the project's image instead.
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      - "127.0.0.1:${STRINGPOSE_ROUTER_PORT:-7447}:7447"   # the host's port: STRINGPOSE_ROUTER_PORT (7447)
    init: true
    restart: unless-stopped

  emulator:
    <<: *stringpose
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${STRINGPOSE_BASE_IMAGE:-python:3.11-slim}
        PIP_INDEX_URL:        # no value: taken from the shell when set there, else not passed
        PIP_EXTRA_INDEX_URL:
        PIP_TRUSTED_HOST:
      secrets: [pip_cert]   # PIP_CERT's CA bundle, for the install only (not kept in the image)
    # the emulated DQLA board on UDP 1394 (reachable as emulator:1394 inside the compose network) + emulated UR3.
    # It stands in for hardware, which answers in microseconds whatever the host does: it runs at SCHED_FIFO 40
    # (below the core's 50) where the engine grants it (root with only SYS_NICE, as the core; on cgroup v1 with
    # real-time group scheduling also docker/compose.rt-budget.yaml), else at normal priority, saying so. Only its
    # board loop thread takes it (--realtime-priority, stringpose/realtime.py); its Zenoh threads stay normal.
    user: "0:0"
    cap_drop: [ALL]
    cap_add: [SYS_NICE]
    command: ["emulator", "--host", "0.0.0.0", "--port", "1394", "--rig", "rig1",
              "--zenoh-mode", "peer", "--zenoh-connect", "tcp/zenoh:7447", "--motion", "walk",
              "--realtime-priority", "40"]
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "emulator", "--board", "127.0.0.1:1394"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 20s

  core:
    <<: *stringpose
    pull_policy: never      # the image the emulator's build section makes
    # 1 kHz board reads, FK, poses on stringpose/rig1/pose; a Zenoh client of the router.
    # Real-time: the loop thread asks for SCHED_FIFO priority 50 (--realtime-priority; the config's
    # core.realtime_priority). The container runs as root with every capability dropped but SYS_NICE, which
    # grants it: the image's non-root user would need an rtprio ulimit instead, and an engine without
    # CAP_SYS_RESOURCE (a sandboxed dockerd) refuses to start any container that asks for one. On a cgroup v1
    # kernel with real-time group scheduling the container also needs a real-time budget:
    # docker/compose.rt-budget.yaml. Refused, the core says so in its log and runs at normal priority.
    command: ["core", "--rig", "rig1", "--board-host", "emulator", "--board-port", "1394",
              "--zenoh-mode", "client", "--zenoh-connect", "tcp/zenoh:7447", "--realtime-priority", "50"]
    user: "0:0"
    cap_drop: [ALL]
    cap_add: [SYS_NICE]
    depends_on:
      zenoh:
        condition: service_started
      emulator:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "core", "--rig", "rig1", "--zenoh-connect", "tcp/zenoh:7447"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 30s

  api:
    <<: *stringpose
    pull_policy: never      # the image the emulator's build section makes
    # the control plane; binds every interface inside its container, published on the host's loopback only
    command: ["api", "--host", "0.0.0.0", "--port", "8000", "--rig", "rig1",
              "--zenoh-connect", "tcp/zenoh:7447"]
    environment:
      STRINGPOSE_API_TOKEN: ${STRINGPOSE_API_TOKEN:?set STRINGPOSE_API_TOKEN to a secret before starting the rig}
    ports:
      - "127.0.0.1:${STRINGPOSE_API_PORT:-8000}:8000"      # the host's port: STRINGPOSE_API_PORT (8000)
    volumes:
      - ../config:/app/config:ro
      - calibrations:/app/var   # calibration store (var/calibrations) and API state (var/api)
    depends_on:
      zenoh:
        condition: service_started
      core:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "api", "--url", "http://127.0.0.1:8000/healthz"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 20s

  viewer:
    <<: *stringpose
    pull_policy: never      # the image the emulator's build section makes
    # the live pose stream as a line per second in `docker compose logs viewer`
    command: ["watch", "--rig", "rig1", "--zenoh-connect", "tcp/zenoh:7447", "--plain", "--wait", "60"]
    depends_on:
      zenoh:
        condition: service_started
      core:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "core", "--rig", "rig1", "--zenoh-connect", "tcp/zenoh:7447"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 20s

volumes:
  calibrations:

secrets:
  pip_cert:
    file: ${PIP_CERT:-/dev/null}   # a CA bundle for pip when the shell sets PIP_CERT (empty otherwise)
