//! `quadd servos jog` as a user runs it on the stand, against `quadd sim serve`
//! (the simulated robot behind emulated fdcanusbs, one per bus, whose servos
//! power up knowing their outputs only modulo a rotor turn, as moteus does): a
//! jog of a homed leg moves the joint and back and stops the servo; one before
//! homing moves nothing; a configuration with a wrong direction is caught, on
//! the stand and at rest; bad input is refused before any device is opened.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

use serde_json::Value;

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// `quadd sim serve --per-bus` with these flags (`--on-stand`, `--homed`); its ptys, comma-separated.
fn serve(flags: &[&str]) -> (Child, String) {
    let mut args = vec!["sim", "serve", "--per-bus", "--seconds", "60"];
    args.extend(flags);
    let mut child = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(ROOT).args(&args).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut ptys = Vec::new();
    for _ in 0..4 {
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        ptys.push(line.trim().to_string());
    }
    // keep the pipe drained
    std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
    (child, ptys.join(","))
}

fn quadd(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(ROOT).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

/// The configuration with one leg's `direction` line replaced (the URDF path made absolute).
fn config_with(leg_direction: &str, replacement: &str, name: &str) -> String {
    let text = std::fs::read_to_string(format!("{ROOT}/config/quad_v2.toml")).unwrap();
    assert!(text.contains(leg_direction));
    let text = text.replacen(leg_direction, replacement, 1).replace("urdf = \"quad_v2.urdf\"", &format!("urdf = \"{ROOT}/config/quad_v2.urdf\""));
    assert!(text.contains(&format!("{ROOT}/config/quad_v2.urdf")), "the URDF line moved");
    let path = std::env::temp_dir().join(format!("quadd-jog-{name}-{}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

#[test]
fn a_jog_on_the_stand_moves_the_joint_and_back_and_stops_it() {
    // homed, then lifted onto the stand powered
    let (mut server, ptys) = serve(&["--on-stand", "--homed"]);
    // the limp legs hang where gravity holds no torque: the direction is the operator's to confirm
    let (ok, out, _) = quadd(&["servos", "jog", "--servo", "13", "--hold", "0.4", "--json", "--fdcanusb", &ptys]);
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["direction_check"], "unclear", "{v}");
    assert!(!ok && v["motion_confirmed"] == false && v["ok"] == false && v["stopped"] == true, "not confirmed (no terminal, no --yes): fails: {v}");
    for id in ["13", "22"] {
        let (ok, out, err) = quadd(&["servos", "jog", "--yes", "--servo", id, "--rad", "0.15", "--hold", "0.4", "--json", "--fdcanusb", &ptys]);
        assert!(ok, "servo {id}: {out}\n{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        let jog = v["jog_rad"].as_f64().unwrap();
        assert!((v["moved_rad"].as_f64().unwrap() - jog).abs() < 0.03, "{v}");
        assert!(v["phases"].as_array().unwrap().iter().all(|p| p["reached"] == true), "{v}");
        let back = v["phases"][1]["end_rad"].as_f64().unwrap();
        assert!((back - v["reading_rad"].as_f64().unwrap()).abs() < 0.03, "{v}");
        assert_eq!(v["stopped"], true);
        // the servo's own turns: the configured direction's sign, 1/2π of the joint's
        let dir = v["direction"].as_f64().unwrap();
        assert!((v["moved_servo_rev"].as_f64().unwrap() - dir * v["moved_rad"].as_f64().unwrap() / std::f64::consts::TAU).abs() < 1e-9);
        assert!(["agrees", "unclear"].contains(&v["direction_check"].as_str().unwrap()) && v["motion_confirmed"] == true, "{v}");
        let foot = v["foot_moves_per_plus_m"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap().powi(2)).sum::<f64>().sqrt();
        assert!(foot > 0.005, "a 0.15 rad jog moves the foot: {v}");
    }
    // a knee whose configured direction is wrong reads outside its range: nothing moves
    let flipped = config_with("direction = [1, -1, 1]", "direction = [1, -1, -1]", "knee");
    let (ok, out, err) = quadd(&["servos", "--config", &flipped, "jog", "--yes", "--servo", "13", "--fdcanusb", &ptys]);
    assert!(!ok && err.contains("outside the URDF's range") && err.contains("Nothing was moved"), "{out}\n{err}");
    // a shoulder whose direction is wrong reads in range, and fails, --yes or not: the limp
    // leg hangs against the body (the links collide), and the jog, turning the shoulder the
    // other way than the tool believes, pushes it into the body and stops at the torque cap
    // short of its goal, with no hold to judge (a leg hanging free would instead hold the
    // jogged pose with far less torque than the mirrored pose it reads needs: the gravity
    // check's `disagrees`, pinned in jog.rs's own test)
    let flipped = config_with("direction = [1, -1, 1]", "direction = [-1, -1, 1]", "shoulder-stand");
    let (ok, out, err) = quadd(&["servos", "--config", &flipped, "jog", "--yes", "--servo", "11", "--json", "--fdcanusb", &ptys]);
    assert!(!ok, "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert!(v["phases"][0]["reached"] == false && v["direction_check"] == "unknown" && v["motion_confirmed"] == false && v["stopped"] == true, "{v}");
    server.kill().unwrap();
    let _ = server.wait();
}

#[test]
fn before_homing_a_jog_on_the_stand_moves_nothing() {
    // powered up on the stand: every reading is right only modulo a rotor turn
    let (mut server, ptys) = serve(&["--on-stand"]);
    let (ok, out, err) = quadd(&["servos", "jog", "--yes", "--servo", "12", "--fdcanusb", &ptys]);
    assert!(!ok && err.contains("has not been re-zeroed since it powered up") && err.contains("Nothing was moved"), "{out}\n{err}");
    server.kill().unwrap();
    let _ = server.wait();
}

#[test]
fn at_rest_the_readings_are_checked_against_the_resting_pose_and_nothing_moves() {
    let (mut server, ptys) = serve(&[]);
    // the emulated servos power up off by whole rotor turns (as moteus does): still right,
    // the knees (which rest on their stops, at the end of their range) included
    for id in ["11", "21", "31", "41", "13", "43"] {
        let (ok, out, err) = quadd(&["servos", "jog", "--at-rest", "--servo", id, "--json", "--fdcanusb", &ptys]);
        assert!(ok, "servo {id}: {out}\n{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["at_rest"].as_array().unwrap().len(), 3);
        assert!(v.get("phases").is_none(), "nothing moves at rest: {v}");
    }
    // leg 3's shoulder with the wrong direction
    let flipped = config_with("direction = [-1, -1, 1]", "direction = [1, -1, 1]", "shoulder");
    let (ok, out, err) = quadd(&["servos", "--config", &flipped, "jog", "--at-rest", "--servo", "31", "--fdcanusb", &ptys]);
    assert!(!ok, "{out}\n{err}");
    assert!(out.lines().any(|l| l.contains("shoulder") && l.contains("WRONG")), "{out}");
    server.kill().unwrap();
    let _ = server.wait();
}

#[test]
fn bad_jogs_are_refused_before_any_device_is_opened() {
    let none = "/nonexistent/a,/nonexistent/b,/nonexistent/c,/nonexistent/d";
    for (args, what) in [
        (vec!["--servo", "13", "--rad", "0.5"], "--rad 0.5"),
        (vec!["--servo", "13", "--rad", "NaN"], "--rad NaN"),
        (vec!["--servo", "13", "--max-torque", "100"], "--max-torque 100"),
        (vec!["--servo", "99"], "--servo 99: not in the servo map"),
        (vec!["--servo", "13", "--hold", "0"], "--hold 0"),
    ] {
        let mut a = vec!["servos", "jog", "--fdcanusb", none];
        a.extend(args);
        let (ok, _, err) = quadd(&a);
        assert!(!ok && err.contains(what) && !err.contains("nonexistent"), "{a:?}: {err}");
    }
    // one transport, exactly
    let (ok, _, err) = quadd(&["servos", "jog", "--servo", "13"]);
    assert!(!ok && err.contains("--pi3hat"), "{err}");
}
