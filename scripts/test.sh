#!/usr/bin/env bash
# Set up .venv with the test extra and the simulators the tests cover, and run the test suite in two
# processes (pytest-xdist). Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh ".[test]"
bash scripts/setup-sims.sh metaworld maniskill libero
# two test processes side by side (ROBOSTEER_TEST_WORKERS=0: one, in this process); a later -n wins
exec .venv/bin/python -m pytest -n "${ROBOSTEER_TEST_WORKERS:-2}" "$@"
