//! The state bus and the command channel between processes (iceoryx2): the
//! daemon in real-time simulation, `quadd log --out` as its own process,
//! `quadd ctl` sending commands and printing the daemon's answers. What the
//! commands did is read back from the log: the cycle's own inputs.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use quad_telemetry::CycleFrame;
use quad_telemetry::frame::{request, state_of};
use quad_telemetry::log::CYCLE_TOPIC;
use serde_json::Value;

#[path = "common/rt.rs"]
mod common;
use common::{ROOT, instance, rt_lock, vm_tolerant_config};

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-ipc-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn quadd(inst: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadd"));
    c.current_dir(ROOT).env("QUAD_INSTANCE", inst);
    c
}

fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// A daemon on the simulated robot in real time, waiting for commands for `seconds`.
fn daemon(inst: &str, seconds: f64, summary: &Path) -> Child {
    let sc = dir().join(format!("{inst}.toml"));
    std::fs::write(&sc, format!("duration = {seconds}\n")).unwrap();
    let mut c = quadd(inst)
        .args(["run", "--sim", "--quiet", "--config"])
        .arg(vm_tolerant_config())
        .arg("--scenario")
        .arg(&sc)
        .arg("--summary-json")
        .arg(summary)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // ready once it answers
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        let o = quadd(inst).args(["ctl", "clear"]).output().unwrap();
        if String::from_utf8_lossy(&o.stdout).contains("not allowed") {
            return c;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = c.kill();
    let _ = c.wait();
    panic!("the daemon `{inst}` never answered");
}

fn logger(inst: &str, out: &Path) -> Child {
    quadd(inst).args(["log", "--out"]).arg(out).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
}

fn ctl(inst: &str, args: &[&str]) -> (bool, String) {
    let o = quadd(inst).arg("ctl").args(args).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!err.contains("panicked"), "{err}");
    (o.status.success(), String::from_utf8_lossy(&o.stdout).trim().to_string() + &err)
}

fn signal(c: &Child, sig: libc::c_int) {
    // SAFETY: a child we spawned.
    unsafe { libc::kill(c.id() as libc::pid_t, sig) };
}

fn wait_with_timeout(c: &mut Child, s: u64) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = c.try_wait().unwrap() {
            return st;
        }
        if t0.elapsed() > Duration::from_secs(s) {
            let _ = c.kill();
            panic!("a child did not end within {s} s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn frames(log: &Path) -> Vec<CycleFrame> {
    let mut v = Vec::new();
    let _ = quad_telemetry::log::read(log, |m| {
        if m.topic == CYCLE_TOPIC {
            v.push(CycleFrame::from_bytes(m.data).unwrap());
        }
        Ok(())
    })
    .unwrap();
    v
}

fn summary(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn commands_reach_the_cycle_validated_clamped_acknowledged_and_logged() {
    let _rt = rt_lock();
    let inst = instance();
    let d = dir();
    let (sum, log) = (d.join("cmd.json"), d.join("cmd.mcap"));
    let mut dm = daemon(&inst, 14.0, &sum);
    let mut lg = logger(&inst, &log);
    std::thread::sleep(Duration::from_millis(500));
    let (ok, text) = ctl(&inst, &["stand"]);
    assert!(ok && text.starts_with("accepted"), "{text}");
    // refused before the controller: not a number
    let (ok, text) = ctl(&inst, &["posture", "--height", "nan"]);
    assert!(!ok && text.contains("not a finite number"), "{text}");
    // refused by the controller, with its reason
    let (ok, text) = ctl(&inst, &["walk", "trot", "0.9", "0", "0"]);
    assert!(!ok && text.contains("not allowed while homing"), "walking starts from standing: {text}");
    // a velocity stream beyond the bounds: clamped, then stale → stop
    let (ok, text) = ctl(&inst, &["drive", "0.9", "-0.1", "3.0", "--seconds", "0.4"]);
    assert!(ok, "{text}");
    std::thread::sleep(Duration::from_millis(800));
    // the e-stop wins over a velocity stream running at the same time, and latches; clear leaves it
    let mut stream = quadd(&inst).args(["ctl", "drive", "0.2", "0", "0", "--seconds", "2.5"]).stdout(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let (ok, text) = ctl(&inst, &["estop"]);
    assert!(ok && text.contains("e-stop"), "{text}");
    assert!(wait_with_timeout(&mut stream, 10).success());
    std::thread::sleep(Duration::from_millis(300));
    let (ok, text) = ctl(&inst, &["stand"]);
    assert!(!ok && text.contains("estop"), "stand is refused while e-stopped: {text}");
    let (ok, text) = ctl(&inst, &["clear"]);
    assert!(ok, "{text}");
    signal(&dm, libc::SIGTERM);
    assert!(wait_with_timeout(&mut dm, 30).success());
    // the logger ends by itself when the daemon is gone
    let st = wait_with_timeout(&mut lg, 15);
    assert!(st.success());
    let s = summary(&sum);
    assert!(s["ipc"]["requests"].as_u64().unwrap() >= 6, "{}", s["ipc"]);

    let f = frames(&log);
    assert!(f.len() > 500, "{} frames", f.len());
    let o = quadd(&inst).args(["log", "info", "--json"]).arg(&log).output().unwrap();
    let info: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["dropped_cycles"], 0, "the logger kept up (else the checks below could miss cycles)");
    // every operator command the cycle saw, in order (the inputs of the log)
    let mut cmds: Vec<(u32, u8, [f64; 4], u64)> = Vec::new();
    for fr in &f {
        let c = fr.input.command;
        if cmds.last().is_none_or(|l| l.0 != c.seq) && c.seq != 0 {
            cmds.push((c.seq, c.request, c.values, fr.input.time_ns));
        }
    }
    let kinds: Vec<u8> = cmds.iter().map(|c| c.1).collect();
    // (the readiness probes' `clear`s come first)
    let stand = kinds.iter().position(|&k| k == request::STAND).expect("stand reached the cycle");
    assert!(kinds[..stand].iter().all(|&k| k == request::CLEAR) && kinds[stand + 1] == request::WALK, "{kinds:?}");
    let walks: Vec<_> = cmds.iter().filter(|c| c.1 == request::WALK).collect();
    assert!(walks.len() >= 2, "the stream's samples reached the cycle: {kinds:?}");
    // the refused `walk trot 0.9 0 0` (clamped too) and the stream, all within teleop.max_velocity [0.5, 0.25, 1.0]
    assert_eq!(&walks[0].2[..3], &[0.5, 0.0, 0.0]);
    let stop = cmds.iter().find(|c| c.1 == request::STOP).expect("a stale stream stops walking");
    let first_stream: Vec<_> = walks[1..].iter().filter(|w| w.0 < stop.0).collect();
    assert!(!first_stream.is_empty());
    for w in &first_stream {
        assert_eq!(&w.2[..3], &[0.5, -0.1, 1.0]);
    }
    // after the stream's last sample, a stop within the stream timeout (0.3 s) and a few cycles
    let last_walk = first_stream.last().unwrap();
    let gap = (stop.3 - last_walk.3) as f64 * 1e-9;
    assert!((0.15..0.6).contains(&gap), "stop {gap:.3} s after the last sample (timeout 0.3 s)");
    assert!(kinds.contains(&request::ESTOP) && kinds.last() == Some(&request::CLEAR), "{kinds:?}");
    let states: Vec<&str> = f.iter().map(|fr| state_of(fr.output.record.state).unwrap().name()).collect();
    assert!(states.contains(&"estop") && states.last() == Some(&"idle"), "e-stop latched, then cleared to idle");
    // from the cycle the e-stop reached until the clear: e-stopped, whatever the stream sent meanwhile
    let estop_seq = cmds.iter().find(|c| c.1 == request::ESTOP).unwrap().0;
    let clear_seq = cmds.last().unwrap().0;
    let first = f.iter().position(|fr| fr.input.command.seq == estop_seq).expect("the e-stop reached the cycle");
    let during: Vec<&CycleFrame> = f[first + 1..].iter().filter(|fr| fr.input.command.seq < clear_seq).collect();
    assert!(!during.is_empty() && during.iter().all(|fr| state_of(fr.output.record.state).unwrap().name() == "estop"), "latched while the stream ran");
    // the stream went on after the e-stop, held off at the daemon: none of its samples reached the cycle
    assert!(!cmds.iter().any(|c| c.0 > estop_seq && c.1 == request::WALK), "{kinds:?}");
    assert!(s["ipc"]["drive_ignored"].as_u64().unwrap() > 0, "its samples were counted as dropped: {}", s["ipc"]);
}

#[test]
fn a_stopped_subscriber_never_blocks_the_loop_and_counts_what_it_missed() {
    let _rt = rt_lock();
    let inst = instance();
    let d = dir();
    let (sum, log) = (d.join("stop.json"), d.join("stop.mcap"));
    let mut dm = daemon(&inst, 8.0, &sum);
    let lg = logger(&inst, &log);
    std::thread::sleep(Duration::from_millis(800));
    // the logger frozen for 3.5 s: its buffer (1024 frames) overflows
    signal(&lg, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(3500));
    signal(&lg, libc::SIGCONT);
    assert!(wait_with_timeout(&mut dm, 30).success());
    let out = lg.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let s = summary(&sum);
    assert_eq!(s["ipc"]["publish_failures"], 0, "{}", s["ipc"]);
    assert_eq!(s["ipc"]["published"], s["loop"]["cycles"], "every cycle published");
    assert!(s["faults"].as_array().unwrap().is_empty(), "the loop kept its period: {}", s["faults"]);
    // the logger says how many it missed, and the log's gap shows the same
    let missed: u64 = text.split(", ").find_map(|p| p.strip_suffix(" missed (the subscriber fell behind)")).and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("{text}"));
    assert!(missed > 200, "{text}");
    let o = quadd(&inst).args(["log", "info", "--json"]).arg(&log).output().unwrap();
    let info: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["dropped_cycles"].as_u64(), Some(missed), "{}", info["gaps"]);
}

#[test]
fn logger_killed_with_sigkill_loses_at_most_100_ms() {
    let _rt = rt_lock();
    let inst = instance();
    let d = dir();
    let (sum, log) = (d.join("kill.json"), d.join("kill.mcap"));
    let mut dm = daemon(&inst, 6.0, &sum);
    let mut lg = logger(&inst, &log);
    std::thread::sleep(Duration::from_millis(2500));
    let killed_at = monotonic_ns();
    signal(&lg, libc::SIGKILL);
    let _ = lg.wait();
    let f = frames(&log);
    let last = f.last().expect("frames before the kill").input.time_ns;
    let lost_s = killed_at.saturating_sub(last) as f64 * 1e-9;
    assert!(lost_s <= 0.1, "the log ends {lost_s:.3} s before the kill");
    let (ok, v) = {
        let o = quadd(&inst).args(["log", "info", "--json"]).arg(&log).output().unwrap();
        (o.status.success(), serde_json::from_slice::<Value>(&o.stdout).unwrap())
    };
    assert!(!ok && v["complete"] == false && v["damage"].as_str().unwrap().starts_with("at byte"), "{v}");
    assert_eq!(v["dropped_cycles"], 0);
    assert!(wait_with_timeout(&mut dm, 30).success());
}

#[test]
fn a_daemon_killed_with_sigkill_does_not_block_the_next_start() {
    let _rt = rt_lock();
    let inst = instance();
    let d = dir();
    let mut first = daemon(&inst, 30.0, &d.join("k1.json"));
    signal(&first, libc::SIGKILL);
    let _ = first.wait();
    // same instance again: the dead node's publisher and server are cleaned up
    let sum = d.join("k2.json");
    let mut second = daemon(&inst, 8.0, &sum);
    let log = d.join("k2.mcap");
    let mut lg = logger(&inst, &log);
    // and `quadd top --once --json` reads its live state
    let o = quadd(&inst).args(["top", "--once", "--json"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let top: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(top["instance"], inst.as_str());
    assert_eq!(top["state"], "idle");
    assert!(top["cycle"].as_u64().unwrap() > 0);
    assert_eq!(top["servos"].as_array().unwrap().len(), 12);
    assert!(top["servos"][0]["position_rad"].is_f64() && top["loop"]["period_us"] == 2500.0, "{top}");
    assert!(wait_with_timeout(&mut second, 30).success());
    assert!(wait_with_timeout(&mut lg, 15).success());
    let s = summary(&sum);
    assert_eq!(s["ipc"]["available"], true, "{}", s["ipc"]);
    assert!(s["ipc"]["published"].as_u64().unwrap() > 100);
    assert!(!frames(&log).is_empty());
}

#[test]
fn ctl_without_a_daemon_says_so() {
    let (ok, text) = ctl(&instance(), &["stand"]);
    assert!(!ok && text.contains("no quadd instance"), "{text}");
    let (ok, text) = ctl("bad/name", &["stand"]);
    assert!(!ok && text.contains("--instance"), "{text}");
}

/// The daemon's state as `quadd top --once --json` reads it.
fn state(inst: &str) -> String {
    let o = quadd(inst).args(["top", "--once", "--json"]).output().unwrap();
    let top: Value = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
    top["state"].as_str().unwrap_or("?").to_string()
}

/// Polls the state until it is `want` (true) or `within` passes (false).
fn state_becomes(inst: &str, want: &str, within: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if state(inst) == want {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

#[test]
fn item3_a_walk_from_a_client_that_dies_expires_and_the_robot_stands() {
    let _rt = rt_lock();
    let inst = instance();
    let sum = dir().join("expire.json");
    let mut dm = daemon(&inst, 40.0, &sum);
    let (ok, text) = ctl(&inst, &["stand"]);
    assert!(ok, "{text}");
    assert!(state_becomes(&inst, "standing", Duration::from_secs(15)), "stood: {}", state(&inst));
    // a walk whose client is killed (a dropped SSH link): the walk expires, the robot stands
    let mut walk = quadd(&inst).args(["ctl", "walk", "trot", "0.15", "0", "0"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let walking = state_becomes(&inst, "walking", Duration::from_secs(3));
    std::thread::sleep(Duration::from_millis(1500));
    let still = state(&inst);
    signal(&walk, libc::SIGKILL);
    let _ = walk.wait();
    let stood = state_becomes(&inst, "standing", Duration::from_secs(5));
    // `--for`: the walk ends with the command
    let (ok2, text2) = ctl(&inst, &["walk", "trot", "0.1", "0", "0", "--for", "1.0"]);
    let stood_again = state_becomes(&inst, "standing", Duration::from_secs(5));
    // another operator's `stop` while a walk still streams: it stops, and the stream cannot undo it
    let mut walk2 = quadd(&inst).args(["ctl", "walk", "trot", "0.15", "0", "0"]).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let walking2 = state_becomes(&inst, "walking", Duration::from_secs(3));
    let (ok3, _) = ctl(&inst, &["stop"]);
    let stopped_by_other = state_becomes(&inst, "standing", Duration::from_secs(5));
    std::thread::sleep(Duration::from_millis(1000));
    let stays = state(&inst);
    signal(&walk2, libc::SIGKILL);
    let _ = walk2.wait();
    signal(&dm, libc::SIGTERM);
    assert!(wait_with_timeout(&mut dm, 40).success());
    assert!(walking && still == "walking", "it walked while the client lived: {still}");
    assert!(stood, "the client's death stopped the walk: {}", summary(&sum)["transitions"]);
    assert!(ok2 && text2.contains("the daemon stops walking"), "{text2}");
    assert!(stood_again, "a walk `--for 1.0` ended with the command");
    assert!(walking2 && ok3 && stopped_by_other, "another operator's stop stopped a streamed walk");
    assert_eq!(stays, "standing", "the stream, still running, did not walk it again");
    let s = summary(&sum);
    assert!(s["faults"].as_array().unwrap().is_empty(), "{}", s["faults"]);
    assert_eq!(s["final_state"], "idle", "SIGTERM sat it down");
}

#[test]
fn item10_a_log_never_overwrites_and_a_recording_directory_keeps_within_its_cap() {
    let _rt = rt_lock();
    let inst = instance();
    let d = dir().join("recordings");
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    // a file named explicitly that exists: refused, and left as it was
    let existing = dir().join("crash.mcap");
    std::fs::write(&existing, b"the log of the crash").unwrap();
    let sum = dir().join("keep.json");
    let mut dm = daemon(&inst, 12.0, &sum);
    let o = quadd(&inst).args(["log", "--out"]).arg(&existing).args(["--duration", "1"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("already exists") && err.contains("never overwritten"), "{err}");
    assert_eq!(std::fs::read(&existing).unwrap(), b"the log of the crash");
    let sc = dir().join("short.toml");
    std::fs::write(&sc, "duration = 0.5\n").unwrap();
    let o = quadd(&inst).args(["run", "--sim", "--lockstep", "--quiet", "--scenario"]).arg(&sc).arg("--log").arg(&existing).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("already exists"), "quadd run --log: {err}");
    assert_eq!(std::fs::read(&existing).unwrap(), b"the log of the crash");
    // the service's way: a directory, a new file per start (three restarts), the oldest deleted to keep two
    for _ in 0..3 {
        let o = quadd(&inst).args(["log", "--dir"]).arg(&d).args(["--keep-files", "2", "--duration", "1"]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    signal(&dm, libc::SIGTERM);
    assert!(wait_with_timeout(&mut dm, 30).success());
    let mut names: Vec<String> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    names.sort();
    assert_eq!(names.len(), 2, "{names:?}");
    for n in &names {
        assert!(n.starts_with("quad-") && n.ends_with(".mcap") && n.len() > "quad-20261224T000000Z-".len(), "{n}");
        let o = quadd(&inst).args(["log", "info", "--json"]).arg(d.join(n)).output().unwrap();
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert!(o.status.success() && v["complete"] == true && v["cycles"].as_u64().unwrap() > 100, "{n}: {v}");
    }
    assert_ne!(names[0], names[1]);
}

#[test]
fn item6_an_operator_logged_in_as_themself_can_e_stop_and_a_stranger_cannot() {
    let _rt = rt_lock();
    let inst = instance();
    // the daemon as its own user (root here), its IPC root private to it, the operators' group `nogroup`
    let root = common::shared_dir("quadd-ipc-item6").join("iceoryx2");
    let sum = dir().join("item6.json");
    let sc = dir().join("item6.toml");
    std::fs::write(&sc, "duration = 20.0\n[[at]]\nt = 0.3\ndo = \"stand\"\n").unwrap();
    let mut dm = quadd(&inst)
        .args(["run", "--sim", "--quiet", "--config"])
        .arg(vm_tolerant_config())
        .arg("--scenario")
        .arg(&sc)
        .arg("--summary-json")
        .arg(&sum)
        .env("QUAD_IPC_ROOT", &root)
        .env("QUAD_OPERATORS_GROUP", "nogroup")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let as_who = |uid: u32, gid: u32, args: &[&str]| -> Option<(bool, String)> {
        let mut c = quadd(&inst);
        c.arg("ctl").args(args).env("QUAD_IPC_ROOT", &root);
        if !common::as_user(&mut c, uid, gid) {
            return None;
        }
        let o = c.output().unwrap();
        Some((o.status.success(), String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr)))
    };
    let standing = state_becomes_at(&inst, &root, "standing", Duration::from_secs(15));
    // someone outside the operators' group: neither iceoryx2 nor the socket
    let stranger = as_who(65533, 65533, &["estop"]);
    let still = state_at_root(&inst, &root);
    // an operator (group nogroup): the e-stop reaches the daemon; other commands point at sudo
    let operator = as_who(common::SPARE_ID, common::SPARE_ID, &["estop"]);
    let stopped = state_becomes_at(&inst, &root, "estop", Duration::from_secs(3));
    let stand = as_who(common::SPARE_ID, common::SPARE_ID, &["stand"]);
    signal(&dm, libc::SIGTERM);
    assert!(wait_with_timeout(&mut dm, 40).success());
    let Some(operator) = operator else {
        return quad_can::test_support::skip("telemetry_ipc::item6… (a second user)", "the tests do not run as root: no user to switch to", false);
    };
    assert!(standing, "stood up");
    let stranger = stranger.unwrap();
    assert!(!stranger.0 && stranger.1.contains("Permission denied"), "a stranger is refused: {}", stranger.1);
    assert_eq!(still, "standing", "and nothing happened");
    assert!(operator.0 && operator.1.contains("accepted: e-stop"), "{}", operator.1);
    assert!(stopped, "e-stopped: {}", summary(&sum)["transitions"]);
    let stand = stand.unwrap();
    assert!(!stand.0 && stand.1.contains("sudo -u quad"), "{}", stand.1);
    assert_eq!(summary(&sum)["final_state"], "estop");
}

fn state_at_root(inst: &str, root: &Path) -> String {
    let o = quadd(inst).args(["top", "--once", "--json"]).env("QUAD_IPC_ROOT", root).output().unwrap();
    let top: Value = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
    top["state"].as_str().unwrap_or("?").to_string()
}

fn state_becomes_at(inst: &str, root: &Path, want: &str, within: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if state_at_root(inst, root) == want {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}
