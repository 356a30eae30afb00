//! `quadd rt-test` and `quadd doctor` as a user runs them: the measurement's
//! report is complete and consistent (never a timing assertion: this machine's
//! numbers are its own), and the doctor's verdict follows what it finds.

use std::process::Command;

use serde_json::Value;

fn quadd(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn rt_test_reports_every_wake_up_in_its_histogram_and_percentiles_in_order() {
    let (ok, out, err) = quadd(&["rt-test", "--seconds", "0.5", "--rate", "400", "--no-rt", "--json"]);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let t = &v["timing"];
    assert_eq!(t["cycles"], 200);
    let e = &t["period_error"];
    assert_eq!(e["count"], 200);
    let counted: u64 = v["histogram_us"].as_object().unwrap().values().map(|n| n.as_u64().unwrap()).sum();
    assert_eq!(counted, 200, "{}", v["histogram_us"]);
    let p = |k: &str| e[k].as_f64().unwrap();
    assert!(p("p50_us") <= p("p99_us") && p("p99_us") <= p("p999_us") && p("p999_us") <= p("max_us") + 1e-9, "{e}");
    assert!(v["kernel"].as_str().is_some_and(|k| !k.is_empty()) && v["preempt_rt"].is_boolean());
    assert_eq!(v["within_target"], p("p999_us") <= 50.0);
    // bad input is refused, naming the flag
    let (ok, _, err) = quadd(&["rt-test", "--seconds", "-1"]);
    assert!(!ok && err.contains("--seconds"), "{err}");
}

#[test]
fn doctor_fails_on_what_stops_the_robot_and_says_how_to_fix_it() {
    let root = std::env::temp_dir().join(format!("quadd-doctor-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let put = |p: &str, text: &str| {
        let f = root.join(p);
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(f, text).unwrap();
    };
    // a CAN interface left in classic mode: the servos cannot be reached on it
    put("sys/class/net/can0/type", "280");
    put("sys/class/net/can0/mtu", "16");
    let (ok, out, _) = quadd(&["doctor", "--root", root.to_str().unwrap(), "--json"]);
    assert!(!ok, "a failed check fails the command: {out}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let can = v["checks"].as_array().unwrap().iter().find(|c| c["check"] == "CAN").unwrap();
    assert_eq!(can["status"], "fail");
    assert!(can["fix"].as_str().unwrap().contains("ip link set can0 up type can bitrate 1000000 dbitrate 5000000 fd on"), "{can}");
    // set up as the robot needs: nothing fails
    put("sys/class/net/can0/mtu", "72");
    put("ip-details/can0", "3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 72 state UP\n can <FD> state ERROR-ACTIVE\n bitrate 1000000 dbitrate 5000000");
    let (ok, out, err) = quadd(&["doctor", "--root", root.to_str().unwrap()]);
    assert!(ok, "{out}\n{err}");
    assert!(out.contains("ok   CAN") && out.contains("0 problem(s) that stop the robot"), "{out}");
}
