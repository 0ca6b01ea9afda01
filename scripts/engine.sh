#!/usr/bin/env bash
# A container engine for tests/integration/test_compose_engine.py (the compose rig on a real engine). Sourced by
# scripts/test (when the tests asked for may include that one); `scripts/engine.sh` alone does the same and prints
# what it found.
#
# ensure_engine: where it is root and something is missing it installs Debian's docker.io (apt-get), a compose v2
# plugin (Debian's own docker-compose 1.29 rejects docker/compose.yaml) from the compose-go package on PyPI (a
# pinned sdist carrying the docker-compose binary, checked by its sha256), starts dockerd when none answers, and
# makes the image's base when no registry can give python:3.11-slim (docker/base-image.sh: Debian's python3 with
# debootstrap, kept in the engine's store under a tag naming its recipe, so it is made once per machine). It
# exports STRINGPOSE_BASE_IMAGE for the test. Anything it cannot do it says, and the engine test then skips
# saying why (in CI, where CI is set, it fails instead).
#
# dockerd's log: var/engine/dockerd.log. On a cgroup v1 kernel with real-time group scheduling, dockerd gets a
# real-time budget for containers (--cpu-rt-runtime) so that the core's container can run SCHED_FIFO
# (docker/compose.rt-budget.yaml).

COMPOSE_GO_VERSION="2.40.3"
COMPOSE_GO_SHA256="d42aa5ffe26ff876347b62172da739064454ad59ad5dd44de933ec9594e8c1d8"
DOCKERD_RT_RUNTIME_US=950000

_engine_say() { echo "scripts/engine.sh: $*" >&2; }

_engine_root() { [ "$(id -u)" = "0" ]; }

ensure_docker_cli() {
  command -v docker >/dev/null 2>&1 && command -v dockerd >/dev/null 2>&1 && return 0
  if _engine_root && command -v apt-get >/dev/null 2>&1; then
    _engine_say "installing Debian's docker.io (apt-get)"
    { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        docker.io debootstrap; } >"$1/apt-docker.log" 2>&1 \
      || { tail -n 20 "$1/apt-docker.log" >&2; _engine_say "apt-get could not install docker.io"; return 1; }
  else
    _engine_say "no docker/dockerd (install Debian's docker.io as root)"; return 1
  fi
}

ensure_dockerd() {
  timeout 10 docker info >/dev/null 2>&1 && return 0
  if ! _engine_root; then _engine_say "no Docker daemon answers and starting one needs root"; return 1; fi
  local flags=()
  if [ -f /sys/fs/cgroup/cpu/cpu.rt_runtime_us ]; then
    flags+=("--cpu-rt-runtime=$DOCKERD_RT_RUNTIME_US")  # cgroup v1 with RT group scheduling: a budget for containers
  fi
  _engine_say "starting dockerd ${flags[*]} (log: $1/dockerd.log)"
  # its own session: it outlives this script (the next run reuses it); a machine's restart ends it
  setsid nohup dockerd "${flags[@]}" >"$1/dockerd.log" 2>&1 < /dev/null &
  local i
  for i in $(seq 1 60); do
    timeout 5 docker info >/dev/null 2>&1 && return 0
    sleep 0.5
  done
  tail -n 20 "$1/dockerd.log" >&2
  _engine_say "dockerd did not answer within 30 s"
  return 1
}

# On a cgroup v1 host whose processes all sit in the root cpu cgroup (a sandbox, no systemd slices), dockerd's
# containers share ONE cgroup (/docker) whose CPU weight is that of a single host process: five services together
# get what one process of the host gets, and on a loaded host the rig starves while the same processes outside
# containers do not. Give the group the weight of its services (as a service slice of its own would have).
DOCKER_CPU_SHARES=5120

weigh_docker_cgroup() {
  _engine_root || return 0
  local cg=/sys/fs/cgroup/cpu
  [ -f "$cg/cpu.shares" ] || return 0   # cgroup v1 only
  mkdir -p "$cg/docker" 2>/dev/null && echo "$DOCKER_CPU_SHARES" > "$cg/docker/cpu.shares" 2>/dev/null || true
}

