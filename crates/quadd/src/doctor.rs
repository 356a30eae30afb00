//! `quadd doctor`: what this machine has of what the robot needs — the
//! kernel (PREEMPT_RT), the CPU governor, isolated cores, real-time limits,
//! CAN interfaces (up, CAN-FD, the bitrates the servos use), the pi3hat's
//! spidev nodes, an fdcanusb, the gamepad — each with the command that fixes
//! what is wrong. The file checks read below a root directory (`/` on the
//! robot; a fake tree in the tests), so each rule is tested without the hardware.

use std::path::{Path, PathBuf};

use serde_json::json;

/// How a check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Ok,
    /// Works, but not as the robot should run (e.g. no PREEMPT_RT).
    Warn,
    /// The robot cannot run this way.
    Fail,
    /// Not applicable here (e.g. no CAN interface at all: the robot may use the pi3hat).
    Info,
}

impl Status {
    fn tag(self) -> &'static str {
        match self {
            Status::Ok => "ok  ",
            Status::Warn => "WARN",
            Status::Fail => "FAIL",
            Status::Info => "info",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Check {
    pub what: &'static str,
    pub status: Status,
    pub detail: String,
    /// The command (or change) that fixes it.
    pub fix: Option<String>,
}

fn check(what: &'static str, status: Status, detail: impl Into<String>, fix: Option<&str>) -> Check {
    Check { what, status, detail: detail.into(), fix: fix.map(str::to_string) }
}

fn read(root: &Path, path: &str) -> Option<String> {
    std::fs::read_to_string(root.join(path.trim_start_matches('/'))).ok().map(|s| s.trim().to_string())
}

/// The kernel's release (`/proc/sys/kernel/osrelease`).
pub fn kernel_version() -> String {
    read(Path::new("/"), "/proc/sys/kernel/osrelease").unwrap_or_else(|| "an unknown kernel".into())
}

/// PREEMPT_RT: `/sys/kernel/realtime` reads 1 (set by RT kernels), or the version string says so.
pub fn kernel_is_preempt_rt(root: &Path) -> bool {
    read(root, "/sys/kernel/realtime").is_some_and(|s| s == "1") || read(root, "/proc/sys/kernel/version").is_some_and(|v| v.contains("PREEMPT_RT"))
}

fn kernel(root: &Path) -> Check {
    if kernel_is_preempt_rt(root) {
        check("kernel", Status::Ok, "PREEMPT_RT", None)
    } else {
        let v = read(root, "/proc/sys/kernel/version").unwrap_or_default();
        check(
            "kernel",
            Status::Warn,
            format!("not PREEMPT_RT ({v}): wake-ups can be late by milliseconds"),
            Some("install a PREEMPT_RT kernel (Raspberry Pi OS / Debian arm64: `sudo apt install linux-image-rt-arm64`), reboot, then `quadd rt-test`"),
        )
    }
}

fn governor(root: &Path) -> Check {
    let mut govs = Vec::new();
    for cpu in 0..256 {
        match read(root, &format!("/sys/devices/system/cpu/cpu{cpu}/cpufreq/scaling_governor")) {
            Some(g) => govs.push((cpu, g)),
            None if cpu > 0 && read(root, &format!("/sys/devices/system/cpu/cpu{cpu}/online")).is_none() && !root.join(format!("sys/devices/system/cpu/cpu{cpu}")).exists() => break,
            None => {}
        }
    }
    if govs.is_empty() {
        return check("cpu governor", Status::Info, "no cpufreq here (a VM, or a fixed clock)", None);
    }
    let slow: Vec<String> = govs.iter().filter(|(_, g)| g != "performance").map(|(c, g)| format!("cpu{c} {g}")).collect();
    if slow.is_empty() {
        check("cpu governor", Status::Ok, format!("performance on {} CPU(s)", govs.len()), None)
    } else {
        check(
            "cpu governor",
            Status::Warn,
            format!("{}: the clock ramps under load, and the loop's timing with it", slow.join(", ")),
            Some("echo performance | sudo tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor"),
        )
    }
}

fn isolated(root: &Path) -> Check {
    match read(root, "/sys/devices/system/cpu/isolated") {
        Some(s) if !s.is_empty() => check("isolated cores", Status::Ok, format!("CPU(s) {s} isolated: pin the loop there (`quadd run --cpu N`)"), None),
        _ => check(
            "isolated cores",
            Status::Warn,
            "none: the loop shares its CPU with everything else",
            Some("add `isolcpus=3 nohz_full=3 rcu_nocbs=3` to /boot/firmware/cmdline.txt, reboot, and run `quadd run --cpu 3`"),
        ),
    }
}

/// The process's soft and hard limit of a resource.
fn rlimit(resource: libc::__rlimit_resource_t) -> (u64, u64) {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes the struct it is given.
    unsafe { libc::getrlimit(resource, &mut r) };
    (r.rlim_cur, r.rlim_max)
}

fn rt_limits() -> Check {
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let (rtprio, _) = rlimit(libc::RLIMIT_RTPRIO);
    let (memlock, _) = rlimit(libc::RLIMIT_MEMLOCK);
    let fix =
        "run under the shipped systemd unit (LimitRTPRIO=99, LimitMEMLOCK=infinity), or add `@quad - rtprio 99` and `@quad - memlock unlimited` to /etc/security/limits.d/quad.conf and log in again";
    if root {
        return check("real-time limits", Status::Ok, "running as root (SCHED_FIFO and mlockall permitted)", None);
    }
    let mut missing = Vec::new();
    if rtprio < 80 {
        missing.push(format!("RLIMIT_RTPRIO {rtprio} (< 80: no SCHED_FIFO 80 for the loop)"));
    }
    if memlock != libc::RLIM_INFINITY {
        missing.push(format!("RLIMIT_MEMLOCK {} KiB (mlockall needs unlimited)", memlock / 1024));
    }
    if missing.is_empty() { check("real-time limits", Status::Ok, "rtprio and memlock permit the loop's setup", None) } else { check("real-time limits", Status::Warn, missing.join("; "), Some(fix)) }
}

/// What `ip -details link show` says of a CAN interface: (state up, FD, bitrate, data bitrate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanDetails {
    pub up: bool,
    pub fd: bool,
    pub bitrate: Option<u64>,
    pub dbitrate: Option<u64>,
}

/// Parses `ip -details link show dev IFACE` (iproute2's text).
pub fn parse_ip_details(text: &str) -> CanDetails {
    let words: Vec<&str> = text.split_whitespace().collect();
    let after = |key: &str| words.windows(2).find(|w| w[0] == key).and_then(|w| w[1].parse().ok());
    let flags = words.get(2).copied().unwrap_or("");
    CanDetails { up: flags.contains("UP") && !text.contains("state DOWN"), fd: words.windows(2).any(|w| w[0] == "can" && w[1].contains("FD")), bitrate: after("bitrate"), dbitrate: after("dbitrate") }
}

fn can_interfaces(root: &Path, live: bool) -> Vec<Check> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir(root.join("sys/class/net")) else {
        return vec![check("CAN", Status::Info, "no /sys/class/net", None)];
    };
    let mut names: Vec<String> = dir.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    for n in names {
        // ARPHRD_CAN
        if read(root, &format!("/sys/class/net/{n}/type")).as_deref() != Some("280") {
            continue;
        }
        let mtu = read(root, &format!("/sys/class/net/{n}/mtu")).and_then(|m| m.parse::<u32>().ok()).unwrap_or(0);
        let details = if live {
            std::process::Command::new("ip").args(["-details", "link", "show", "dev", &n]).output().ok().map(|o| parse_ip_details(&String::from_utf8_lossy(&o.stdout)))
        } else {
            read(root, &format!("/ip-details/{n}")).map(|t| parse_ip_details(&t))
        };
        let fix = format!("sudo ip link set {n} down; sudo ip link set {n} up type can bitrate 1000000 dbitrate 5000000 fd on restart-ms 100");
        let vcan = n.starts_with("vcan");
        let (status, detail) = match details {
            _ if mtu != 72 => (Status::Fail, format!("MTU {mtu}: not CAN-FD (moteus speaks CAN-FD; the MTU is 72)")),
            _ if vcan => (Status::Info, "a virtual CAN-FD bus (tests)".to_string()),
            Some(d) if !d.up => (Status::Fail, "down".to_string()),
            Some(d) if !d.fd => (Status::Fail, "up, but not in FD mode".to_string()),
            Some(d) if d.bitrate != Some(1_000_000) || d.dbitrate != Some(5_000_000) => {
                (Status::Fail, format!("bitrate {:?} / data bitrate {:?}: the servos run 1 Mbit/s / 5 Mbit/s", d.bitrate, d.dbitrate))
            }
            Some(_) => (Status::Ok, "up, CAN-FD, 1 Mbit/s / 5 Mbit/s".to_string()),
            None => (Status::Warn, "cannot read its bitrates (`ip` missing?)".to_string()),
        };
        let fix = (status == Status::Fail || status == Status::Warn).then_some(fix.as_str());
        out.push(Check { what: "CAN", status, detail: format!("{n}: {detail}"), fix: fix.map(str::to_string) });
    }
    if out.is_empty() {
        out.push(check("CAN", Status::Info, "no SocketCAN interface (fine with --pi3hat or --fdcanusb)", None));
    }
    out
}

