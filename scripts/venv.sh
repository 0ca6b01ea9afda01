#!/usr/bin/env bash
# Create or reuse .venv at the repository root and (re)install the project into it when
# pyproject.toml changed since the last install. Sourced by scripts/demo and scripts/test.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  echo "scripts/venv.sh: creating $venv" >&2
  "$py" -m venv "$venv"
fi
stamp="$venv/.stringpose-installed"
want="$(sha256sum "$root/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log="$venv/install.log"
  echo "scripts/venv.sh: installing stringpose and its dependencies into .venv (log: $log)" >&2
  if ! { "$venv/bin/python" -m pip install --upgrade pip \
         && "$venv/bin/python" -m pip install -e "$root[dev]"; } >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "scripts/venv.sh: installing failed; the whole log is $log" >&2
    exit 1
  fi
  # Optional: the coverage-guided fuzzer. Where it has no wheel and cannot build, its test is skipped.
  "$venv/bin/python" -m pip install -e "$root[dev,fuzz]" >>"$log" 2>&1 \
    || echo "scripts/venv.sh: atheris did not install; tests/property/test_fuzz_atheris.py will be skipped" >&2
  echo "$want" > "$stamp"
fi

# Headless Chromium and its driver for the operator console's browser tests (tests/integration/
# test_console_browser.py): Debian's packages, never a browser download. Called by scripts/test. As root (CI) it
# installs them with apt-get where missing; otherwise it says what to install (the tests then skip, or fail in CI).
ensure_chromium() {
  if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
    return 0
  fi
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "scripts/venv.sh: installing chromium and chromium-driver (apt-get) for the browser tests" >&2
    local alog="$venv/apt-chromium.log"
    if ! { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
           chromium chromium-driver; } >"$alog" 2>&1; then
      tail -n 20 "$alog" >&2
      echo "scripts/venv.sh: apt-get could not install chromium (log: $alog); the browser tests will fail in CI" >&2
    fi
  else
    echo "scripts/venv.sh: no chromium/chromedriver; install them (apt-get install chromium chromium-driver)" \
         "or the console's browser tests skip (and fail in CI)" >&2
  fi
}
