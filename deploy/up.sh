#!/usr/bin/env bash
# The main job. Sets up .venv if needed, then runs the paper's protocol with a bounded
# default budget and prints the per-iteration table. Extra flags go to `lfi experiment`
# (see `.venv/bin/lfi experiment --help`), e.g. deploy/up.sh --policy branched --collect col
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh
unset SDL_VIDEODRIVER
run="up-$(date +%Y%m%d-%H%M%S)"
exec .venv/bin/lfi experiment --run "$run" --iterations 4 --minutes-per-iteration 2 --bc-minutes 5 --bc-steps 600 --train-steps 300 "$@"