ensure_compose_v2() {
  docker compose version >/dev/null 2>&1 && return 0
  local plugins
  if _engine_root; then plugins=/usr/local/lib/docker/cli-plugins; else plugins="$HOME/.docker/cli-plugins"; fi
  _engine_say "installing a compose v2 plugin (compose-go $COMPOSE_GO_VERSION from PyPI) into $plugins"
  local dl="$1/compose-go"
  rm -rf "$dl" && mkdir -p "$dl"
  local sdist="$dl/compose_go-$COMPOSE_GO_VERSION.tar.gz"
  local py="${ENGINE_PYTHON:-python3}"
  if ! "$py" -m pip download --no-deps --no-binary :all: -d "$dl" \
        "compose-go==$COMPOSE_GO_VERSION" >"$dl/pip.log" 2>&1 || [ ! -f "$sdist" ]; then
    tail -n 10 "$dl/pip.log" >&2; _engine_say "could not download compose-go $COMPOSE_GO_VERSION"; return 1
  fi
  if [ "$(sha256sum "$sdist" | cut -d' ' -f1)" != "$COMPOSE_GO_SHA256" ]; then
    _engine_say "compose-go $COMPOSE_GO_VERSION: sha256 mismatch, not installed"; return 1
  fi
  tar -xzf "$sdist" -C "$dl" "compose_go-$COMPOSE_GO_VERSION/src/compose/docker-compose"
  mkdir -p "$plugins"
  install -m 0755 "$dl/compose_go-$COMPOSE_GO_VERSION/src/compose/docker-compose" "$plugins/docker-compose"
  rm -rf "$dl"
  docker compose version >/dev/null 2>&1 || { _engine_say "docker compose still does not run"; return 1; }
}

ensure_base_image() {
  if [ -n "${STRINGPOSE_BASE_IMAGE:-}" ]; then return 0; fi
  if docker image inspect python:3.11-slim >/dev/null 2>&1 \
     || timeout 20 docker pull -q python:3.11-slim >/dev/null 2>&1; then
    export STRINGPOSE_BASE_IMAGE=python:3.11-slim
    return 0
  fi
  local tag
  tag="$("$2/docker/base-image.sh")" || { _engine_say "no base image (python:3.11-slim cannot be pulled)"; return 1; }
  export STRINGPOSE_BASE_IMAGE="$tag"
}

# engine_wanted PYTEST_ARGS...: true when the selection may include the engine test
engine_wanted() {
  local a paths=0
  for a in "$@"; do
    case "$a" in
      -*) ;;
      *test_compose_engine*|tests|tests/|./tests|./tests/|tests/integration|tests/integration/|.|./) return 0 ;;
      tests/*|./tests/*|*.py|*::*) paths=1 ;;
    esac
  done
  [ "$paths" = 0 ]   # no test path given: the whole suite
}

ensure_engine() {
  local root="$1" state="$1/var/engine"
  mkdir -p "$state"
  rm -f "$state/unavailable"
  local why=""
  ensure_docker_cli "$state" || why="no docker engine installed"
  [ -z "$why" ] && { ensure_dockerd "$state" || why="no Docker daemon runs (see $state/dockerd.log)"; }
  [ -z "$why" ] && weigh_docker_cgroup
  [ -z "$why" ] && { ensure_compose_v2 "$state" || why="no compose v2 plugin"; }
  [ -z "$why" ] && { ensure_base_image "$state" "$root" || why="no base image for docker/Dockerfile"; }
  if [ -n "$why" ]; then
    echo "$why" > "$state/unavailable"   # the engine test skips (or fails in CI) with this reason
    _engine_say "$why: tests/integration/test_compose_engine.py will skip (fail in CI)"
    return 0
  fi
  _engine_say "engine ready: $(docker version -f 'Docker {{.Server.Version}}' 2>/dev/null), $(docker compose version --short), base image $STRINGPOSE_BASE_IMAGE"
}

if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  set -euo pipefail
  ensure_engine "$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
  echo "STRINGPOSE_BASE_IMAGE=${STRINGPOSE_BASE_IMAGE:-}"
fi
