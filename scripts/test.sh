#!/usr/bin/env bash
# The project's one test command (README.md): prepares what the tests need — the
# SocketCAN VM's kernel (crates/quad-can/vm/prepare.sh) and a venv with mjbots'
# moteus library for the end-to-end client test — runs every test of the
# workspace, and ends by naming each test that was skipped and why. Under CI
# (CI set) a skip is a failure, so CI cannot pass by testing less.
set -uo pipefail
cd "$(dirname "$0")/.."

mkdir -p target
skips="$PWD/target/test-skips.txt"
: > "$skips"
export QUAD_SKIP_LOG="$skips"

# The SocketCAN VM: a stock Debian kernel under qemu (this machine's kernel has no CAN).
if ! bash crates/quad-can/vm/prepare.sh > /dev/null; then
  echo "scripts/test.sh: could not prepare the SocketCAN VM (above); its test will say it is skipped" >&2
fi

# mjbots' moteus library drives `quadd sim serve` in an end-to-end test.
venv=${QUAD_MOTEUS_VENV:-/tmp/quad-moteus-venv}
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import moteus, mcap, websockets' 2> /dev/null; then
  python3 -m venv "$venv" && "$venv/bin/pip" install -q moteus==1.1.1 mcap==1.6.0 websockets==15.0.1 \
    || echo "scripts/test.sh: could not make the moteus venv in $venv; its test will say it is skipped" >&2
fi
if "$venv/bin/python" -c 'import moteus, mcap, websockets' 2> /dev/null; then
  export QUAD_MOTEUS_PYTHON="$venv/bin/python"
fi

cargo test --workspace --features quadd/live
status=$?
# the robot's build, without the simulator (quad-sim, rapier): what it refuses and what it keeps
cargo test -p quadd --no-default-features --test robot_build || status=1
# (leave target/debug/quadd the default build, with the simulator, as scripts expect)
cargo build -q -p quadd || status=1

if [ -s "$skips" ]; then
  echo
  echo "SKIPPED ($(wc -l < "$skips") test(s) did not run here):"
  sed 's/^/  /' "$skips"
  [ -n "${CI:-}" ] && status=1
else
  echo
  echo "no test was skipped"
fi
exit $status
