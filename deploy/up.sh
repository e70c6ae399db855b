#!/usr/bin/env bash
# The main job: a whole cluster on this machine — a Zenoh router, the learner, the
# overseer, the monitor and N actors — running a bounded experiment (about 3 minutes on
# 2 cores with the defaults) that ends by itself and prints a per-iteration table.
# Everything lands in runs/<run>/ (config.toml, metrics.jsonl, dataset/, checkpoints/,
# spool/, logs/<service>.log). Ctrl-C or TERM stops every process it started.
#
# This script sets up .venv if needed and hands over to `lfi up` (services/lab/launcher/up.py),
# which takes the same flags: deploy/up.sh --help lists them.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh
# highway-env renders through pygame: a "dummy" video driver gives all-zero frames.
unset SDL_VIDEODRIVER
exec .venv/bin/lfi up "$@"
