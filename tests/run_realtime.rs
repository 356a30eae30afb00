//! `quadd run` on the real-time loop: against the simulator in real time (its
//! own thread, one emulated fdcanusb pty per bus), against `quadd sim serve`'s
//! ptys as a hardware fdcanusb run, SIGTERM sitting it down, and kill -9
//! leaving every servo in timeout damping once its watchdog expires.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use quad_can::fdcanusb::FdcanusbTransport;
use quad_can::{CommandLimits, JointUnits, Mode, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport};
use serde_json::Value;

#[path = "common/rt.rs"]
mod common;
use common::{ROOT, instance, rt_lock, vm_tolerant_config};

fn dir() -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-rt-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn scenario(name: &str, text: &str) -> std::path::PathBuf {
    let p = dir().join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn quadd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadd"));
    c.current_dir(ROOT).env("QUAD_INSTANCE", instance());
    c
}

/// A child's stdout, line by line, read on a thread of its own (so that a
/// silent child makes a wait time out instead of hanging the test).
fn lines_of(stdout: std::process::ChildStdout) -> std::sync::mpsc::Receiver<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for l in BufReader::new(stdout).lines() {
            let Ok(l) = l else { break };
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    rx
}

/// Waits until a line contains `what`; `Err` with the lines seen when it does
/// not come within `within` or the output ends.
fn wait_for(lines: &std::sync::mpsc::Receiver<String>, what: &str, within: Duration, seen: &mut Vec<String>) -> Result<(), String> {
    let t0 = Instant::now();
    loop {
        let left = within.saturating_sub(t0.elapsed());
        match lines.recv_timeout(left) {
            Ok(l) => {
                seen.push(l.clone());
                if l.contains(what) {
                    return Ok(());
                }
            }
            Err(_) => return Err(format!("no `{what}` within {within:?}:\n{}", seen.join("\n"))),
        }
    }
}

/// Runs `attempt` up to twice: on this 2-core VM the hypervisor can stall the
/// simulated robot's thread for tens of ms (BENCHMARKS.md), which the controller
/// rightly faults as a silent bus. A second failure fails the test; every first
/// failure is printed.
fn twice(name: &str, mut attempt: impl FnMut() -> Result<(), String>) {
    // up to three attempts: on a slowed VM one retry was not always enough
    for k in 1..=3 {
        match attempt() {
            Ok(()) => return,
            Err(e) if k < 3 => eprintln!("{name}: attempt {k} failed, retrying:\n{e}"),
            Err(e) => panic!("{name} failed three times:\n{e}"),
        }
    }
}

/// The four pty paths `quadd sim serve --per-bus` prints first, one per bus.
fn pty_paths(server: &mut Child) -> Vec<String> {
    let mut out = BufReader::new(server.stdout.take().unwrap());
    (0..4)
        .map(|_| {
            let mut l = String::new();
            out.read_line(&mut l).unwrap();
            l.trim().to_string()
        })
        .collect()
}

fn kill(child: &mut Child, signal: i32) {
    // SAFETY: plain kill(2) on our child.
    unsafe { libc::kill(child.id() as i32, signal) };
}

