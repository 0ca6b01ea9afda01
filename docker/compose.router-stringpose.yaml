# The compose rig's router from the project's own image, for where eclipse/zenoh cannot be pulled:
#   docker compose -f docker/compose.yaml -f docker/compose.router-stringpose.yaml up --build -d
# (every later command takes the same two -f, or export COMPOSE_FILE=docker/compose.yaml:docker/compose.router-stringpose.yaml)
# `stringpose router`: the eclipse-zenoh package's router mode (the same Zenoh version as the eclipse/zenoh image
# of docker/compose.yaml) from the same docker/zenohd.json5, listening on 7447 in the compose network.
services:
  zenoh:
    image: stringpose:0.1.0
    pull_policy: never      # the stringpose image, built by the emulator's build section
    command: ["router", "-c", "/etc/zenoh/zenohd.json5"]
    healthcheck:
      test: ["CMD", "stringpose", "healthcheck", "router", "--zenoh-connect", "tcp/127.0.0.1:7447"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 10s
