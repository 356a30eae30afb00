#!/bin/bash
# The direction table of BENCHMARKS.md: `scripts/walk_directions.sh GAIT "VX,VY,WZ" NAME`
# walks GAIT at the velocity from 5 s to 15 s (lockstep, the simulator's truth)
# and prints the mean velocity in the heading frame at the walk's start
# (0-3 s) and over the scored windows (3-5 s, 5-10 s). Run from the workspace
# root after `cargo build --release -p quadd`.
set -eu
out=${OUT:-/tmp/quad-walk-directions}
mkdir -p "$out"
g=$1; v="$2"
cat > "$out/s_${g}_$3".toml <<EOT
duration = 16.5
[[at]]
t = 0.5
do = "stand"
[[at]]
t = 5.0
do = "walk"
gait = "$g"
velocity = [$v]
[[at]]
t = 8.0
do = "walk"
gait = "$g"
velocity = [$v]
[[at]]
t = 10.0
do = "walk"
gait = "$g"
velocity = [$v]
[[at]]
t = 15.0
do = "stop"
EOT
"${QUADD:-target/release/quadd}" run --config "${CFG:-config/quad_v2.toml}" --sim --lockstep --quiet --scenario "$out/s_${g}_$3".toml --summary-json "$out/s_${g}_$3".json > /dev/null 2>&1
python3 - "$out/s_${g}_$3".json "$g" "$v" <<'PY'
import json,sys,math
v=json.load(open(sys.argv[1])); segs=v['segments']
def mv(s):
    a,b=s['truth_start'],s['truth_end']; dt=s['t1']-s['t0']; yaw=a[5]
    dx,dy=b[0]-a[0],b[1]-a[1]
    return (dx*math.cos(yaw)+dy*math.sin(yaw))/dt, (-dx*math.sin(yaw)+dy*math.cos(yaw))/dt, s['yaw_change_rad']/dt
s1=[s for s in segs if abs(s['t0']-8)<1e-6][0]; s2=[s for s in segs if abs(s['t0']-10)<1e-6][0]
s0=[s for s in segs if abs(s['t0']-5)<1e-6][0]
print("%-6s %-16s  0-3s: %6.3f %6.3f %6.3f   3-5s: %6.3f %6.3f %6.3f   5-10s: %6.3f %6.3f %6.3f  %s %s"%((sys.argv[2],sys.argv[3])+mv(s0)+mv(s1)+mv(s2)+(v['final_state'],len(v['faults']))))
PY
