#!/usr/bin/env bash
# Set up .venv with the test extra and the simulators the tests cover, and run the test suite. Arguments go to
# pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh ".[test]"
bash scripts/setup-sims.sh metaworld maniskill libero
exec .venv/bin/python -m pytest "$@"
