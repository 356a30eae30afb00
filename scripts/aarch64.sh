#!/usr/bin/env bash
# The robot's build: cross-compiles quadd for aarch64 (the Pi 4), reports its
# size, dynamic dependencies and start-up time, runs a short lockstep scenario
# under qemu-user and compares its summary with the x86-64 build's (same final
# state, transitions, segments and steps; the simulator's truth within 1 mm),
# and runs quad-kin's and quad-dyn's unit tests under qemu. `.ci/run` calls it.
#
#     bash scripts/aarch64.sh
#
# Uses rustup's aarch64 target where it is installed, else Debian's Rust
# (rustc-web and libstd-rust-web-dev:arm64, installed here when missing and
# root: rustup cannot fetch targets on these machines; ../shared/notes/aarch64.md).
set -euo pipefail
cd "$(dirname "$0")/.."
target=aarch64-unknown-linux-gnu

if rustup target list --installed 2> /dev/null | grep -qx "$target"; then
  cargo=(cargo)
else
  if [ ! -x /usr/bin/rustc ] || [ ! -d /usr/lib/rustlib/$target ] || ! command -v qemu-aarch64-static > /dev/null; then
    if [ "$(id -u)" != 0 ]; then
      echo "scripts/aarch64.sh: needs Debian's rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user-static (run as root to install them)" >&2
      exit 1
    fi
    dpkg --add-architecture arm64
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user-static > /dev/null
  fi
  cargo=(env RUSTC=/usr/bin/rustc /usr/bin/cargo)
fi
# (the linker is .cargo/config.toml's; -L /: the arm64 multiarch libc, see the notes)
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64-static -L /"
qemu=(qemu-aarch64-static -L /)

t0=$SECONDS
"${cargo[@]}" build --release --target $target -p quadd
echo "aarch64: release build of quadd in $((SECONDS - t0)) s"
bin=target/$target/release/quadd
echo "aarch64: $bin: $(stat -c %s $bin) bytes; needs: $(aarch64-linux-gnu-readelf -d $bin | sed -n 's/.*Shared library: \[\(.*\)\]/\1/p' | tr '\n' ' ')"
python3 - "$bin" << 'PY'
import subprocess, sys, time
ts = []
for _ in range(5):
    t = time.perf_counter()
    subprocess.run(["qemu-aarch64-static", "-L", "/", sys.argv[1], "--version"], check=True, capture_output=True)
    ts.append(time.perf_counter() - t)
print(f"aarch64: start-up under qemu-user (quadd --version): median {sorted(ts)[2] * 1000:.0f} ms of 5")
PY

# the same short scenario on both builds: stand up, trot
d=$(mktemp -d)
cat > "$d/s.toml" << 'TOML'
duration = 8.0
[[at]]
t = 0.5
do = "stand"
[[at]]
t = 5.0
do = "walk"
gait = "trot"
velocity = [0.3, 0.0, 0.0]
TOML
# (the default build: the robot's build without the simulator may have been the last one made)
cargo build -q -p quadd
target/debug/quadd run --sim --lockstep --quiet --scenario "$d/s.toml" --summary-json "$d/x86.json" > /dev/null
"${qemu[@]}" $bin run --sim --lockstep --quiet --scenario "$d/s.toml" --summary-json "$d/arm.json" > /dev/null
python3 - "$d/x86.json" "$d/arm.json" << 'PY'
import json, sys
x, a = (json.load(open(p)) for p in sys.argv[1:3])
same = lambda k: x[k] == a[k] or sys.exit(f"aarch64 and x86-64 differ in {k}: {a[k]} vs {x[k]}")
for k in ("final_state", "fell", "limits_violated", "faults"):
    same(k)
if [t["to"] for t in x["transitions"]] != [t["to"] for t in a["transitions"]]:
    sys.exit(f"transitions differ: {a['transitions']} vs {x['transitions']}")
if len(x["segments"]) != len(a["segments"]):
    sys.exit("the segments differ")
worst = 0.0
for sx, sa in zip(x["segments"], a["segments"]):
    for k in ("state_end", "steps", "touchdowns_early", "touchdowns_late"):
        if sx[k] != sa[k]:
            sys.exit(f"segment at {sx['t0']} s: {k} {sa[k]} (aarch64) vs {sx[k]} (x86-64)")
    worst = max([worst] + [abs(p - q) for p, q in zip(sx["truth_end"][:3], sa["truth_end"][:3])])
if worst > 1e-3:
    sys.exit(f"the simulator's truth differs by {worst:.3g} m (more than 1 mm)")
print(f"aarch64: the lockstep summary matches x86-64's (states, transitions, segments, steps); truth within {worst:.2g} m; bit-identical: {x == a}")
PY
rm -rf "$d"

# (unit and integration tests; the doc-tests run on x86-64, rustup's rustdoc has no aarch64 std here)
log=$(mktemp)
if ! "${cargo[@]}" test --release --target $target -p quad-kin -p quad-dyn --lib --tests > "$log" 2>&1; then
  grep -E "FAILED|panicked|^error" "$log" >&2 || tail -20 "$log" >&2
  echo "aarch64: quad-kin/quad-dyn tests fail under qemu" >&2
  exit 1
