#!/usr/bin/env bash
# Builds quadd for the robot's Raspberry Pi (aarch64), copies the binary, the
# configuration, the systemd units and the udev rule to it over ssh, installs
# them and restarts the daemon (which comes back idle: nothing moves until an
# operator asks).
#
#     scripts/deploy.sh [--dry-run] [--no-build] [user@]host
#
# The cross-build uses rustup's aarch64 target when it is installed, else
# Debian's own Rust (rustc-web, libstd-rust-web-dev:arm64, gcc-aarch64-linux-gnu);
# the linker is set in .cargo/config.toml. The configuration on the robot
# (/etc/quad/quad_v2.toml) is replaced only if it does not exist yet: it holds
# that robot's calibration.
set -euo pipefail
cd "$(dirname "$0")/.."

dry=0 build=1 host=""
for a in "$@"; do
  case "$a" in
    --dry-run) dry=1 ;;
    --no-build) build=0 ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    -*) echo "deploy.sh: unknown option $a" >&2; exit 2 ;;
    *) host="$a" ;;
  esac
done
if [ -z "$host" ]; then
  echo "deploy.sh: name the robot: scripts/deploy.sh [--dry-run] [user@]host" >&2
  exit 2
fi

run() {
  echo "+ $*"
  if [ "$dry" = 0 ]; then "$@"; fi
}

target=aarch64-unknown-linux-gnu
bin=target/$target/release/quadd
if [ "$build" = 1 ]; then
  if rustup target list --installed 2> /dev/null | grep -qx "$target"; then
    run cargo build --release --target "$target" -p quadd
  else
    run env RUSTC=/usr/bin/rustc /usr/bin/cargo build --release --target "$target" -p quadd
  fi
fi
files=("$bin" config/quad_v2.toml config/quad_v2.urdf deploy/systemd/quadd.service deploy/systemd/quadd-logger.service deploy/udev/99-quad.rules deploy/sudoers/quad)
# a fresh private directory on the Pi (mktemp -d: 0700, ours), never a fixed /tmp path
# another local user could have made first and filled with a unit or rule of their own
if [ "$dry" = 0 ]; then
  stage=$(ssh "$host" 'd=$(mktemp -d /tmp/quad-deploy.XXXXXXXX) && [ "$(stat -c %u:%a "$d")" = "$(id -u):700" ] && echo "$d"')
  [ -n "$stage" ] || { echo "deploy: could not make a private staging directory on $host" >&2; exit 1; }
else
  stage=/tmp/quad-deploy.XXXXXXXX
  echo "+ ssh $host mktemp -d /tmp/quad-deploy.XXXXXXXX  (checked: ours, mode 0700)"
fi
run scp "${files[@]}" "$host:$stage/"
run ssh "$host" "set -e
  for g in spi gpio dialout quad-gamepad quad-operators; do getent group \$g > /dev/null || sudo groupadd --system \$g; done
  id quad > /dev/null 2>&1 || sudo useradd --system --home /var/lib/quad --groups spi,gpio,dialout,quad-gamepad,quad-operators quad
  sudo install -m 0755 $stage/quadd /usr/bin/quadd
  sudo install -d /etc/quad
  [ -e /etc/quad/quad_v2.toml ] || sudo install -m 0644 $stage/quad_v2.toml /etc/quad/quad_v2.toml
  sudo install -m 0644 $stage/quad_v2.urdf /etc/quad/quad_v2.urdf
  sudo install -m 0644 $stage/quadd.service $stage/quadd-logger.service /etc/systemd/system/
  sudo install -m 0644 $stage/99-quad.rules /etc/udev/rules.d/
  sudo visudo -cf $stage/quad && sudo install -m 0440 $stage/quad /etc/sudoers.d/quad
  sudo udevadm control --reload-rules && sudo udevadm trigger
  sudo systemctl daemon-reload
  sudo systemctl enable quadd.service quadd-logger.service
  sudo systemctl restart quadd.service quadd-logger.service
  rm -rf $stage
  /usr/bin/quadd doctor --config /etc/quad/quad_v2.toml || true"
