//! `quadd run --sim --lockstep`: scripted runs of the controller on the
//! simulated robot, scored by the simulator's truth (the summary's `truth_*`,
//! `fell`, `min_height_m`, …), which the controller never sees.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

const STAND_HEIGHT_M: f64 = 0.25;

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-run-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn quadd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadd"));
    c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    c
}

/// Runs a scenario (TOML text) and returns its summary.
fn run(name: &str, scenario: &str) -> Value {
    let d = dir();
    let (file, out) = (d.join(format!("{name}.toml")), d.join(format!("{name}.json")));
    std::fs::write(&file, scenario).unwrap();
    let o = quadd().args(["run", "--sim", "--lockstep", "--quiet", "--scenario"]).arg(&file).arg("--summary-json").arg(&out).output().unwrap();
    assert!(o.status.success(), "{name}: {}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["limits_violated"], 0, "{name}: a frame outside the limits reached a servo: {}", v["first_violation"]);
    v
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The segment that starts at `t0`.
fn seg(v: &Value, t0: f64) -> &Value {
    v["segments"].as_array().unwrap().iter().find(|s| (f(&s["t0"]) - t0).abs() < 1e-9).unwrap_or_else(|| panic!("no segment at {t0}"))
}

fn transition_t(v: &Value, to: &str) -> f64 {
    f(&v["transitions"].as_array().unwrap().iter().find(|t| t["to"] == to).unwrap_or_else(|| panic!("never {to}: {}", v["transitions"]))["t"])
}

const STAND: &str = "[[at]]\nt = 0.5\ndo = \"stand\"\n";

#[test]
fn nothing_moves_before_a_command_then_it_homes_and_stands_within_5_s() {
    let v = run("stand", &format!("duration = 8.0\n{STAND}"));
    // before the command: servos only stopped or queried, the robot still
    let quiet = seg(&v, 0.0);
    assert!(f(&v["first_motion_t"]) >= 0.5, "{}", v["first_motion_t"]);
    let (a, b) = (quiet["truth_start"].as_array().unwrap(), quiet["truth_end"].as_array().unwrap());
    for k in 0..6 {
        assert!((f(&a[k]) - f(&b[k])).abs() < 1e-3, "moved before a command: {a:?} → {b:?}");
    }
    // home + stand-up within 5 s, to ±1 cm of the stand height, knees off the ground
    let standing_at = transition_t(&v, "standing");
    assert!(standing_at - 0.5 <= 5.0, "standing after {} s", standing_at - 0.5);
    let s = seg(&v, 0.5);
    assert_eq!(s["state_end"], "standing");
    assert_eq!(s["command"], "accepted");
    assert!((f(&s["truth_end"][2]) - STAND_HEIGHT_M).abs() < 0.01, "height {}", s["truth_end"][2]);
    assert!(f(&s["max_tilt_rad"]) < 0.05, "{}", s["max_tilt_rad"]);
    assert!(f(&s["min_knee_height_m"]) > 0.05, "a knee came near the ground: {}", s["min_knee_height_m"]);
    assert_eq!(f(&s["target_height_m"]), STAND_HEIGHT_M);
    // the estimator (legs + a noisy IMU) against the truth, while standing
    assert!(f(&s["estimate_error"]["height_m"]) < 0.005, "{}", s["estimate_error"]);
    assert!(f(&s["estimate_error"]["velocity_mps"]) < 0.05, "{}", s["estimate_error"]);
    assert_eq!(v["fell"], false);
    assert_eq!(v["final_state"], "standing");
    assert_eq!(v["faults"].as_array().unwrap().len(), 0);
    assert_eq!(v["transitions"].as_array().unwrap().iter().map(|t| t["to"].as_str().unwrap()).collect::<Vec<_>>(), ["homing", "folded", "standing_up", "standing"]);
}

#[test]
fn posture_changes_are_reached_and_a_push_does_not_topple_it() {
    let v = run(
        "posture",
        &format!(
            "duration = 17.0\n{STAND}[[at]]\nt = 6.0\ndo = \"posture\"\nheight = 0.28\n[[at]]\nt = 9.0\ndo = \"posture\"\nheight = 0.23\nroll = 0.08\npitch = -0.08\nyaw = 0.18\n[[at]]\nt = 12.0\ndo = \"posture\"\nheight = 0.25\nroll = 0.0\npitch = 0.0\nyaw = 0.0\n[[at]]\nt = 14.0\npush = {{ force = [0.0, 30.0, 0.0], seconds = 0.2 }}\n"
        ),
    );
    let s = seg(&v, 6.0);
    assert!((f(&s["truth_end"][2]) - 0.28).abs() < 0.01, "{}", s["truth_end"]);
    let s = seg(&v, 9.0);
    let want = [0.23, 0.08, -0.08, 0.18];
    for (k, w) in [2, 3, 4, 5].iter().zip(want) {
        let tol = if *k == 2 { 0.01 } else { 0.02 };
        assert!((f(&s["truth_end"][*k]) - w).abs() < tol, "pose[{k}] = {} for {w}", s["truth_end"][*k]);
    }
    assert!((f(&s["yaw_change_rad"]) - 0.18).abs() < 0.02, "{}", s["yaw_change_rad"]);
    let push = seg(&v, 14.0);
    assert_eq!(push["state_end"], "standing");
    assert!(f(&push["max_tilt_rad"]) < 0.2 && f(&push["min_height_m"]) > 0.2, "{push}");
    assert_eq!(v["fell"], false);
}

#[test]
fn sit_down_returns_to_idle_at_rest() {
    let v = run("sit", &format!("duration = 11.0\n{STAND}[[at]]\nt = 5.5\ndo = \"sit\"\n"));
    let s = seg(&v, 5.5);
    assert_eq!(s["state_end"], "idle");
    assert!(f(&s["truth_end"][2]) < 0.1, "resting again: {}", s["truth_end"]);
    assert!(f(&s["min_knee_height_m"]) > 0.05);
    assert_eq!(v["final_state"], "idle");
    assert_eq!(v["fell"], false, "a commanded sit-down is not a fall");
}

fn fault_run(name: &str, fault: &str, then: &str) -> Value {
    run(name, &format!("duration = 9.0\n{STAND}[[at]]\nt = 6.0\nfault = {fault}\n{then}"))
}

fn first_fault(v: &Value) -> String {
    v["faults"][0]["kind"].as_str().unwrap_or("none").to_string()
}

#[test]
fn a_silent_servo_faults() {
    let v = fault_run("silent", "{ servo = 23, kind = \"silent\" }", "");
    assert_eq!((v["final_state"].as_str().unwrap(), first_fault(&v).as_str()), ("fault", "servo_lost"), "{}", v["faults"]);
    assert!(v["faults"][0]["cause"].as_str().unwrap().contains("servo 23"));
    assert!(f(&v["faults"][0]["t"]) - 6.0 < 0.02, "within three cycles: {}", v["faults"]);
}

#[test]
fn a_servo_fault_faults() {
    let v = fault_run("servofault", "{ servo = 12, kind = \"fault\" }", "");
    assert_eq!((v["final_state"].as_str().unwrap(), first_fault(&v).as_str()), ("fault", "servo_fault"), "{}", v["faults"]);
}

#[test]
fn a_brownout_of_one_servo_faults_at_once() {
    let v = fault_run("brownout", "{ servo = 31, kind = \"brownout\" }", "");
    // one servo's supply low while the others' is not: its own, not the battery's sag (which is filtered)
    assert_eq!((v["final_state"].as_str().unwrap(), first_fault(&v).as_str()), ("fault", "servo_supply"), "{}", v["faults"]);
    assert!(f(&v["faults"][0]["t"]) - 6.0 <= 0.1, "{}", v["faults"]);
}

#[test]
fn a_stuck_joint_faults_when_the_posture_moves_it() {
    let v = fault_run("stuck", "{ servo = 13, kind = \"stuck\" }", "[[at]]\nt = 6.5\ndo = \"posture\"\nheight = 0.30\n");
    assert_eq!((v["final_state"].as_str().unwrap(), first_fault(&v).as_str()), ("fault", "joint_tracking"), "{}", v["faults"]);
}

#[test]
fn one_bus_error_burst_keeps_it_standing_and_a_failed_bus_faults() {
    let v = fault_run("burst", "{ bus = 2, kind = \"error\" }", "");
    assert_eq!(v["final_state"], "standing", "{}", v["faults"]);
    assert!(f(&v["bus_errors"]) >= 1.0);
    assert_eq!(v["fell"], false);
    let v = fault_run("busfail", "{ bus = 2, kind = \"error\", persistent = true }", "");
    assert_eq!((v["final_state"].as_str().unwrap(), first_fault(&v).as_str()), ("fault", "bus_failed"), "{}", v["faults"]);
}

#[test]
fn an_estop_latches_until_clear() {
    let v = run("estop", &format!("duration = 10.0\n{STAND}[[at]]\nt = 6.0\ndo = \"estop\"\n[[at]]\nt = 7.0\ndo = \"stand\"\n[[at]]\nt = 8.0\ndo = \"clear\"\n"));
    assert_eq!(seg(&v, 6.0)["state_end"], "estop");
    let refused = seg(&v, 7.0);
    assert_eq!(refused["state_end"], "estop");
    assert!(refused["command"].as_str().unwrap().starts_with("refused"), "{refused}");
    assert_eq!(seg(&v, 8.0)["state_end"], "idle");
    // damping lets it down; the fall counts (it was standing when the e-stop came)
    assert!(f(&seg(&v, 6.0)["min_height_m"]) < 0.2);
}

#[test]
fn walk_and_posture_are_refused_while_idle() {
    let v = run("refusals", "duration = 1.0\n[[at]]\nt = 0.2\ndo = \"walk\"\nvelocity = [0.2, 0.0, 0.0]\n[[at]]\nt = 0.4\ndo = \"posture\"\nheight = 0.27\n");
    assert!(seg(&v, 0.2)["command"].as_str().unwrap().contains("not allowed while idle"), "{}", seg(&v, 0.2));
    assert!(seg(&v, 0.4)["command"].as_str().unwrap().contains("not allowed while idle"), "{}", seg(&v, 0.4));
    assert_eq!(v["final_state"], "idle");
    assert!(v["first_motion_t"].is_null());
}

#[test]
fn lockstep_runs_are_deterministic() {
    let s = format!("duration = 7.0\n[world]\nseed = 3\nfriction = 0.6\npayload_kg = 2.0\n{STAND}[[at]]\nt = 5.0\npush = {{ force = [10.0, 0.0, 0.0], seconds = 0.1 }}\n");
    let a = run("det_a", &s);
    let b = run("det_b", &s);
    let strip = |mut v: Value| {
        v["scenario"] = Value::Null;
        v
    };
    assert_eq!(strip(a), strip(b));
}

#[test]
fn bad_scenarios_and_usage_fail_with_their_exit_statuses() {
    let d = dir();
    let file = d.join("bad.toml");
    std::fs::write(&file, "duration = 5.0\n[[at]]\nt = 1.0\ndo = \"posture\"\nhieght = 0.3\n").unwrap();
    let o = quadd().args(["run", "--lockstep", "--scenario"]).arg(&file).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("bad.toml") && e.contains("hieght"), "{e}");
    std::fs::write(&file, "duration = 5.0\n[[at]]\nt = 2.0\ndo = \"stand\"\n[[at]]\nt = 1.0\ndo = \"sit\"\n").unwrap();
    let o = quadd().args(["run", "--lockstep", "--scenario"]).arg(&file).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("at[1]") && e.contains("`t`"), "{e}");
    let o = quadd().args(["run", "--lockstep", "--scenario"]).arg(d.join("missing.toml")).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let o = quadd().args(["run", "--no-such-flag"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn the_demo_is_the_default_run() {
    let d = dir();
    let out = d.join("demo.json");
    let o = quadd().args(["run", "--lockstep", "--summary-json"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("idle → homing") && text.contains("standing_up → standing") && text.contains("sitting_down → idle"), "{text}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!((v["final_state"].as_str(), v["fell"].as_bool(), v["limits_violated"].as_u64()), (Some("idle"), Some(false), Some(0)));
}

#[test]
fn on_a_slope_it_stands_level_and_sits_back_down() {
    let v = run("slope", &format!("duration = 13.0\n[world]\nslope_deg = 5.0\n{STAND}[[at]]\nt = 6.0\ndo = \"sit\"\n"));
    let s = seg(&v, 0.5);
    assert_eq!(s["state_end"], "standing");
    // height above the slope; the chassis level in the world (pitch ≈ 0) although the ground is not
    assert!((f(&s["truth_end"][2]) - STAND_HEIGHT_M).abs() < 0.01, "{}", s["truth_end"]);
    assert!(f(&s["truth_end"][4]).abs() < 0.02, "pitch {}", s["truth_end"][4]);
    assert_eq!(seg(&v, 6.0)["state_end"], "idle");
    assert_eq!(v["fell"], false);
}
