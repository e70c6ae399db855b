#!/usr/bin/env bash
# The main job: a whole cluster on this machine — a Zenoh router, the learner, the
# overseer, the monitor and N actors — running a bounded experiment (about 3 minutes on 2 cores with the defaults)
# that ends by itself and prints a per-iteration table. Everything lands in
# runs/<run>/ (config.json, metrics.jsonl, dataset/, checkpoints/, spool/, logs/<service>.log).
# Ctrl-C or TERM stops every process this script started.
#
#   deploy/up.sh [--actors N] [--backend highway|truck-sim] [--scenario highway|racetrack]
#                [--truck-scenario mixed|path|pedestrian|confront|cross] [--policy subgoal|branched]
#                [--collect lbb|col|demo] [--iterations N] [--minutes-per-iteration M]
#                [--bc-minutes M] [--bc-steps N] [--train-steps N] [--schedule sync|async]
#                [--delay S] [--run NAME] [--runs-dir DIR] [--port P] [--seed S]
#                [--viewer none|spawn|serve]  # the monitor always writes runs/<run>/monitor.rrd
#                [--connect tcp/HOST:7447]   # only start actors, joined to that router
set -euo pipefail
cd "$(dirname "$0")/.."

actors=2 backend=highway scenario=highway truck_scenario=mixed policy=subgoal collect=lbb iterations=4 minutes=1.5 bc_minutes=3
bc_steps=400 train_steps=250 schedule=sync delay=0.5 run="" runs_dir=runs port=7447 seed=0 connect="" viewer=none
usage() { sed -n '2,/^set -euo/{/^#/p}' "$0" | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) actors=$2; shift 2 ;;
    --backend) backend=$2; shift 2 ;;
    --scenario) scenario=$2; shift 2 ;;
    --truck-scenario) truck_scenario=$2; shift 2 ;;
    --policy) policy=$2; shift 2 ;;
    --collect) collect=$2; shift 2 ;;
    --iterations) iterations=$2; shift 2 ;;
    --minutes-per-iteration) minutes=$2; shift 2 ;;
    --bc-minutes) bc_minutes=$2; shift 2 ;;
    --bc-steps) bc_steps=$2; shift 2 ;;
    --train-steps) train_steps=$2; shift 2 ;;
    --schedule) schedule=$2; shift 2 ;;
    --delay) delay=$2; shift 2 ;;
    --run) run=$2; shift 2 ;;
    --runs-dir) runs_dir=$2; shift 2 ;;
    --port) port=$2; shift 2 ;;
    --seed) seed=$2; shift 2 ;;
    --connect) connect=$2; shift 2 ;;
    --viewer) viewer=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "up.sh: unknown flag $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$backend" in
  highway) world=$scenario profile=car vehicle=car ;;
  truck-sim) world=truck-$truck_scenario profile=truck vehicle=truck ;;
  *) echo "up.sh: --backend must be highway or truck-sim (a real truck joins with lfi actor --backend truck; see README)" >&2; exit 2 ;;
esac
[ -n "$run" ] || run="$world-$policy-$collect-$(date +%Y%m%d-%H%M%S)"

deploy/setup.sh
unset SDL_VIDEODRIVER
lfi=.venv/bin/lfi
logs="$runs_dir/$run/logs"
mkdir -p "$logs"

pids=()
cleanup() {
  trap - EXIT INT TERM
  local alive=()
  for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive+=("$pid"); done
  [ ${#alive[@]} -eq 0 ] && return
  kill -TERM "${alive[@]}" 2>/dev/null || true
  for _ in $(seq 50); do
    local left=0
    for pid in "${alive[@]}"; do kill -0 "$pid" 2>/dev/null && left=1; done
    [ $left -eq 0 ] && return
    sleep 0.1
  done
  kill -KILL "${alive[@]}" 2>/dev/null || true
}
trap cleanup EXIT
trap 'echo "up.sh: stopping everything" >&2; cleanup; exit 130' INT TERM

start() {  # start NAME CMD...: run in the background, log to runs/<run>/logs/NAME.log
  local name=$1; shift
  "$@" >"$logs/$name.log" 2>&1 &
  pids+=($!)
  echo "up.sh: $name (pid $!) -> $logs/$name.log" >&2
}

if [ -z "$connect" ]; then
  endpoint="tcp/127.0.0.1:$port"
  start router "$lfi" router --listen "$endpoint"
  .venv/bin/python - "$port" <<'PY' || { echo "up.sh: the router did not come up; see $logs/router.log" >&2; exit 1; }
import socket, sys, time
deadline = time.time() + 20
while time.time() < deadline:
    try:
        socket.create_connection(("127.0.0.1", int(sys.argv[1])), timeout=0.5).close()
        sys.exit(0)
    except OSError:
        time.sleep(0.1)
sys.exit(1)
PY
  start learner "$lfi" learner --run "$run" --connect "$endpoint" --schedule "$schedule" --policy "$policy" \
    --collect "$collect" --iterations "$iterations" --minutes-per-iteration "$minutes" --bc-minutes "$bc_minutes" \
    --bc-steps "$bc_steps" --train-steps "$train_steps" --scenario "$scenario" --backend "$backend" --seed "$seed" \
    --min-actors "$actors" --runs-dir "$runs_dir"
  learner_pid=${pids[-1]}
  start overseer "$lfi" overseer --run "$run" --connect "$endpoint" --profile "$profile" --delay "$delay" --seed "$seed"
  start monitor "$lfi" monitor --run "$run" --connect "$endpoint" --runs-dir "$runs_dir" --viewer "$viewer"
else
  endpoint=$connect
  learner_pid=""
fi

for i in $(seq 0 $((actors - 1))); do
  start "actor-$i" "$lfi" actor --run "$run" --id "$vehicle-$i" --seed $((seed + i)) --backend "$backend" \
    --scenario "$scenario" --truck-scenario "$truck_scenario" --policy "$policy" --connect "$endpoint" --runs-dir "$runs_dir"
done

if [ -n "$learner_pid" ]; then
  status=0
  wait "$learner_pid" || status=$?
  if [ $status -ne 0 ]; then
    echo "up.sh: the learner exited with $status; last lines of its log:" >&2
    tail -n 20 "$logs/learner.log" >&2
    exit $status
  fi
  sed -n '/^iter |/,$p' "$logs/learner.log"
  echo "results: $runs_dir/$run/metrics.jsonl" >&2
else
  wait
fi