#[test]
fn in_real_time_the_simulated_robot_stands_up_and_sits_down() {
    let _rt = rt_lock();
    let sc = scenario("rt.toml", "duration = 9.0\n[[at]]\nt = 0.5\ndo = \"stand\"\n[[at]]\nt = 5.0\ndo = \"sit\"\n");
    let out = dir().join("rt.json");
    let mut v = Value::Null;
    twice("stand and sit in real time", || {
        let o = quadd().args(["run", "--sim", "--quiet", "--config"]).arg(vm_tolerant_config()).arg("--scenario").arg(&sc).arg("--summary-json").arg(&out).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        v = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        if v["faults"].as_array().unwrap().is_empty() { Ok(()) } else { Err(format!("faults: {}", v["faults"])) }
    });
    assert_eq!(v["final_state"], "idle", "{}", v["faults"]);
    let to: Vec<&str> = v["transitions"].as_array().unwrap().iter().map(|t| t["to"].as_str().unwrap()).collect();
    assert_eq!(to, ["homing", "folded", "standing_up", "standing", "sitting_down", "idle"]);
    let stand = v["segments"].as_array().unwrap().iter().find(|s| s["entry"]["do"] == "stand").unwrap();
    assert_eq!(stand["state_end"], "standing");
    assert!((stand["truth_end"][2].as_f64().unwrap() - 0.25).abs() < 0.01, "{}", stand["truth_end"]);
    // 400 Hz for 9 s of wall clock: every period is either run or counted as
    // skipped by an overrun, never hidden. (How many overrun is a property of
    // the machine, measured in BENCHMARKS.md, not asserted here: this VM's
    // hypervisor has cost up to 15 % of the periods.)
    let cycles = v["loop"]["cycles"].as_u64().unwrap();
    let overruns = v["loop"]["overruns"].as_u64().unwrap();
    let skipped = v["loop"]["timing"]["skipped_periods"].as_u64().unwrap();
    assert!((3400..=3700).contains(&(cycles + skipped)), "{cycles} cycles + {skipped} skipped periods");
    assert!(skipped >= overruns && (overruns == 0) == (skipped == 0), "{}", v["loop"]);
    assert!(v["loop"]["timing"]["period_error"]["p50_us"].as_f64().is_some());
}

#[test]
fn sigterm_sits_a_standing_robot_down_then_stops() {
    let _rt = rt_lock();
    let sc = scenario("term.toml", "duration = 60.0\n[[at]]\nt = 0.3\ndo = \"stand\"\n");
    let out = dir().join("term.json");
    twice("SIGTERM sits it down", || {
        let mut child = quadd()
            .args(["run", "--sim", "--config"])
            .arg(vm_tolerant_config())
            .arg("--scenario")
            .arg(&sc)
            .arg("--summary-json")
            .arg(&out)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let lines = lines_of(child.stdout.take().unwrap());
        let mut seen = Vec::new();
        let r = wait_for(&lines, "standing_up → standing", Duration::from_secs(20), &mut seen).and_then(|()| {
            kill(&mut child, libc::SIGTERM);
            wait_for(&lines, "sitting_down → idle", Duration::from_secs(20), &mut seen)
        });
        if r.is_err() {
            kill(&mut child, libc::SIGKILL);
        }
        let status = child.wait().unwrap();
        r?;
        assert!(status.success(), "{status:?}");
        Ok(())
    });
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!((v["signalled"].as_bool(), v["final_state"].as_str()), (Some(true), Some("idle")), "{v}");
    assert!(v["seconds"].as_f64().unwrap() < 30.0, "it stopped long before the scenario's end");
}

/// The modes every servo reports now, read through the ptys (one per bus).
fn modes(paths: &[String]) -> Vec<(u8, Mode)> {
    let devices: Vec<(u8, &str)> = paths.iter().enumerate().map(|(i, p)| (i as u8 + 1, p.as_str())).collect();
    let t = FdcanusbTransport::open(&devices, false).unwrap();
    let specs: Vec<ServoSpec> = (1..=4u8).flat_map(|b| (1..=3u8).map(move |j| ServoSpec { address: ServoAddress { bus: b, id: 10 * b + j }, units: JointUnits::new(1) })).collect();
    let mut bus = ServoBus::new(t, specs.clone(), CommandLimits { max_torque_nm: 1.0, max_velocity_rad_s: 1.0, max_watchdog_timeout_s: 0.1 }, QueryResolutions::default()).unwrap();
    let now = bus.transport.now();
    let r = bus.cycle(&[ServoCommand::Query; 12], now + 200_000_000).unwrap();
    assert_eq!(r.replies, 12, "{r:?}");
    specs.iter().zip(bus.health()).map(|(s, h)| (s.address.id, h.last.unwrap().0.mode)).collect()
}

#[test]
fn killed_with_sigkill_while_standing_the_servos_fall_into_timeout_damping_and_a_restart_leaves_them_there() {
    let _rt = rt_lock();
    // the robot: `quadd sim serve`, one pty per bus, outliving the daemon
    let mut server = quadd().args(["sim", "serve", "--per-bus", "--seconds", "60"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let paths = pty_paths(&mut server);
    assert!(paths.iter().all(|p| p.starts_with("/dev/pts/")), "{paths:?}");
    // the daemon over those fdcanusbs, as on hardware: the configuration on disk, idle until the scenario asks
    let sc = scenario("hw.toml", "duration = 60.0\n[[at]]\nt = 0.3\ndo = \"stand\"\n");
    let mut seen = Vec::new();
    // (a stalled VM can fault homing's diagnostic exchange over the ptys: up to three starts)
    let mut r = Err(String::new());
    for _ in 0..3 {
        let mut daemon = quadd()
            .arg("run")
            .arg("--config")
            .arg(vm_tolerant_config())
            .args(["--allow", "no-imu", "--fdcanusb", &paths.join(","), "--scenario"])
            .arg(&sc)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let lines = lines_of(daemon.stdout.take().unwrap());
        seen.clear();
        r = wait_for(&lines, "standing_up → standing", Duration::from_secs(20), &mut seen);
        std::thread::sleep(Duration::from_millis(200));
        kill(&mut daemon, libc::SIGKILL);
        daemon.wait().unwrap();
        if r.is_ok() {
            break;
        }
        eprintln!("killed_with_sigkill…: a start failed, retrying:\n{}", seen.join("\n"));
    }
    if let Err(e) = r {
        kill(&mut server, libc::SIGTERM);
        server.wait().unwrap();
        panic!("{e}");
    }
    // no command since: every servo's watchdog (0.1 s in every command) has expired
    std::thread::sleep(Duration::from_millis(300));
    // item 2: a daemon restarted (as systemd's Restart= does) only listens until
    // an operator acts: the servos stay in the firmware's timeout damping
    let mut again =
        quadd().arg("run").arg("--config").arg(vm_tolerant_config()).args(["--allow", "no-imu", "--fdcanusb", &paths.join(",")]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let again_lines = lines_of(again.stdout.take().unwrap());
    let r = wait_for(&again_lines, "on the real-time loop", Duration::from_secs(20), &mut seen);
    std::thread::sleep(Duration::from_millis(1500));
    kill(&mut again, libc::SIGTERM);
    let st = again.wait().unwrap();
    if let Err(e) = r {
        kill(&mut server, libc::SIGTERM);
        server.wait().unwrap();
        panic!("{e}");
    }
    assert!(st.success(), "{st:?}");
    let m = modes(&paths);
    // and as mjbots' own client reads them
    let python = std::env::var("QUAD_MOTEUS_PYTHON").ok();
    let theirs = python.as_ref().map(|py| Command::new(py).current_dir(ROOT).arg("tests/clients/servo_modes.py").args(&paths).output().unwrap());
    kill(&mut server, libc::SIGTERM);
    server.wait().unwrap();
    assert!(m.iter().all(|&(_, mode)| mode == Mode::Timeout), "every servo in timeout (mode 11), after the restarted daemon too: {m:?}");
    match theirs {
        Some(o) => {
            let text = String::from_utf8_lossy(&o.stdout);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let modes: Vec<&str> = text.split_whitespace().collect();
            assert_eq!(modes.len(), 12, "{text}");
            assert!(modes.iter().all(|m| m.ends_with(":11")), "the moteus library reads every servo in timeout: {text}");
        }
        None => quad_can::test_support::skip(
            "run_realtime::killed_with_sigkill… (the moteus library's reading)",
            "QUAD_MOTEUS_PYTHON is not set",
            std::env::var("QUAD_REQUIRE_MOTEUS").is_ok_and(|v| v == "1"),
        ),
    }
}

#[test]
fn provisioning_writes_reads_back_and_run_refuses_servos_that_differ() {
    let _rt = rt_lock();
    let mut server = quadd().args(["sim", "serve", "--per-bus", "--seconds", "60"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let paths = pty_paths(&mut server);
    let devices = paths.join(",");
    // a configuration that differs in one key, next to a copy of the URDF
    let d = dir().join("cfg140");
    std::fs::create_dir_all(&d).unwrap();
    let text = std::fs::read_to_string(format!("{ROOT}/config/quad_v2.toml")).unwrap();
    std::fs::write(d.join("quad_v2.toml"), text.replace("\"servo.pid_position.kp 150.0\"", "\"servo.pid_position.kp 140.0\"")).unwrap();
    std::fs::copy(format!("{ROOT}/config/quad_v2.urdf"), d.join("quad_v2.urdf")).unwrap();
    let other = d.join("quad_v2.toml").display().to_string();
    let provision = |cfg: &str, dry: bool| {
        let mut args = vec!["servos", "--config", cfg, "provision", "--fdcanusb", &devices];
        if dry {
            args.push("--dry-run");
        }
        let o = quadd().args(&args).output().unwrap();
        (o.status.code().unwrap_or(-1), format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
    };
    // the simulated servos power up provisioned
    let (code, text) = provision("config/quad_v2.toml", true);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("0 of 132 values differ"), "{text}");
    let (code, text) = provision(&other, true);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("12 of 132") && text.contains("servo 11 (bus 1): `servo.pid_position.kp` is 150"), "{text}");
    let (code, text) = provision(&other, false);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("provisioned 12 servos"), "{text}");
    // now the servos differ from the shipped configuration: run refuses, naming servo and key, and moves nothing
    let sc = scenario("refuse.toml", "duration = 5.0\n[[at]]\nt = 0.2\ndo = \"stand\"\n");
    let o = quadd().args(["run", "--config", "config/quad_v2.toml", "--fdcanusb", &devices, "--scenario"]).arg(&sc).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("servo 11") && err.contains("servo.pid_position.kp") && err.contains("quadd servos provision"), "{err}");
    assert!(!String::from_utf8_lossy(&o.stdout).contains("homing"), "nothing moved");
    let (code, text) = provision("config/quad_v2.toml", false);
    assert_eq!(code, 0, "{text}");
    kill(&mut server, libc::SIGTERM);
    server.wait().unwrap();
}

#[test]
fn item1_sigterm_while_walking_stops_the_walk_and_sits_down_before_ending() {
    let _rt = rt_lock();
    let sc = scenario("term-walk.toml", "duration = 60.0\n[[at]]\nt = 0.3\ndo = \"stand\"\n[[at]]\nt = 4.5\ndo = \"walk\"\ngait = \"trot\"\nvelocity = [0.3, 0.0, 0.0]\n");
    let out = dir().join("term-walk.json");
    twice("SIGTERM while walking", || {
        let mut child = quadd()
            .args(["run", "--sim", "--config"])
            .arg(vm_tolerant_config())
            .arg("--scenario")
            .arg(&sc)
            .arg("--summary-json")
            .arg(&out)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let lines = lines_of(child.stdout.take().unwrap());
        let mut seen = Vec::new();
        let r = wait_for(&lines, "standing → walking", Duration::from_secs(20), &mut seen).and_then(|()| {
            // mid-stride, at speed
            std::thread::sleep(Duration::from_millis(2500));
            kill(&mut child, libc::SIGTERM);
            wait_for(&lines, "sitting_down → idle", Duration::from_secs(20), &mut seen)
        });
        if r.is_err() {
            kill(&mut child, libc::SIGKILL);
        }
        let status = child.wait().unwrap();
        r?;
        assert!(status.success(), "{status:?}");
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        if !v["faults"].as_array().unwrap().is_empty() {
            return Err(format!("faults: {}", v["faults"]));
        }
        assert_eq!((v["signalled"].as_bool(), v["final_state"].as_str(), v["ended"].as_str()), (Some(true), Some("idle"), Some("settled")), "{v}");
        assert_eq!(v["fell"], false, "{v}");
        let to: Vec<&str> = v["transitions"].as_array().unwrap().iter().map(|t| t["to"].as_str().unwrap()).collect();
        assert_eq!(&to[to.len() - 3..], ["walking", "sitting_down", "idle"], "the walk stopped, then sat: {to:?}");
        Ok(())
    });
}

#[test]
fn item1_an_exit_in_estop_and_a_second_signal_leave_every_servo_damping_not_limp() {
    let _rt = rt_lock();
    let mut server = quadd().args(["sim", "serve", "--per-bus", "--seconds", "90"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let paths = pty_paths(&mut server);
    let devices = paths.join(",");
    let run = |name: &str, text: &str, wait: &str, signals: usize| -> Result<Value, String> {
        let sc = scenario(name, text);
        let out = dir().join(format!("{name}.json"));
        let mut daemon = quadd()
            .arg("run")
            .arg("--config")
            .arg(vm_tolerant_config())
            .args(["--allow", "no-imu", "--fdcanusb", &devices, "--scenario"])
            .arg(&sc)
            .arg("--summary-json")
            .arg(&out)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let lines = lines_of(daemon.stdout.take().unwrap());
        let mut seen = Vec::new();
        let r = wait_for(&lines, wait, Duration::from_secs(20), &mut seen);
        let t0 = Instant::now();
        for _ in 0..signals {
            kill(&mut daemon, libc::SIGTERM);
            std::thread::sleep(Duration::from_millis(100));
        }
        let st = daemon.wait().unwrap();
        r?;
        assert!(st.success(), "{st:?}");
        assert!(t0.elapsed() < Duration::from_secs(2), "ended at once: {:?}", t0.elapsed());
        Ok(serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap())
    };
    // (a stalled VM can fault homing's diagnostic exchange over the ptys: up to three starts)
    let retried = |name: &str, text: &str, wait: &str, signals: usize| {
        let mut r = run(name, text, wait, signals);
        for _ in 0..2 {
            match &r {
                Err(e) => eprintln!("{name}: a start failed, retrying:\n{e}"),
                Ok(_) => break,
            }
            r = run(name, text, wait, signals);
        }
        r
    };
    // e-stopped, then SIGTERM: the exit keeps the e-stop's damping
    let estop = retried("hw-estop.toml", "duration = 60.0\n[[at]]\nt = 0.3\ndo = \"stand\"\n[[at]]\nt = 4.5\ndo = \"estop\"\n", "→ estop", 1);
    let after_estop = modes(&paths);
    // standing, then two SIGTERMs: the second gives up the sit-down and damps at once
    let twice = retried("hw-twice.toml", "duration = 60.0\n[[at]]\nt = 0.3\ndo = \"stand\"\n", "standing_up → standing", 2);
    let after_twice = modes(&paths);
    kill(&mut server, libc::SIGTERM);
    server.wait().unwrap();
    let (estop, twice) = (estop.unwrap(), twice.unwrap());
    assert_eq!(estop["final_state"], "estop", "{estop}");
    assert_eq!(twice["ended"], "second signal", "{twice}");
    assert!(matches!(twice["final_state"].as_str(), Some("standing" | "sitting_down")), "{twice}");
    assert!(after_estop.iter().all(|&(_, m)| m == Mode::ZeroVelocity), "damping (mode 12) after an e-stopped exit: {after_estop:?}");
    assert!(after_twice.iter().all(|&(_, m)| m == Mode::ZeroVelocity), "damping (mode 12) after a second signal: {after_twice:?}");
}

#[test]
fn item8_a_hardware_run_without_an_imu_or_real_time_is_refused_unless_named() {
    let _rt = rt_lock();
    let mut server = quadd().args(["sim", "serve", "--per-bus", "--seconds", "60"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let paths = pty_paths(&mut server);
    let devices = paths.join(",");
    let sc = scenario("hw-refuse.toml", "duration = 3.0\n[[at]]\nt = 0.2\ndo = \"stand\"\n");
    let run = |extra: &[&str], unprivileged: bool| {
        let mut c = quadd();
        c.arg("run").arg("--config").arg(vm_tolerant_config()).args(["--fdcanusb", &devices]).args(extra).arg("--scenario").arg(&sc);
        if unprivileged {
            assert!(common::as_unprivileged(&mut c));
            c.env("QUAD_IPC_ROOT", common::shared_dir("quadd-ipc-nobody"));
        }
        let o = c.output().unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stdout).to_string(), String::from_utf8_lossy(&o.stderr).to_string())
    };
    // fdcanusb has no IMU: refused, naming the override, nothing moved
    let (code, out, err) = run(&[], false);
    let no_imu = (code, err.contains("no IMU") && err.contains("--allow no-imu"), out.contains("homing"));
    // --no-rt on hardware: refused
    let (code2, out2, err2) = run(&["--allow", "no-imu", "--no-rt"], false);
    let no_rt = (code2, err2.contains("--allow no-realtime"), out2.contains("homing"));
    // an operator's own login (no CAP_SYS_NICE, RLIMIT_RTPRIO 0): SCHED_FIFO refused, so the run is
    let switched = unsafe { libc::geteuid() } == 0;
    let refused_fifo = switched.then(|| {
        common::open_to_all(&paths);
        let (code, out, err) = run(&["--allow", "no-imu"], true);
        (code, err.contains("SCHED_FIFO") && err.contains("--allow no-realtime"), out.contains("homing"), err)
    });
    kill(&mut server, libc::SIGTERM);
    server.wait().unwrap();
    assert_eq!(no_imu, (Some(1), true, false), "{err}");
    assert_eq!(no_rt, (Some(1), true, false), "{err2}");
    match refused_fifo {
        Some((code, named, moved, err)) => assert_eq!((code, named, moved), (Some(1), true, false), "{err}"),
        None => quad_can::test_support::skip("run_realtime::item8… (as an unprivileged user)", "the tests do not run as root: no user to switch to", false),
    }
}

#[test]
fn item7_while_the_daemon_runs_no_other_command_can_drive_its_buses() {
    let _rt = rt_lock();
    let mut server = quadd().args(["sim", "serve", "--per-bus", "--seconds", "60"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let paths = pty_paths(&mut server);
    let devices = paths.join(",");
    let sc = scenario("hw-held.toml", "duration = 30.0\n");
    let mut daemon = quadd()
        .arg("run")
        .arg("--config")
        .arg(vm_tolerant_config())
        .args(["--allow", "no-imu", "--fdcanusb", &devices, "--scenario"])
        .arg(&sc)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lines = lines_of(daemon.stdout.take().unwrap());
    let mut seen = Vec::new();
    let up = wait_for(&lines, "on the real-time loop", Duration::from_secs(20), &mut seen);
    std::thread::sleep(Duration::from_millis(300));
    let refused = |args: &[&str]| {
        let o = quadd().args(args).output().unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stderr).to_string() + &String::from_utf8_lossy(&o.stdout))
    };
    let second = refused(&["run", "--config", &vm_tolerant_config().display().to_string(), "--allow", "no-imu", "--fdcanusb", &devices, "--scenario", &sc.display().to_string()]);
    let provision = refused(&["servos", "provision", "--fdcanusb", &devices, "--dry-run"]);
    let jog = refused(&["servos", "jog", "--yes", "--servo", "13", "--fdcanusb", &devices]);
    kill(&mut daemon, libc::SIGTERM);
    let st = daemon.wait().unwrap();
    // and once it has ended, the buses are free again
    let after = refused(&["servos", "provision", "--fdcanusb", &devices, "--dry-run"]);
    kill(&mut server, libc::SIGTERM);
    server.wait().unwrap();
    up.unwrap();
    assert!(st.success(), "{st:?}");
    for (what, (ok, text)) in [("a second run", second), ("servos provision", provision), ("servos jog", jog)] {
        assert!(!ok && text.contains("in use by another program"), "{what}: {text}");
    }
    assert!(after.0, "free after the daemon: {}", after.1);
}
