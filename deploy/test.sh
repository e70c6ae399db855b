#!/usr/bin/env bash
# Set up the environment if needed, then run the whole test suite.
# Extra arguments go to pytest (e.g. deploy/test.sh -k backtracker).
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh
# highway-env renders through pygame: a "dummy" video driver gives all-zero frames.
unset SDL_VIDEODRIVER
.venv/bin/python -m pytest -q "$@"
