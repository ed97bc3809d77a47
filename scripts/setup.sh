#!/usr/bin/env bash
# Create .venv (if missing) and install robosteer into it. Extra pip arguments are passed through,
# e.g. `bash scripts/setup.sh ".[test]"`. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c 'import sys; assert sys.version_info >= (3, 10), "robosteer needs Python >= 3.10"' || {
  echo "error: robosteer needs Python >= 3.10 (set PYTHON=/path/to/python3.x)" >&2; exit 2; }
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
target=${1:-.}
stamp=".venv/.installed-$(echo "$target" | tr -c 'a-zA-Z0-9' '_')"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  # torch first, pinned to the CPU build (ROBOSTEER_TORCH to change): letting pip choose pulls a CUDA build
  if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/python -m pip install --quiet --disable-pip-version-check "torch==${ROBOSTEER_TORCH:-2.13.0}"
  fi
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -e "$target"
  case "$target" in
    *test*)  # the real openpi client, for the protocol tests; --no-deps sidesteps its numpy<2 pin
      .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-deps "openpi-client==0.1.2" ;;
  esac
  touch "$stamp"
fi
