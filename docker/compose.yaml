# The distributed stringpose rig: a Zenoh router, the emulated board, the core, the control plane and a viewer,
# every Zenoh participant connected through the router (multicast scouting off everywhere).
#
#   export STRINGPOSE_API_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')
#   docker compose -f docker/compose.yaml up --build -d
#   docker compose -f docker/compose.yaml exec api stringpose home                  # the emulated homing gesture
#   docker compose -f docker/compose.yaml exec api stringpose calibrate activate paper-table2
#   docker compose -f docker/compose.yaml logs -f viewer                            # the live poses, a line a second
#
# From the host: the API on http://127.0.0.1:8000 and the router on tcp/127.0.0.1:7447 (both loopback only), e.g.
#   .venv/bin/stringpose watch --zenoh-connect tcp/127.0.0.1:7447
# A real board: drop the emulator service, point the core's --board-host at the board's address, set the API's
# positioner (--positioner ur|none); see README.md "Real hardware".
# tests/integration/test_compose.py checks this file and runs every service's command locally on loopback.
name: stringpose

x-stringpose: &stringpose
  image: stringpose:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped   # a Zenoh client exits when the router is not up yet; it is restarted until it is
  volumes:
    - ../config:/app/config:ro
  depends_on:
    zenoh:
      condition: service_started

services:
  zenoh:
    # the Zenoh router; pinned to the version of the eclipse-zenoh Python package in pyproject.toml
    # (the image has no shell or stringpose to probe it with: the services depending on it retry instead)
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  emulator:
    <<: *stringpose
    # the emulated DQLA board on UDP 1394 (reachable as emulator:1394 inside the compose network) + emulated UR3
    command: ["emulator", "--host", "0.0.0.0", "--port", "1394", "--rig", "rig1",
              "--zenoh-mode", "peer", "--zenoh-connect", "tcp/zenoh:7447", "--motion", "walk"]
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "emulator", "--board", "127.0.0.1:1394"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  core:
    <<: *stringpose
    # 1 kHz board reads, FK, poses on stringpose/rig1/pose; a Zenoh client of the router
    command: ["core", "--rig", "rig1", "--board-host", "emulator", "--board-port", "1394",
              "--zenoh-mode", "client", "--zenoh-connect", "tcp/zenoh:7447"]
    depends_on:
      zenoh:
        condition: service_started
      emulator:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "core", "--rig", "rig1", "--zenoh-connect", "tcp/zenoh:7447"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  api:
    <<: *stringpose
    # the control plane; binds every interface inside its container, published on the host's loopback only
    command: ["api", "--host", "0.0.0.0", "--port", "8000", "--rig", "rig1",
              "--zenoh-connect", "tcp/zenoh:7447"]
    environment:
      STRINGPOSE_API_TOKEN: ${STRINGPOSE_API_TOKEN:?set STRINGPOSE_API_TOKEN to a secret before starting the rig}
    ports:
      - "127.0.0.1:8000:8000"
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
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  viewer:
    <<: *stringpose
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
      timeout: 5s
      retries: 3
      start_period: 20s

volumes:
  calibrations:
