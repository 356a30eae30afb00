#!/usr/bin/env bash
# run-in-vm.sh BINARY [ARGS...]
#
# Runs BINARY with ARGS inside a throw-away qemu VM that boots a stock Debian
# kernel with SocketCAN, with vcan0..vcan3 up at MTU 72 (CAN FD). Prints the
# binary's stdout+stderr on stdout and exits with the binary's exit code, so it
# works as a cargo runner:
#
#   CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER=crates/quad-can/vm/run-in-vm.sh \
#     cargo test -p quad-can
#
# Inside the VM: cwd is /, stdin is /dev/null, QUAD_VCAN=vcan0,vcan1,vcan2,vcan3,
# the binary sits at its host path, busybox provides sh & co.
# Exit codes of its own: 124 when the VM timed out, 125 when it never ran the
# binary to the end (kernel panic, qemu error, setup failure); 130/143 when
# interrupted (INT/TERM: qemu is stopped, the temp dir removed).
#
# Settings (environment):
#   QUAD_VM_CACHE        kernel/module cache (default ~/.cache/quad-vm; made by prepare.sh,
#                        which is run automatically when something is missing)
#   QUAD_VM_TIMEOUT      seconds before the VM is killed (default 120)
#   QUAD_VM_MEM          guest memory in MiB (default 512; raised for big binaries)
#   QUAD_VM_SMP          guest CPUs (default 1)
#   QUAD_VM_VCAN_COUNT   number of vcan interfaces (default 4)
#   QUAD_VM_MODULES      modules to insmod, in order (default "can can-dev can-raw vcan";
#                        prepare.sh also caches can-bcm can-gw vxcan)
#   QUAD_VM_ENV          extra variable names to pass into the VM (space separated)
#   QUAD_VM_INCLUDE      extra host files/dirs to copy in at the same paths (space separated)
#   QUAD_VM_APPEND       extra kernel command line
#   QUAD_VM_ACCEL        qemu accelerator (default tcg; kvm where it exists)
#   QUAD_VM_VERBOSE=1    timings and sizes on stderr
#   QUAD_VM_KEEP=1       keep the temp dir (initramfs root, console.log) for debugging
# Passed into the VM: RUST_*, NO_COLOR, CARGO_MANIFEST_DIR, CARGO_PKG_*,
# CARGO_CRATE_NAME, QUAD_* (but not QUAD_VM_*), and the names in QUAD_VM_ENV.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PROG="quad-vm"
die() { echo "$PROG: error: $*" >&2; exit 125; }
verbose() { if [ "${QUAD_VM_VERBOSE:-0}" = 1 ]; then echo "[$PROG] $*" >&2; fi; }
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.2f", b - a }'; }

