#!/usr/bin/env bash
# Create or reuse .venv at the repository root and (re)install the project into it when
# pyproject.toml changed since the last install. Sourced by scripts/demo and scripts/test.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$py" -m venv "$venv"
fi
stamp="$venv/.stringpose-installed"
want="$(sha256sum "$root/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  "$venv/bin/python" -m pip install --quiet --upgrade pip
  "$venv/bin/python" -m pip install --quiet -e "$root[dev]"
  # Optional: the coverage-guided fuzzer. Where it has no wheel and cannot build, its test is skipped.
  "$venv/bin/python" -m pip install --quiet -e "$root[dev,fuzz]" \
    || echo "scripts/venv.sh: atheris did not install; tests/property/test_fuzz_atheris.py will be skipped" >&2
  echo "$want" > "$stamp"
fi
