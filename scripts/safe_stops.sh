#!/usr/bin/env bash
# Measures the daemon's safe stops in real-time simulation (release build):
#   1. SIGTERM while trotting at 0.3 m/s: seconds from the signal to idle (sat, servos stopped);
#   2. a second SIGTERM: milliseconds from it to the process's end;
#   3. a `quadd ctl walk` client killed while walking: seconds until the robot stands;
#   4. the in-daemon logger's fdatasyncs over the run, and the slowest.
# Usage: scripts/safe_stops.sh [RUNS]   (prints one line per run, then medians)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-3}
q=target/release/quadd
[ -x "$q" ] || cargo build --release -p quadd
d=$(mktemp -d /tmp/quad-safe-stops.XXXXXX)
trap 'rm -rf "$d"' EXIT
cat > "$d/walk.toml" <<'EOF'
duration = 60.0
[[at]]
t = 0.3
do = "stand"
[[at]]
t = 4.5
do = "walk"
gait = "trot"
velocity = [0.3, 0.0, 0.0]
EOF
cat > "$d/idle.toml" <<'EOF'
duration = 60.0
[[at]]
t = 0.3
do = "stand"
EOF
now() { date +%s.%N; }
# the line the daemon prints for a transition, waited for in its output
wait_for() { # file pattern seconds
  local end=$(($(date +%s) + $3))
  until grep -q "$2" "$1"; do
    [ "$(date +%s)" -lt "$end" ] || { echo "no '$2' in $1" >&2; return 1; }
    sleep 0.02
  done
}
sit=() esc=() exp=()
for k in $(seq "$runs"); do
  # 1 and 4: SIGTERM at 3 s of the trot, the run logged
  export QUAD_INSTANCE="stops$$x$k"
  $q run --sim --scenario "$d/walk.toml" --log "$d/walk$k.mcap" --summary-json "$d/walk$k.json" > "$d/walk$k.out" 2>&1 &
  pid=$!
  wait_for "$d/walk$k.out" "standing → walking" 20
  sleep 3
  t0=$(now); kill -TERM $pid
  wait_for "$d/walk$k.out" "sitting_down → idle" 20
  t1=$(now); wait $pid || true
  s=$(echo "$t1 - $t0" | bc -l); sit+=("$s")
  syncs=$(python3 -c "import json;l=json.load(open('$d/walk$k.json'))['log'];print(l['fdatasyncs'], round(1e3*l['slowest_fdatasync_s'],2))")
  # 2: a second SIGTERM 0.3 s after the first, standing
  $q run --sim --scenario "$d/idle.toml" > "$d/esc$k.out" 2>&1 &
  pid=$!
  wait_for "$d/esc$k.out" "standing_up → standing" 20
  kill -TERM $pid; sleep 0.3
  t0=$(now); kill -TERM $pid; wait $pid || true; t1=$(now)
  e=$(echo "($t1 - $t0) * 1000" | bc -l); esc+=("$e")
  # 3: a ctl walk client killed while walking
  $q run --sim --scenario "$d/idle.toml" > "$d/exp$k.out" 2>&1 &
  pid=$!
  wait_for "$d/exp$k.out" "standing_up → standing" 20
  $q ctl walk trot 0.3 0 0 > /dev/null 2>&1 &
  cpid=$!
  wait_for "$d/exp$k.out" "standing → walking" 5
  sleep 2
  t0=$(now); kill -KILL $cpid
  wait_for "$d/exp$k.out" "walking → standing" 10
  t1=$(now)
  x=$(echo "$t1 - $t0" | bc -l); exp+=("$x")
  kill -TERM $pid; wait $pid || true
  printf 'run %d: SIGTERM while trotting → idle %.2f s; second SIGTERM → exit %.0f ms; client killed → standing %.2f s; log fdatasyncs, slowest ms: %s\n' "$k" "$s" "$e" "$x" "$syncs"
done
median() { printf '%s\n' "$@" | sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }
printf 'medians over %d runs: SIGTERM while trotting → idle %.2f s; second SIGTERM → exit %.0f ms; client killed → standing %.2f s\n' "$runs" "$(median "${sit[@]}")" "$(median "${esc[@]}")" "$(median "${exp[@]}")"
