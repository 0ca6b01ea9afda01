#!/usr/bin/env bash
# Manual check (not run in CI): the board vendor's own host tools see `stringpose emulator` as a real DQLA.
#
# Builds block1394eth (and its copy quad1394eth) and qladisp from jhu-cisst/mechatronics-software (Ethernet/UDP only: no
# libraw1394, no pcap; qladisp needs ncurses) in a cache directory outside the repository, then runs them
# against the emulator inside a private network namespace that holds only a loopback interface.
#
# Why a namespace: the host library's start-up (EthUdpPort::InitNodes) sends its first requests to the
# subnet broadcast address (127.255.255.255 for -pudp:127.0.0.1), then one to UDP multicast 224.0.0.100,
# and scans boards 1..15 at 127.0.0.2..16, always on port 1394. The emulator, which binds 127.0.0.1 and
# never joins a multicast group by default, sees none of the first. Inside `unshare -r -n` (unprivileged
# user + network namespace, loopback only) the emulator binds 0.0.0.0:1394, a helper joins 224.0.0.100 on lo,
# and nothing reaches a real network or collides with anyone's port 1394.
#
# Usage: scripts/vendor-tools-check.sh [MECHSW_SRC]
#   MECHSW_SRC  a mechatronics-software checkout; default: clone it into $CACHE/mechatronics-software
#   CACHE       default ${XDG_CACHE_HOME:-$HOME/.cache}/stringpose
# Needs: cmake, g++, ncurses headers, util-linux `unshare` and `script`, iproute2 `ip`, user namespaces.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CACHE="${CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/stringpose}"
SRC="${1:-${MECHSW_SRC:-$CACHE/mechatronics-software}}"
BUILD="$CACHE/mechatronics-software-build"
PY="$REPO/.venv/bin/python"

if [[ "${1:-}" == "--inside-netns" ]]; then
  # ---------------------------------------------------------------- runs inside the namespace
  BIN="$2"; LOG="$3"
  ip link set lo up
  ip link set lo multicast on
  ip route add 224.0.0.0/4 dev lo
  "$PY" -c 'import socket, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0))
s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton("224.0.0.100") + socket.inet_aton("127.0.0.1"))
time.sleep(600)' &
  JOIN=$!
  "$REPO/.venv/bin/stringpose" emulator --host 0.0.0.0 --port 1394 --no-zenoh --seed 1 --board-id 0 >"$LOG/emulator.log" 2>&1 &
  EMU=$!
  trap 'kill $EMU $JOIN 2>/dev/null || true' EXIT
  for _ in $(seq 50); do grep -q "on udp" "$LOG/emulator.log" 2>/dev/null && break; sleep 0.1; done
  fail=0
  q() { timeout 20 "$BIN/quad1394eth" -pudp:127.0.0.1 "$@" 2>"$LOG/quad.err" | tail -n 1; }
  expect() {  # name, got, expected (regex)
    if [[ "$2" =~ $3 ]]; then echo "ok    $1: $2"; else echo "FAIL  $1: got '$2', expected /$3/"; fail=1; fi
  }
  expect "quad1394eth 4 (hardware version)" "$(q 4)" '^0x44514c41$'
  expect "quad1394eth 7 (firmware version)" "$(q 7)" '^0x9$'
  expect "quad1394eth 0 (STATUS: 8 channels, board 0)" "$(q 0)" '^0x80[0-9a-f]{6}$'
  expect "quad1394eth c (ETH_STATUS: FPGA V3)" "$(q c)" '^0x4[0-9a-f]{7}$'
  q 14 801000 >/dev/null
  expect "quad1394eth 14 801000 then 15 (preload channel 1)" "$(q 15)" '^0x[0-9a-f]?[0-9a-f]801000$'
  expect "quad1394eth 1e (latch extension id)" "$(q 1e)" '^0x49445831$'
  blk=$(timeout 20 "$BIN/block1394eth" -pudp:127.0.0.1 0 60 2>/dev/null | grep -c '^0x' || true)
  expect "block1394eth 0 60 (real-time block quadlets)" "$blk" '^60$'
  TERM=xterm timeout -s INT 5 script -qfc "stty cols 200 rows 40; $BIN/qladisp -pudp:127.0.0.1 0" "$LOG/qladisp.typescript" >/dev/null 2>&1 || true
  screen=$(sed 's/\x1b\[[0-9;?]*[A-Za-z]/ /g' "$LOG/qladisp.typescript" | tr -s ' ')
  if grep -aq "Hardware = DQLA, Firmware Version = 9" <<<"$screen" && grep -aq "using Ethernet network" <<<"$screen" \
     && grep -aq "Sensor Feedback for Board 0" <<<"$screen"; then
    echo "ok    qladisp 0: found Node 0 DQLA firmware 9, Ethernet network (screen in $LOG/qladisp.typescript)"
  else
    echo "FAIL  qladisp 0: see $LOG/qladisp.typescript"; fail=1
  fi
  exit $fail
fi

# ---------------------------------------------------------------- build (outside the repository)
mkdir -p "$CACHE"
if [[ ! -f "$SRC/CMakeLists.txt" ]]; then
  echo "cloning jhu-cisst/mechatronics-software into $SRC"
  git clone --depth 1 https://github.com/jhu-cisst/mechatronics-software "$SRC"
fi
cmake -S "$SRC" -B "$BUILD" -DAmp1394_HAS_RAW1394=OFF -DAmp1394_HAS_PCAP=OFF -DCMAKE_BUILD_TYPE=Release >"$CACHE/cmake.log"
cmake --build "$BUILD" -j"$(nproc)" --target block1394eth qladisp >"$CACHE/build.log" 2>&1 \
  || { echo "build failed; see $CACHE/build.log"; exit 1; }
BIN="$BUILD/bin"
LOG="$(mktemp -d)"
echo "vendor tools built in $BIN; logs in $LOG"
exec unshare -r -n bash "$0" --inside-netns "$BIN" "$LOG"