fi
echo "aarch64: quad-kin and quad-dyn tests pass under qemu-user: $(grep -c '^test result: ok' "$log") test binaries, $(grep -o '[0-9]* passed' "$log" | awk '{s += $1} END {print s}') tests"
rm -f "$log"

# The .deb for arm64 (cargo-deb, from the binary above): the binary, the configuration
# as conffiles, the units enabled but never started by the install, the udev rule
# applied by the postinst (crates/quadd/Cargo.toml [package.metadata.deb]).
if ! cargo deb --version 2> /dev/null | grep -qE '(^| )3\.8\.0( |$)'; then
  cargo install -q --locked cargo-deb --version 3.8.0
fi
rm -f target/debian/quadd_*_arm64.deb
cargo deb -q -p quadd --target $target --no-build > /dev/null
deb=$(ls target/debian/quadd_*_arm64.deb)
x=$(mktemp -d)
dpkg-deb -x "$deb" "$x/root"
dpkg-deb -e "$deb" "$x/control"
dpkg-deb -c "$deb" | awk '{print $6}' > "$x/contents"
glibc=$(aarch64-linux-gnu-objdump -T "$x/root/usr/bin/quadd" | grep -o 'GLIBC_[0-9.]*' | sed 's/GLIBC_//' | sort -uV | tail -1)
python3 - "$x" "$(dpkg-deb -f "$deb" Architecture)" "$(dpkg-deb -f "$deb" Depends)" "$glibc" << 'PY'
import os, re, sys
x, arch, depends, glibc = sys.argv[1:5]
fail = lambda m: sys.exit(f"aarch64: the .deb: {m}")
arch == "arm64" or fail(f"architecture {arch}")
m = re.search(r"libc6 \(>= ([0-9.]+)\)", depends) or fail(f"no libc6 in Depends: {depends}")
v = lambda s: tuple(int(p) for p in s.split("."))
v(m.group(1)) >= v(glibc) or fail(f"Depends says libc6 >= {m.group(1)}, the binary needs GLIBC_{glibc}")
contents = set(open(f"{x}/contents").read().split())
for f in ["./usr/bin/quadd", "./etc/quad/quad_v2.toml", "./etc/quad/quad_v2.urdf", "./etc/sudoers.d/quad", "./usr/lib/systemd/system/quadd.service", "./usr/lib/systemd/system/quadd-logger.service", "./lib/udev/rules.d/99-quad.rules"]:
    f in contents or fail(f"{f} missing")
conffiles = open(f"{x}/control/conffiles").read().split()
# (the operators' sudoers rule too: an administrator's edit of it survives an upgrade)
conffiles == ["/etc/quad/quad_v2.toml", "/etc/quad/quad_v2.urdf", "/etc/sudoers.d/quad"] or fail(f"conffiles {conffiles}")
oct(os.stat(f"{x}/root/etc/sudoers.d/quad").st_mode & 0o777) == "0o440" or fail("/etc/sudoers.d/quad must be mode 0440 (sudo ignores it otherwise)")
post = open(f"{x}/control/postinst").read()
for s in ["useradd --system", "udevadm control --reload-rules", "deb-systemd-helper enable quadd.service", "deb-systemd-helper enable quadd-logger.service"]:
    s in post or fail(f"the postinst lacks `{s}`")
# installing never starts the robot's daemon, and an upgrade never stops or restarts it:
# only removing the package stops it (SIGTERM: a standing robot sits down first)
"deb-systemd-invoke" not in post or fail("the postinst starts or restarts a unit")
prerm = open(f"{x}/control/prerm").read()
invokes = re.findall(r"deb-systemd-invoke (\w+) ([\w.-]+)", prerm)
units = sorted(u for _, u in invokes)
(units == ["quadd-logger.service", "quadd.service"] and all(a == "stop" for a, _ in invokes) and prerm.count('[ "$1" = remove ]') == len(invokes)) or fail(f"the prerm must stop both units on removal and do nothing else: {invokes}")
for script in ["preinst", "postrm"]:
    try:
        "deb-systemd-invoke" not in open(f"{x}/control/{script}").read() or fail(f"the {script} starts, stops or restarts a unit")
    except FileNotFoundError:
        pass
print(f"aarch64: the .deb checks out (arm64, libc6 >= {m.group(1)} for GLIBC_{glibc}, {len(contents)} entries, 3 conffiles, units enabled and not started, the udev rule applied)")
PY
aarch64-linux-gnu-readelf -S "$x/root/usr/bin/quadd" | grep -q '\.symtab' && { echo "aarch64: the packaged quadd is not stripped" >&2; exit 1; }
# the packaged binary runs and reads the packaged configuration and URDF
"${qemu[@]}" "$x/root/usr/bin/quadd" model fk --config "$x/root/etc/quad/quad_v2.toml" --leg 1 --q 0,0.5,1.2 --json > /dev/null
echo "aarch64: $deb: $(stat -c %s "$deb") bytes, quadd in it $(stat -c %s "$x/root/usr/bin/quadd") bytes (stripped); it runs under qemu on the packaged configuration"
rm -rf "$x"