fn pi3hat(root: &Path, live: bool) -> Check {
    let product = read(root, "/sys/firmware/devicetree/base/hat/product").map(|p| p.trim_end_matches('\0').to_string());
    let hat = product.as_deref().is_some_and(|p| p.starts_with("mjbots quad pi3 hat"));
    let nodes = ["/dev/spidev0.0", "/dev/spidev1.0", "/dev/spidev1.1"];
    let missing: Vec<&str> = nodes.iter().copied().filter(|n| !root.join(n.trim_start_matches('/')).exists()).collect();
    let denied: Vec<&str> = if live { nodes.iter().copied().filter(|n| !missing.contains(n) && std::fs::OpenOptions::new().read(true).write(true).open(n).is_err()).collect() } else { Vec::new() };
    match (hat, missing.is_empty(), denied.is_empty()) {
        (_, true, true) => {
            check("pi3hat", Status::Ok, format!("{}spidev nodes present{}: `quadd run --pi3hat`", if hat { "board found (devicetree), " } else { "" }, if live { " and writable" } else { "" }), None)
        }
        (_, true, false) => {
            check("pi3hat", Status::Fail, format!("{} not writable by this user", denied.join(", ")), Some("sudo usermod -aG spi $USER (then log in again), or install the shipped udev rule"))
        }
        (true, false, _) => check(
            "pi3hat",
            Status::Fail,
            format!("the board is there (devicetree: {}) but {} missing", product.unwrap_or_default(), missing.join(", ")),
            Some("add `dtparam=spi=on` and `dtoverlay=spi1-2cs` to /boot/firmware/config.txt and reboot"),
        ),
        (false, false, _) => check("pi3hat", Status::Info, "no pi3hat (no devicetree entry, no spidev nodes)", None),
    }
}

