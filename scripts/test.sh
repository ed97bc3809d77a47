#!/usr/bin/env bash
# Set up .venv with the test extra and run the test suite. Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh ".[test]"
exec .venv/bin/python -m pytest "$@"