if [ $# -lt 1 ] || [ "$1" = -h ] || [ "$1" = --help ]; then
  sed -n '2,34p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
T0="$(now)"

BIN="$1"; shift
case "$BIN" in
  */*) ;;
  *) BIN="$(command -v -- "$BIN")" || die "binary not found: $1" ;;
esac
[ -f "$BIN" ] || die "binary not found: $BIN"
BIN_ABS="$(realpath -- "$BIN")"
[ "$(head -c4 -- "$BIN_ABS" | od -An -tx1 | tr -d ' \n')" = 7f454c46 ] \
  || die "$BIN is not an ELF executable"

# shellcheck disable=SC2116  # `echo ~` works even when HOME is unset
CACHE="${QUAD_VM_CACHE:-$(echo ~)/.cache/quad-vm}"
TIMEOUT="${QUAD_VM_TIMEOUT:-120}"
MEM="${QUAD_VM_MEM:-512}"
SMP="${QUAD_VM_SMP:-1}"
NVCAN="${QUAD_VM_VCAN_COUNT:-4}"
MODULES="${QUAD_VM_MODULES:-can can-dev can-raw vcan}"
ACCEL="${QUAD_VM_ACCEL:-tcg}"
for n in TIMEOUT MEM SMP NVCAN; do
  case "${!n}" in ''|*[!0-9]*) die "QUAD_VM_${n/NVCAN/VCAN_COUNT} must be a number" ;; esac
done

# --------------------------------------------------------- kernel and tools
KERNEL="${QUAD_VM_KERNEL:-$CACHE/current/vmlinux}"
MODDIR="${QUAD_VM_MODULES_DIR:-$CACHE/current/modules}"
ready() {
  [ -s "$KERNEL" ] && [ -x /bin/busybox ] && command -v qemu-system-x86_64 >/dev/null 2>&1 \
    && command -v cpio >/dev/null 2>&1 || return 1
  local m
  for m in $MODULES; do [ -s "$MODDIR/$m.ko" ] || return 1; done
}
if ! ready; then
  echo "$PROG: kernel, modules or host tools missing: running prepare.sh" >&2
  "$HERE/prepare.sh" >&2 || die "prepare.sh failed"
  ready || die "still missing after prepare.sh: kernel $KERNEL, modules ($MODULES) in $MODDIR, busybox, qemu or cpio"
fi

# ------------------------------------------------------------ the initramfs
TMP="$(mktemp -d "${TMPDIR:-/tmp}/quad-vm.XXXXXX")"
cleanup() {
  if [ "${QUAD_VM_KEEP:-0}" = 1 ]; then echo "[$PROG] kept $TMP" >&2; else rm -rf "$TMP"; fi
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
R="$TMP/root"
mkdir -p "$R"/{bin,sbin,usr/bin,usr/sbin,dev,proc,sys,run,root,etc,tmp,lib/modules}
chmod 1777 "$R/tmp"
cp /bin/busybox "$R/bin/busybox"

# Copy a host file to the same path inside the VM (following symlinks).
put() {
  local src="$1" dst="$R$1"
  [ -e "$dst" ] && return 0
  mkdir -p "$(dirname "$dst")"
  cp -L -- "$src" "$dst"
}
# An ELF executable and the shared libraries (and loader) ldd lists for it.
put_with_libs() {
  local exe="$1" out lib
  put "$exe"
  out="$(LC_ALL=C ldd -- "$exe" 2>&1)" || true   # exits 1 for static binaries
  while IFS= read -r lib; do
    case "$lib" in
      NOTFOUND:*) die "$exe needs ${lib#NOTFOUND:}, which ldd cannot find" ;;
      /*) put "$lib" ;;
    esac
  done < <(printf '%s\n' "$out" | awk '
    $2 == "=>" && $3 == "not" { print "NOTFOUND:" $1; next }
    $2 == "=>" && $3 ~ /^\// { print $3; next }
    $1 ~ /^\// { print $1 }')
}
put_with_libs "$BIN_ABS"
# can-utils, when installed on the host, are handy inside the VM.
for t in cansend candump cangen canplayer cansniffer; do
  p="$(command -v "$t" 2>/dev/null)" && [ -x "$p" ] && put_with_libs "$(realpath "$p")"
done
for inc in ${QUAD_VM_INCLUDE:-}; do
  [ -e "$inc" ] || die "QUAD_VM_INCLUDE: $inc not found"
  inc="$(realpath -- "$inc")"
  mkdir -p "$R$(dirname "$inc")"
  cp -aL -- "$inc" "$R$(dirname "$inc")/"
  if [ -f "$inc" ] && [ -x "$inc" ]; then put_with_libs "$inc"; fi
done
for m in $MODULES; do cp "$MODDIR/$m.ko" "$R/lib/modules/$m.ko"; done
# Debug builds carry ~100 MB of debug info each, which the guest keeps in RAM (the
# initramfs): strip it from the copies (symbols stay, so backtraces name functions).
if command -v strip > /dev/null; then
  find "$R" -type f -size +1M -exec sh -c 'head -c 4 "$1" | grep -q "ELF" && strip --strip-debug "$1" 2> /dev/null || true' _ {} \;
fi
printf '127.0.0.1 localhost\n::1 localhost ip6-localhost\n' >"$R/etc/hosts"
printf 'root:x:0:0:root:/root:/bin/sh\n' >"$R/etc/passwd"
printf 'root:x:0:\n' >"$R/etc/group"
# Paths like $CARGO_MANIFEST_DIR/../../config need the directory to exist.
case "${CARGO_MANIFEST_DIR:-}" in /*) mkdir -p "$R$CARGO_MANIFEST_DIR" ;; esac

# Shell quoting for the generated scripts: 'x', with ' as '\''.
q="'"
sq() { printf "'%s'" "${1//$q/$q\\$q$q}"; }

NONCE="$(od -An -N8 -tx1 /dev/urandom | tr -d ' \n')"
START="QUAD-VM-START-$NONCE"
EXIT="QUAD-VM-EXIT-$NONCE:"
FAILED="QUAD-VM-SETUP-FAILED-$NONCE"

{ # environment passed through
  names="$(compgen -e | grep -E '^(RUST_[A-Z0-9_]+|NO_COLOR|CARGO_MANIFEST_DIR|CARGO_PKG_[A-Z_]+|CARGO_CRATE_NAME|QUAD_[A-Za-z0-9_]+)$' \
    | grep -Ev '^(QUAD_VM_.*|QUAD_VCAN)$' || true)"
  for n in $names ${QUAD_VM_ENV:-}; do
    case "$n" in ''|*[!A-Za-z0-9_]*|[0-9]*) die "QUAD_VM_ENV: bad variable name '$n'" ;; esac
    if [ -n "${!n+set}" ]; then printf 'export %s=%s\n' "$n" "$(sq "${!n}")"; fi
  done
  # The binary's stdout is the VM console, a tty: let colour follow the host's stdout.
  if [ -t 1 ]; then printf 'export TERM=%s\n' "$(sq "${TERM:-dumb}")"; else echo 'export TERM=dumb'; fi
} >"$R/env.sh"
{ # the command line
  printf 'set --'
  for a in "$@"; do printf ' %s' "$(sq "$a")"; done
  printf '\n'
} >"$R/args.sh"

cat >"$R/init" <<EOF
#!/bin/busybox sh
/bin/busybox mount -t devtmpfs devtmpfs /dev
exec </dev/console >/dev/console 2>&1
/bin/busybox --install -s
export PATH=/sbin:/bin:/usr/sbin:/usr/bin HOME=/root TMPDIR=/tmp
fail() { echo "quad-vm init: \$*"; echo "$FAILED"; stty -opost 2>/dev/null; poweroff -f; }
mount -t proc proc /proc || fail "mount /proc"
mount -t sysfs sysfs /sys || fail "mount /sys"
mkdir -p /dev/shm /dev/pts && mount -t tmpfs -o mode=1777 tmpfs /dev/shm && mount -t devpts devpts /dev/pts \
  || fail "mount /dev/shm, /dev/pts"
for m in $MODULES; do
  insmod /lib/modules/\$m.ko || fail "insmod \$m.ko"
done
ip link set dev lo up || fail "ip link set lo up"
vcans=""
i=0
while [ \$i -lt $NVCAN ]; do
  ip link add dev vcan\$i type vcan && ip link set dev vcan\$i mtu 72 && ip link set dev vcan\$i up \
    || fail "creating vcan\$i"
  vcans="\$vcans\${vcans:+,}vcan\$i"
  i=\$((i + 1))
done
export QUAD_VCAN="\$vcans"
. /env.sh
. /args.sh
# Raw output: no \\n -> \\r\\n, so the host gets the binary's bytes unchanged.
stty -opost || fail "stty -opost"
echo "$START"
cd /
$(sq "$BIN_ABS") "\$@" </dev/null
rc=\$?
echo "$EXIT\$rc"
stty -opost   # tcsetattr(TCSADRAIN): waits until the UART has sent everything
poweroff -f
EOF
chmod 755 "$R/init"

# newc entry for /dev/console (char 5:1), so the kernel can open it for init
# without root here (no mknod); appended as a second archive.
newc() {  # name mode rdevmajor rdevminor
  local ns=$(( ${#1} + 1 ))
  printf '070701%08X%08X%08X%08X%08X%08X%08X%08X%08X%08X%08X%08X%08X' \
    1 "$2" 0 0 1 0 0 0 0 "$3" "$4" "$ns" 0
  printf '%s\0' "$1"
  head -c $(( (4 - (110 + ns) % 4) % 4 )) /dev/zero
}
INITRD="$TMP/initramfs.cpio"
(cd "$R" && find . -mindepth 1 -print0 | LC_ALL=C sort -z \
  | cpio -o -0 -H newc -R 0:0 --quiet) >"$INITRD"
{ newc dev/console $((0020600)) 5 1; newc TRAILER!!! 0 0 0; } >>"$INITRD"

SIZE_MB=$(( $(stat -c %s "$INITRD") / 1048576 ))
NEED_MB=$(( 2 * SIZE_MB + 256 ))   # the archive and its unpacked copy both sit in RAM
[ "$MEM" -lt "$NEED_MB" ] && MEM="$NEED_MB"
verbose "initramfs ${SIZE_MB} MiB, built in $(elapsed "$T0") s; guest memory ${MEM} MiB"

# --------------------------------------------------------------- run the VM
T1="$(now)"
# The pipeline runs in the background so that INT/TERM traps fire at once
# (bash defers traps while it waits for a foreground job) and stop qemu.
stop_vm() {
  local _ p
  for _ in 1 2 3 4 5 6 7 8 9 10; do
    p="$(cat "$TMP/qemu.pid" 2>/dev/null || true)"
    if [ -n "$p" ]; then kill "$p" 2>/dev/null || true; return 0; fi
    sleep 0.2
  done
  return 1
}
on_signal() {  # code message
  if stop_vm; then wait "$PIPE_PID" 2>/dev/null || true; fi
  echo "$PROG: $2" >&2
  exit "$1"
}
trap 'on_signal 130 interrupted' INT
trap 'on_signal 143 terminated' TERM
{
  rc=0
  timeout --foreground -k 5 "$TIMEOUT" \
    qemu-system-x86_64 -accel "$ACCEL" -cpu max -machine pc -m "$MEM" -smp "$SMP" \
      -nodefaults -display none -nic none -no-reboot -serial stdio \
      -kernel "$KERNEL" -initrd "$INITRD" -pidfile "$TMP/qemu.pid" \
      -append "console=ttyS0 quiet loglevel=1 panic=-1 mitigations=off rdinit=/init ${QUAD_VM_APPEND:-}" \
      </dev/null 2>"$TMP/qemu.err" || rc=$?
  echo "$rc" 2>/dev/null >"$TMP/qemu.rc" || true
} | tee "$TMP/console.log" \
  | LC_ALL=C awk -v start="$START" -v ex="$EXIT" -v failed="$FAILED" -v rcfile="$TMP/rc" '
      state == 0 {
        if (index($0, start)) { state = 1 }
        else if (index($0, failed)) { print "setup-failed" > rcfile; close(rcfile); state = 2 }
        next
      }
      state == 1 {
        p = index($0, ex)
        if (p) {
          if (p > 1) printf "%s", substr($0, 1, p - 1)  # last output had no newline
          rc = substr($0, p + length(ex)); sub(/[^0-9].*$/, "", rc)
          print rc > rcfile; close(rcfile); state = 2; fflush(); next
        }
        print; fflush(); next
      }' &
PIPE_PID=$!
wait "$PIPE_PID" || true
QEMU_RC="$(cat "$TMP/qemu.rc" 2>/dev/null || echo 125)"
verbose "VM ran $(elapsed "$T1") s (qemu exit ${QEMU_RC}); total $(elapsed "$T0") s"

show_log() {
  if grep -q -- "$START" "$TMP/console.log" 2>/dev/null; then
    echo "$PROG: (the binary's output, and what the kernel printed meanwhile, is above)" >&2
  else
    echo "$PROG: ---- VM console (last 60 lines) ----" >&2
    tr -d '\r' <"$TMP/console.log" | tail -n 60 >&2
  fi
  if [ -s "$TMP/qemu.err" ]; then
    echo "$PROG: ---- qemu stderr ----" >&2
    tail -n 20 "$TMP/qemu.err" >&2
  fi
  echo "$PROG: ----" >&2
}
RC="$(cat "$TMP/rc" 2>/dev/null || true)"
case "$RC" in
  setup-failed)
    echo "$PROG: VM setup failed before running $BIN" >&2; show_log; exit 125 ;;
  [0-9]*)
    exit "$RC" ;;
esac
if [ "$QEMU_RC" -eq 124 ] || [ "$QEMU_RC" -eq 137 ]; then
  echo "$PROG: timed out after ${TIMEOUT} s: the VM never printed the exit marker for $BIN" >&2
  show_log; exit 124
fi
if grep -q 'terminating on signal' "$TMP/qemu.err" 2>/dev/null; then
  echo "$PROG: interrupted: $(grep -m1 'terminating on signal' "$TMP/qemu.err")" >&2
  exit 130
fi
if grep -q 'Kernel panic' "$TMP/console.log" 2>/dev/null; then
  echo "$PROG: kernel panic: the VM never printed the exit marker for $BIN" >&2
else
  echo "$PROG: the VM stopped (qemu exit ${QEMU_RC}) without printing the exit marker for $BIN" >&2
fi
show_log
exit 125