fn fdcanusb(root: &Path) -> Check {
    if root.join("dev/fdcanusb").exists() {
        return check("fdcanusb", Status::Ok, "/dev/fdcanusb (the udev rule's link): `quadd run --fdcanusb /dev/fdcanusb`", None);
    }
    let by_id: Vec<String> = std::fs::read_dir(root.join("dev/serial/by-id"))
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.contains("fdcanusb")).collect())
        .unwrap_or_default();
    match by_id.first() {
        Some(n) => check("fdcanusb", Status::Warn, format!("/dev/serial/by-id/{n} but no /dev/fdcanusb link"), Some("install the shipped udev rule (it links /dev/fdcanusb and sets the group)")),
        None => check("fdcanusb", Status::Info, "none plugged in", None),
    }
}

fn gamepad(cfg: &quad_config::RobotConfig, live: bool) -> Check {
    if !live {
        return check("gamepad", Status::Info, "not probed", None);
    }
    match crate::gamepad::configured(&cfg.gamepad) {
        Some(p) => check("gamepad", Status::Ok, format!("{} (the configuration's)", p.display()), None),
        None => check(
            "gamepad",
            Status::Warn,
            format!("none readable matches {:04x}:{:04x} / `{}` (`quadd gamepad list`)", cfg.gamepad.vendor, cfg.gamepad.product, cfg.gamepad.name),
            Some(
                "plug the F710's receiver in (switch on its back at X), and be in the group that owns it: `quad-gamepad` with the package's udev rule (sudo usermod -aG quad-gamepad $USER), else `input`",
            ),
        ),
    }
}

/// Every check, reading files below `root` (`live`: also run `ip`, open devices, enumerate gamepads).
pub fn checks(root: &Path, live: bool, cfg: Option<&quad_config::RobotConfig>) -> Vec<Check> {
    let mut c = vec![kernel(root), governor(root), isolated(root)];
    if live {
        c.push(rt_limits());
    }
    c.extend(can_interfaces(root, live));
    c.push(pi3hat(root, live));
    c.push(fdcanusb(root));
    if let Some(cfg) = cfg {
        c.push(gamepad(cfg, live));
        c.push(check("configuration", Status::Ok, format!("{}: servos on bus(es) {:?}", cfg.file.display(), cfg.servo_map().buses()), None));
    }
    c
}

pub fn run(config: Option<&Path>, json: bool, root: Option<PathBuf>) -> Result<(String, bool), String> {
    let live = root.is_none();
    let root = root.unwrap_or_else(|| PathBuf::from("/"));
    let cfg = crate::load_config(config, true);
    let mut all = checks(&root, live, cfg.as_ref().ok());
    if let Err(e) = &cfg {
        all.push(Check { what: "configuration", status: Status::Fail, detail: e.clone(), fix: None });
    }
    let failed = all.iter().filter(|c| c.status == Status::Fail).count();
    let warned = all.iter().filter(|c| c.status == Status::Warn).count();
    if json {
        let v: Vec<_> = all.iter().map(|c| json!({ "check": c.what, "status": c.status.tag().trim().to_lowercase(), "detail": c.detail, "fix": c.fix })).collect();
        return serde_json::to_string_pretty(&json!({ "checks": v, "failed": failed, "warnings": warned })).map(|t| (t, failed == 0)).map_err(|e| e.to_string());
    }
    let mut s = String::new();
    for c in &all {
        s += &format!("{} {:<17} {}\n", c.status.tag(), c.what, c.detail);
        if let Some(f) = &c.fix {
            s += &format!("     {:<17} fix: {f}\n", "");
        }
    }
    s += &format!("{failed} problem(s) that stop the robot, {warned} that degrade it");
    Ok((s, failed == 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(files: &[(&str, &str)]) -> PathBuf {
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let d = std::env::temp_dir().join(format!("quadd-doctor-{}-{}", std::process::id(), N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)));
        let _ = std::fs::remove_dir_all(&d);
        for (p, text) in files {
            let f = d.join(p.trim_start_matches('/'));
            std::fs::create_dir_all(f.parent().unwrap()).unwrap();
            std::fs::write(f, text).unwrap();
        }
        d
    }

    fn find<'a>(c: &'a [Check], what: &str) -> Vec<&'a Check> {
        c.iter().filter(|c| c.what == what).collect()
    }

    #[test]
    fn a_stock_pi_is_told_what_to_change() {
        let root = tree(&[
            ("/proc/sys/kernel/version", "#1 SMP PREEMPT Debian 6.1.0-21-arm64"),
            ("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor", "ondemand"),
            ("/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor", "performance"),
            ("/sys/devices/system/cpu/isolated", ""),
            ("/sys/class/net/can0/type", "280"),
            ("/sys/class/net/can0/mtu", "16"),
            ("/sys/class/net/can1/type", "280"),
            ("/sys/class/net/can1/mtu", "72"),
            (
                "/ip-details/can1",
                "4: can1: <NOARP,UP,LOWER_UP,ECHO> mtu 72 qdisc pfifo_fast state UP mode DEFAULT group default qlen 10\n    link/can  promiscuity 0 minmtu 0 maxmtu 0\n    can <FD> state ERROR-ACTIVE (berr-counter tx 0 rx 0) restart-ms 100\n\t  bitrate 500000 sample-point 0.875",
            ),
            ("/sys/class/net/eth0/type", "1"),
            ("/sys/firmware/devicetree/base/hat/product", "mjbots quad pi3 hat\0"),
        ]);
        let c = checks(&root, false, None);
        assert_eq!(find(&c, "kernel")[0].status, Status::Warn);
        let g = find(&c, "cpu governor")[0];
        assert!(g.status == Status::Warn && g.detail.contains("cpu0 ondemand") && !g.detail.contains("cpu1"), "{g:?}");
        assert!(g.fix.as_ref().unwrap().contains("performance"));
        assert_eq!(find(&c, "isolated cores")[0].status, Status::Warn);
        let can = find(&c, "CAN");
        assert_eq!(can.len(), 2, "{can:?}");
        assert!(can[0].status == Status::Fail && can[0].detail.contains("MTU 16"), "{:?}", can[0]);
        assert!(can[1].status == Status::Fail && can[1].detail.contains("500000"), "{:?}", can[1]);
        assert!(can[1].fix.as_ref().unwrap().contains("bitrate 1000000 dbitrate 5000000 fd on"));
        let hat = find(&c, "pi3hat")[0];
        assert!(hat.status == Status::Fail && hat.fix.as_ref().unwrap().contains("spi1-2cs"), "{hat:?}");
        assert_eq!(find(&c, "fdcanusb")[0].status, Status::Info);
    }

    #[test]
    fn a_prepared_robot_passes() {
        let root = tree(&[
            ("/sys/kernel/realtime", "1"),
            ("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor", "performance"),
            ("/sys/devices/system/cpu/isolated", "3"),
            ("/sys/class/net/can0/type", "280"),
            ("/sys/class/net/can0/mtu", "72"),
            (
                "/ip-details/can0",
                "3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 72 qdisc pfifo_fast state UP\n    can <BERR-REPORTING,FD> state ERROR-ACTIVE restart-ms 100\n\t  bitrate 1000000 sample-point 0.750\n\t  dbitrate 5000000 dsample-point 0.750",
            ),
            ("/dev/spidev0.0", ""),
            ("/dev/spidev1.0", ""),
            ("/dev/spidev1.1", ""),
            ("/dev/fdcanusb", ""),
        ]);
        let c = checks(&root, false, None);
        assert!(c.iter().all(|c| c.status == Status::Ok), "{c:#?}");
    }

    #[test]
    fn iproute2_s_details_are_parsed() {
        let d = parse_ip_details("5: can0: <NOARP,ECHO> mtu 72 qdisc noop state DOWN mode DEFAULT\n    can <FD> state STOPPED restart-ms 0\n bitrate 1000000 dbitrate 5000000");
        assert_eq!(d, CanDetails { up: false, fd: true, bitrate: Some(1_000_000), dbitrate: Some(5_000_000) });
    }
}
