#!/usr/bin/env bash
# Set up .venv and run the main job on the embedded default. Arguments go to `robosteer demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh ".[vla]"  # the vla extra: `--study prompt` runs the frozen-VLA study
exec .venv/bin/robosteer demo "$@"
