# The distributed stringpose rig: a Zenoh router, the emulated board, the core, the control plane and a viewer,
# every Zenoh participant connected through the router (multicast scouting off everywhere).
#   STRINGPOSE_API_TOKEN=... docker compose -f docker/compose.yaml up --build
# To use a real board, drop the emulator service and point the core's --board-host at the board's address.
name: stringpose

x-stringpose: &stringpose
  image: stringpose:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  volumes:
    - ../config:/app/config:ro
  depends_on:
    zenoh:
      condition: service_started

services:
  zenoh:
    # pinned to the version of the eclipse-zenoh Python package in pyproject.toml
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  emulator:
    <<: *stringpose
    command: ["emulator", "--host", "0.0.0.0", "--port", "1394", "--rig", "rig1",
              "--zenoh-connect", "tcp/zenoh:7447", "--motion", "walk"]
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "emulator", "--board", "127.0.0.1:1394"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  core:
    <<: *stringpose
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
      start_period: 20s

  api:
    <<: *stringpose
    command: ["api", "--host", "0.0.0.0", "--port", "8000", "--rig", "rig1",
              "--zenoh-connect", "tcp/zenoh:7447"]
    environment:
      STRINGPOSE_API_TOKEN: ${STRINGPOSE_API_TOKEN:?set STRINGPOSE_API_TOKEN to a secret before starting the rig}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - ../config:/app/config:ro
      - calibrations:/app/var
    depends_on:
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
    command: ["watch", "--rig", "rig1", "--zenoh-connect", "tcp/zenoh:7447", "--plain"]
    restart: "no"
    depends_on:
      core:
        condition: service_healthy
    healthcheck:
      disable: true

volumes:
  calibrations:
