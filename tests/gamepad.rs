//! The operator's gamepad, end to end: recorded evdev sessions (evtest's
//! format, `tests/fixtures/gamepad/make.py`) played into `quadd run` against
//! the simulator — in lockstep, scored by the simulator's truth and by the
//! cycle's own inputs read back from the log — and in real time beside an
//! IPC velocity stream, where the arbitration rule (ipc.rs) decides.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use quad_telemetry::CycleFrame;
use quad_telemetry::frame::{request, state_of};
use quad_telemetry::log::CYCLE_TOPIC;
use serde_json::Value;

#[path = "common/rt.rs"]
mod common;
use common::{ROOT, instance, rt_lock, vm_tolerant_config};

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-pad-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn fixture(name: &str) -> PathBuf {
    Path::new(ROOT).join("tests/fixtures/gamepad").join(name)
}

fn quadd(inst: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadd"));
    c.current_dir(ROOT).env("QUAD_INSTANCE", inst);
    c
}

fn scenario(name: &str, seconds: f64) -> PathBuf {
    let p = dir().join(name);
    std::fs::write(&p, format!("duration = {seconds}\n")).unwrap();
    p
}

/// `quadd run --lockstep` with a gamepad recording and nothing else; its summary and log.
fn lockstep(recording: &str, seconds: f64) -> (Value, Vec<CycleFrame>) {
    let name = recording.trim_end_matches(".evtest");
    let (sum, log) = (dir().join(format!("{name}.json")), dir().join(format!("{name}.mcap")));
    let o = quadd(&instance())
        .args(["run", "--sim", "--lockstep", "--quiet", "--gamepad-replay"])
        .arg(fixture(recording))
        .arg("--scenario")
        .arg(scenario(&format!("{name}.toml"), seconds))
        .arg("--summary-json")
        .arg(&sum)
        .arg("--log")
        .arg(&log)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (serde_json::from_str(&std::fs::read_to_string(&sum).unwrap()).unwrap(), frames(&log))
}

fn frames(log: &Path) -> Vec<CycleFrame> {
    let mut v = Vec::new();
    quad_telemetry::log::read(log, |m| {
        if m.topic == CYCLE_TOPIC {
            v.push(CycleFrame::from_bytes(m.data).map_err(|e| e.to_string())?);
        }
        Ok(())
    })
    .unwrap();
    v
}

/// Each operator command as the cycle first saw it: (seq, kind, values, time from the first frame, s).
fn commands(f: &[CycleFrame]) -> Vec<(u32, u8, [f64; 4], f64)> {
    let t0 = f[0].input.time_ns;
    let mut out: Vec<(u32, u8, [f64; 4], f64)> = Vec::new();
    for fr in f {
        let c = fr.input.command;
        if c.seq != 0 && out.last().is_none_or(|l| l.0 != c.seq) {
            out.push((c.seq, c.request, c.values, (fr.input.time_ns - t0) as f64 * 1e-9));
        }
    }
    out
}

fn state_at(f: &[CycleFrame], t: f64) -> &'static str {
    let t0 = f[0].input.time_ns;
    let fr = f.iter().find(|fr| (fr.input.time_ns - t0) as f64 * 1e-9 >= t).unwrap_or(f.last().unwrap());
    state_of(fr.output.record.state).unwrap().name()
}

#[test]
fn a_recorded_session_stands_the_robot_up_and_its_right_stick_raises_the_body() {
    let (v, _) = lockstep("stand_raise.evtest", 8.0);
    let to: Vec<&str> = v["transitions"].as_array().unwrap().iter().map(|t| t["to"].as_str().unwrap()).collect();
    assert_eq!(to, ["homing", "folded", "standing_up", "standing"], "{v}");
    assert_eq!((v["fell"].as_bool(), v["limits_violated"].as_u64()), (Some(false), Some(0)));
    assert_eq!(v["gamepad"]["found"], 1);
    // START, then 0.6 s of full right stick up at 0.05 m/s: 3 cm higher, by the simulator's truth
    let z = v["segments"][0]["truth_end"][2].as_f64().unwrap();
    assert!((z - 0.28).abs() < 0.01, "chassis at {z} m (stands at 0.25 m)");
}

#[test]
fn the_deadman_its_release_and_the_device_lost_stop_walking_and_keep_standing() {
    let (v, f) = lockstep("deadman_session.evtest", 15.5);
    let cmds = commands(&f);
    let kinds: Vec<u8> = cmds.iter().map(|c| c.1).collect();
    let mut runs = kinds.clone();
    runs.dedup();
    use request::*;
    // (the deadman pressed again for the clear sends the stick's walk, refused while e-stopped,
    // and its release a stop, refused while idle)
    assert_eq!(runs, [STAND, WALK, STOP, WALK, STOP, ESTOP, WALK, CLEAR, STOP, HOME, SIT], "{kinds:?}");
    let at = |k: u8, n: usize| cmds.iter().filter(|c| c.1 == k).nth(n).unwrap();
    // the sticks alone (4.8 s) did nothing: the first walk is the deadman's press, full forward
    let w = at(WALK, 0);
    assert!((w.3 - 5.0).abs() < 0.01 && w.2[..3] == [0.5, 0.0, 0.0], "{w:?}");
    // half left while held: vy = 0.25 m/s × (0.5 − 0.08) / 0.92
    let last_first_walk = cmds.iter().rfind(|c| c.1 == WALK && c.3 < 6.0).unwrap();
    assert!((last_first_walk.2[1] - 0.25 * 0.42 / 0.92).abs() < 1e-3, "{last_first_walk:?}");
    // released at 6.0 s and unplugged at 7.0 s: a stop each
    assert!((at(STOP, 0).3 - 6.0).abs() < 0.01 && (at(STOP, 1).3 - 7.0).abs() < 0.01, "{cmds:?}");
    // found again at 7.5 s with the sticks moving but the deadman not pressed again: no walk
    assert!(!cmds.iter().any(|c| c.1 == WALK && c.3 > 7.0 && c.3 < 8.8), "{cmds:?}");
    // walking while RB is held; after the loss's stop the feet step home and it stands
    assert_eq!(state_at(&f, 5.5), "walking");
    let stood = v["transitions"].as_array().unwrap().iter().find(|t| t["from"] == "walking" && t["to"] == "standing").expect("stood after walking");
    assert!((7.0..8.5).contains(&stood["t"].as_f64().unwrap()), "{stood}");
    assert_eq!(state_at(&f, 8.4), "standing");
    assert!((at(ESTOP, 0).3 - 8.5).abs() < 0.01);
    assert_eq!(state_at(&f, 8.6), "estop");
    assert_eq!(state_at(&f, 9.2), "idle");
    // BACK: home (again: it was homed), folded and held; BACK again: idle
    assert_eq!(state_at(&f, 9.6), "homing");
    assert_eq!(state_at(&f, 13.9), "folded");
    assert_eq!(v["final_state"], "idle");
    assert_eq!((v["gamepad"]["found"].as_u64(), v["gamepad"]["lost"].as_u64()), (Some(2), Some(1)), "{}", v["gamepad"]);
    // upright until the e-stop, whose damping lets the body down (that is what an e-stop does)
    assert!(v["fell_at"].as_f64().is_none_or(|t| t > 8.5), "{}", v["fell_at"]);
}

#[test]
fn gamepad_check_prints_what_a_recording_asks_and_a_bad_one_names_its_line() {
    let o = quadd("x").args(["gamepad", "check", "--json"]).arg(fixture("deadman_session.evtest")).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let reqs: Vec<&str> = v["actions"].as_array().unwrap().iter().map(|a| a["request"].as_str().unwrap()).collect();
    assert_eq!(reqs.first(), Some(&"stand"));
    assert_eq!(reqs.last(), Some(&"sit"));
    assert!(reqs.contains(&"estop") && reqs.contains(&"home"));
    let bad = dir().join("bad.evtest");
    std::fs::write(&bad, "Event: time 1.0, type 1 (EV_KEY), code 315 (BTN_START), value 1\nEvent: time 0.5, type 1 (EV_KEY), code 315 (BTN_START), value 0\n").unwrap();
    for args in [vec!["gamepad", "check"], vec!["run", "--lockstep", "--quiet", "--gamepad-replay"]] {
        let o = quadd("x").args(&args).arg(&bad).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("bad.evtest:2:") && !err.contains("panicked"), "{args:?}: {err}");
    }
    // a live gamepad has no place on the simulated clock
    let o = quadd("x").args(["run", "--lockstep", "--quiet", "--gamepad"]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--gamepad-replay"));
}

#[test]
fn in_real_time_a_gamepad_estop_wins_over_an_ipc_stream_and_its_deadman_takes_the_stream() {
    let _rt = rt_lock();
    let inst = instance();
    let (sum, log) = (dir().join("rt.json"), dir().join("rt.mcap"));
    let daemon = quadd(&inst)
        .args(["run", "--sim", "--quiet", "--config"])
        .arg(vm_tolerant_config())
        .arg("--gamepad-replay")
        .arg(fixture("estop_over_ipc.evtest"))
        .arg("--scenario")
        .arg(scenario("rt.toml", 12.5))
        .arg("--summary-json")
        .arg(&sum)
        .arg("--log")
        .arg(&log)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // its IPC up: a stand answered (the gamepad's START may have come first: both are accepted)
    let t0 = Instant::now();
    loop {
        let o = quadd(&inst).args(["ctl", "stand"]).output().unwrap();
        if o.status.success() {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "the daemon never answered: {}", String::from_utf8_lossy(&o.stderr));
        std::thread::sleep(Duration::from_millis(100));
    }
    // an IPC stream at 0.2 m/s that outlasts the gamepad's e-stop
    let drive = quadd(&inst).args(["ctl", "drive", "0.2", "0", "0", "--seconds", "11.5", "--rate", "50"]).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let o = daemon.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut drive = drive;
    let _ = drive.kill();
    let _ = drive.wait();
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&sum).unwrap()).unwrap();
    assert!(v["ipc"]["drive_ignored"].as_u64().unwrap() > 0, "the held deadman took the stream: {}", v["ipc"]);
    let f = frames(&log);
    let cmds = commands(&f);
    // runs of (kind, vx, from, to): the list is long
    let mut runs: Vec<(u8, f64, f64, f64)> = Vec::new();
    for c in &cmds {
        match runs.last_mut() {
            Some(r) if r.0 == c.1 && r.1 == c.2[0] => r.3 = c.3,
            _ => runs.push((c.1, c.2[0], c.3, c.3)),
        }
    }
    let cmds_text = format!("{runs:.3?}");
    let walks = |lo: f64, hi: f64, vx: f64| cmds.iter().filter(|c| c.1 == request::WALK && c.3 > lo && c.3 < hi && c.2[0] == vx).count();
    // RB held 6–8 s: the gamepad's full-forward 0.5 m/s as it is pressed (its sticks
    // then rest: no new sample), and none of IPC's 0.2 until it is let go
    let pressed = cmds.iter().find(|c| c.1 == request::WALK && c.2[0] == 0.5).expect("the gamepad's walk").3;
    let released = cmds.iter().find(|c| c.1 == request::STOP && c.3 > pressed).expect("the gamepad's stop").3;
    assert!((pressed - 6.0).abs() < 0.1 && (released - 8.0).abs() < 0.1, "{cmds_text}");
    assert!(walks(pressed, released, 0.2) == 0 && walks(0.0, 12.5, 0.5) == 1, "{cmds_text}");
    // released: its stop holds IPC's stream off while that stream goes on (it does
    // not walk the robot again behind the operator's back), through the e-stop too
    assert!(walks(8.1, 12.5, 0.2) == 0, "{cmds_text}");
    // B at 10 s: the e-stop reaches the cycle; it stays e-stopped
    let e = cmds.iter().find(|c| c.1 == request::ESTOP).expect("the gamepad's e-stop reached the cycle");
    assert!((e.3 - 10.0).abs() < 0.1, "{e:?} {cmds_text}");
    let i = f.iter().position(|fr| fr.input.command.seq == e.0).unwrap();
    assert!(f[i..].iter().all(|fr| state_of(fr.output.record.state).unwrap().name() == "estop"));
    assert_eq!(v["final_state"], "estop");
}
