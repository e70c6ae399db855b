#!/usr/bin/env bash
# Set up the environment if needed, then run the whole test suite.
# Extra arguments go to pytest (e.g. deploy/test.sh -k backtracker). The tests run in two
# worker processes (pytest-xdist), a test file's tests on one of them: most of the suite's
# time is one process waiting on others (a router, services, simulators), so two workers
# halve its wall time on 2 cores. LFI_TEST_WORKERS=0 runs it in one process.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh
# highway-env renders through pygame: a "dummy" video driver gives all-zero frames.
unset SDL_VIDEODRIVER
.venv/bin/python -m pytest -q -n "${LFI_TEST_WORKERS:-2}" --dist loadfile "$@"
