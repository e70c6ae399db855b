#!/usr/bin/env bash
# Make docs/monitor.png: a screenshot of the Rerun viewer, with the monitor's default
# layout, on the recording of a real run of the main job (deploy/up.sh: two cars on
# the racetrack, sub-goal policy, LbB; about 4 minutes on 2 cores).
#
# The viewer needs a display and Vulkan; headless, it runs under Xvfb with Mesa's
# software Vulkan (lavapipe; llvmpipe's GL lacks R32Float):
#   apt-get install xvfb xauth mesa-vulkan-drivers libvulkan1
#
#   docs/monitor_png.sh [RUN]   # default run name: docs-racetrack
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:-docs-racetrack}
rm -rf "runs/$run"
deploy/up.sh --run "$run" --scenario racetrack --actors 2 --iterations 4 --minutes-per-iteration 1 \
  --bc-minutes 3 --bc-steps 500 --train-steps 300
WGPU_BACKEND=vulkan xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/rerun "runs/$run/monitor.rrd" \
  --bind 127.0.0.1 --window-size 1600x1000 --screenshot-to docs/monitor.png
echo "wrote docs/monitor.png from runs/$run/monitor.rrd"
