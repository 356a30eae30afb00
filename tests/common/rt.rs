//! Shared by the real-time tests: a configuration that tolerates this VM's
//! stalls, and unique iceoryx2 instance names.
//!
//! On this 2-core VM the hypervisor steals whole vCPU slices (tens of ms at
//! a time, see BENCHMARKS.md), and then the simulator's thread — the servos —
//! misses replies no real servo would miss. The shipped rules (3 missed
//! replies, 10 overruns in a row) are right for the robot; the real-time
//! tests, which check the loop's mechanics, run on a copy of the shipped
//! configuration that allows 40 of each (100 ms at 400 Hz, still inside the
//! servos' 0.1 s watchdog) and an IMU silent for 0.1 s. Nothing else differs.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

pub const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

pub fn vm_tolerant_config() -> PathBuf {
    static P: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    P.get_or_init(make_config).clone()
}

fn make_config() -> PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-rt-config-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("quad_v2.toml");
    if !p.exists() {
        let text = std::fs::read_to_string(Path::new(ROOT).join("config/quad_v2.toml")).unwrap();
        let mut n = 0;
        let out: Vec<String> = text
            .lines()
            .map(|l| {
                if l.starts_with("missed_replies =") {
                    n += 1;
                    "missed_replies = 40".to_string()
                } else if l.starts_with("max_overrun_streak =") {
                    n += 1;
                    "max_overrun_streak = 40".to_string()
                } else if l.starts_with("imu_timeout_s =") {
                    n += 1;
                    "imu_timeout_s = 0.1".to_string()
                } else {
                    l.to_string()
                }
            })
            .collect();
        assert_eq!(n, 3, "the shipped configuration's safety keys moved");
        std::fs::copy(Path::new(ROOT).join("config/quad_v2.urdf"), d.join("quad_v2.urdf")).unwrap();
        let tmp = d.join("quad_v2.toml.tmp");
        std::fs::write(&tmp, out.join("\n") + "\n").unwrap();
        std::fs::rename(tmp, &p).unwrap();
    }
    p
}

/// A fresh iceoryx2 instance name: parallel tests never share services.
pub fn instance() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!("test{}x{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// One real-time daemon at a time in a test binary: each has two SCHED_FIFO
/// threads, and several on two cores starve each other's simulator.
pub fn rt_lock() -> std::sync::MutexGuard<'static, ()> {
    static L: std::sync::Mutex<()> = std::sync::Mutex::new(());
    L.lock().unwrap_or_else(|e| e.into_inner())
}

/// The uid and gid an unprivileged child runs as (nobody, nogroup).
pub const SPARE_ID: u32 = 65534;

/// Makes `c` run as an unprivileged user — what an operator's own login, or a
/// unit without its limits, is: no supplementary groups, uid and gid
/// `SPARE_ID`, RLIMIT_RTPRIO 0 (no SCHED_FIFO) — by dropping privileges in the
/// forked child before exec. `false` (nothing changed) when this test process
/// is not root and so cannot switch users.
pub fn as_unprivileged(c: &mut std::process::Command) -> bool {
    as_user(c, SPARE_ID, SPARE_ID)
}

/// As `as_unprivileged`, as uid `uid` with primary group `gid` and no other.
pub fn as_user(c: &mut std::process::Command, uid: u32, gid: u32) -> bool {
    use std::os::unix::process::CommandExt;
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return false;
    }
    // SAFETY: the closure only makes async-signal-safe system calls between fork and exec.
    unsafe {
        c.pre_exec(move || {
            let none = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
            let ok = libc::setrlimit(libc::RLIMIT_RTPRIO, &none) == 0 && libc::setgroups(0, std::ptr::null()) == 0 && libc::setresgid(gid, gid, gid) == 0 && libc::setresuid(uid, uid, uid) == 0;
            if ok { Ok(()) } else { Err(std::io::Error::last_os_error()) }
        });
    }
    true
}

/// Lets anyone open these files (the simulator's ptys, for an unprivileged child).
pub fn open_to_all(paths: &[String]) {
    use std::os::unix::fs::PermissionsExt;
    for p in paths {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o666)).unwrap();
    }
}

/// A directory anyone may write (an IPC root an unprivileged child can use).
pub fn shared_dir(name: &str) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let d = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o1777)).unwrap();
    d
}
