//! Every subcommand with hostile values — NaN, ±inf, 1e308, negatives, empty
//! strings, wrong counts, huge files, truncated and non-XML URDFs: no panic, no
//! hang (each run is killed after a bound), exit status 1 (could not run) or 2
//! (usage), and a message that names the argument or the file.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BOUND: Duration = Duration::from_secs(30);

fn dir() -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-hostile-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs quadd; returns (exit code, stderr), failing on a hang or a panic.
fn quadd(args: &[&str]) -> (i32, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).args(args).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > BOUND {
            let _ = child.kill();
            panic!("quadd {args:?} hung (killed after {BOUND:?})");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(!err.contains("panicked"), "quadd {args:?} panicked:\n{err}");
    (status.code().unwrap_or(-1), err)
}

/// Each case: the arguments, the exit status, a word the message must contain.
fn check(cases: &[(Vec<String>, i32, &str)]) {
    for (args, code, word) in cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let (c, err) = quadd(&a);
        assert_eq!(c, *code, "quadd {a:?}: exit {c}, expected {code}\n{err}");
        assert!(err.contains(word), "quadd {a:?}: the message does not name `{word}`:\n{err}");
    }
}

fn v(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

#[test]
fn model_tools() {
    let mut cases = Vec::new();
    for bad in ["nan,0,0", "inf,0,0", "-inf,0,0", "0,,0", "", "1,2", "1,2,3,4", "x,0,0"] {
        cases.push((v(&["model", "fk", "--leg", "1", "--q", bad]), 2, "--q"));
        cases.push((v(&["model", "jacobian", "--leg", "2", "--q", bad]), 2, "--q"));
        cases.push((v(&["model", "ik", "--leg", "3", "--foot", bad]), 2, "--foot"));
    }
    for leg in ["-1", "0", "5", "300", "", "one"] {
        cases.push((v(&["model", "fk", "--leg", leg, "--q", "0,0,0.7"]), 2, "--leg"));
    }
    cases.push((v(&["model", "fk", "--leg", "-1", "--q", "0,0,0.7"]), 2, "out of range"));
    cases.push((v(&["model", "fk", "--leg", "1", "--q", "1e308,0,0.7"]), 1, "shoulder"));
    cases.push((v(&["model", "fk", "--leg", "1", "--q", "-5,0,0.7"]), 1, "limits"));
    cases.push((v(&["model", "jacobian", "--leg", "1", "--q", "0,0,1e308"]), 1, "lower"));
    cases.push((v(&["model", "ik", "--leg", "1", "--foot", "1e308,0,0"]), 1, "--foot"));
    cases.push((v(&["model", "ik", "--leg", "1", "--foot", "0,0,-5"]), 1, "unreachable"));
    let id = |q: &str, qd: &str, qdd: &str| v(&["model", "id", "--leg", "1", "--q", q, "--qd", qd, "--qdd", qdd]);
    cases.push((id("0.3,-0.4,1.2", "1e300,0,0", "0,0,0"), 1, "--qd"));
    cases.push((id("0.3,-0.4,1.2", "0,0,0", "1e308,0,0"), 1, "--qdd"));
    cases.push((id("0.3,-0.4,1.2", "0,0,nan", "0,0,0"), 2, "--qd"));
    cases.push((id("0.3,-0.4", "0,0,0", "0,0,0"), 1, "--q"));
    cases.push((id("1e308,-0.4,1.2", "0,0,0", "0,0,0"), 1, "--q"));
    let mut ff = id("0.3,-0.4,1.2", "0,0,0", "0,0,0");
    ff.extend(v(&["--foot-force", "0,0,1e308"]));
    cases.push((ff, 1, "--foot-force"));
    let feet = "0.3,-0.2,-0.3;0.3,0.2,-0.3;-0.3,-0.2,-0.3;-0.3,0.2,-0.3";
    cases.push((v(&["model", "stability", "--feet", "1e308,0,0;0,1,0;-1,0,0;0,-1,0"]), 1, "--feet"));
    cases.push((v(&["model", "stability", "--feet", "nan,0,0;0,1,0;-1,0,0;0,-1,0"]), 1, "--feet"));
    cases.push((v(&["model", "stability", "--feet", ""]), 1, "--feet"));
    cases.push((v(&["model", "stability", "--feet", "0,0,0;0,0,0"]), 1, "--feet"));
    cases.push((v(&["model", "stability", "--feet", feet, "--contacts", "2,1,1,1"]), 1, "--contacts"));
    cases.push((v(&["model", "stability", "--feet", feet, "--contacts", ""]), 1, "--contacts"));
    cases.push((v(&["model", "stability", "--feet", feet, "--com", "0,0,1e308"]), 1, "--com"));
    cases.push((v(&["model", "stability", "--feet", feet, "--wrench", "0,0,0,0,0,-1e308"]), 1, "--wrench"));
    cases.push((v(&["model", "stability", "--feet", feet, "--wrench", "0,0,0"]), 1, "--wrench"));
    check(&cases);
}

#[test]
fn files_truncated_foreign_missing_or_huge() {
    let d = dir();
    let urdf = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/quad_v2.urdf")).unwrap();
    let files = [
        ("truncated.urdf", urdf[..urdf.len() / 2].to_string()),
        ("empty.urdf", String::new()),
        ("text.urdf", "this is not XML\n".to_string()),
        ("json.urdf", "{\"robot\": 1}".to_string()),
        ("huge.urdf", " ".repeat(17 << 20)),
        ("huge.toml", "#".repeat(2 << 20)),
        ("bad.toml", "urdf = 3\n[control\n".to_string()),
    ];
    for (name, text) in &files {
        std::fs::write(d.join(name), text).unwrap();
    }
    let p = |n: &str| d.join(n).display().to_string();
    let mut cases = Vec::new();
    for name in ["truncated.urdf", "empty.urdf", "text.urdf", "json.urdf", "huge.urdf", "missing.urdf"] {
        cases.push((v(&["model", "id", "--urdf", &p(name), "--chain", "base:tip", "--q", "0", "--qd", "0", "--qdd", "0"]), 1, name));
    }
    for name in ["huge.toml", "bad.toml", "missing.toml", "text.urdf"] {
        cases.push((v(&["model", "--config", &p(name), "fk", "--leg", "1", "--q", "0,0,0.7"]), 1, name));
        cases.push((v(&["bus", "--config", &p(name), "plan"]), 1, name));
        cases.push((v(&["run", "--config", &p(name), "--lockstep"]), 1, name));
    }
    // a configuration naming a broken URDF: the URDF's file is named
    let cfg = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/quad_v2.toml")).unwrap();
    std::fs::write(d.join("cfg.toml"), cfg.replace("urdf = \"quad_v2.urdf\"", "urdf = \"truncated.urdf\"")).unwrap();
    cases.push((v(&["model", "--config", &p("cfg.toml"), "fk", "--leg", "1", "--q", "0,0,0.7"]), 1, "truncated.urdf"));
    cases.push((v(&["run", "--config", &p("cfg.toml"), "--lockstep"]), 1, "truncated.urdf"));
    check(&cases);
}

#[test]
fn bus_sim_and_run() {
    let d = dir();
    let mut cases = Vec::new();
    for rate in ["nan", "-5", "0", "1e308", "inf", "20000"] {
        cases.push((v(&["bus", "plan", "--rate", rate]), 1, "--rate"));
    }
    cases.push((v(&["bus", "plan", "--rate", ""]), 2, "--rate"));
    for t in ["1e16", "1e9", "-1", "nan"] {
        cases.push((v(&["bus", "plan", "--turnaround-us", t]), 1, "--turnaround-us"));
    }
    for s in ["nan", "-1", "1e30", "0", "inf"] {
        cases.push((v(&["sim", "serve", "--seconds", s]), 1, "--seconds"));
    }
    cases.push((v(&["sim", "serve", "--seconds", "soon"]), 2, "--seconds"));
    let scen = |name: &str, text: &str| {
        std::fs::write(d.join(name), text).unwrap();
        d.join(name).display().to_string()
    };
    for (name, text, word) in [
        ("nan.toml", "duration = nan\n", "duration"),
        ("neg.toml", "duration = -3.0\n", "duration"),
        ("huge.toml", &"#".repeat(2 << 20), "too large"),
        ("push.toml", "duration = 2.0\n[[at]]\nt = 1.0\npush = { force = [0.0, inf, 0.0], seconds = 0.2 }\n", "push.force"),
        ("posture.toml", "duration = 2.0\n[[at]]\nt = 1.0\ndo = \"posture\"\nheight = nan\n", "height"),
        ("fault.toml", "duration = 2.0\n[[at]]\nt = 1.0\nfault = { servo = 200, kind = \"silent\" }\n", "fault"),
        ("time.toml", "duration = 2.0\n[[at]]\nt = -1.0\ndo = \"stand\"\n", "`t`"),
    ] {
        cases.push((v(&["run", "--lockstep", "--scenario", &scen(name, text)]), 1, word));
    }
    cases.push((v(&["run", "--scenario"]), 2, "--scenario"));
    // the real-time run and the hardware tools
    cases.push((v(&["run", "--sim", "--scenario", &scen("rt_nan.toml", "duration = nan\n")]), 1, "duration"));
    cases.push((v(&["run", "--sim", "--rate", "1e9"]), 1, "--rate"));
    cases.push((v(&["run", "--sim", "--rate", "nan"]), 1, "--rate"));
    cases.push((v(&["run", "--sim", "--rate", "5000"]), 1, "Hz"));
    // no scenario on hardware: it would wait for IPC commands, but the device is checked first
    cases.push((v(&["run", "--fdcanusb", "/nonexistent/a"]), 1, "--fdcanusb"));
    cases.push((v(&["run", "--fdcanusb", "/nonexistent/a", "--scenario", &scen("hw.toml", "duration = 2.0\n")]), 1, "--fdcanusb"));
    cases.push((v(&["run", "--socketcan", "can0", "--lockstep"]), 2, "--lockstep"));
    cases.push((v(&["run", "--rt-priority", "0"]), 2, "--rt-priority"));
    cases.push((v(&["servos", "provision"]), 2, "--socketcan"));
    cases.push((v(&["servos", "provision", "--fdcanusb", "/nonexistent/a"]), 1, "--fdcanusb"));
    cases.push((v(&["servos", "provision", "--fdcanusb", "/nonexistent/a,/nonexistent/b,/nonexistent/c,/nonexistent/d"]), 1, "/nonexistent/a"));
    cases.push((v(&["servos", "--config", &scen("huge_cfg.toml", &"#".repeat(2 << 20)), "provision", "--fdcanusb", "a,b,c,d"]), 1, "huge_cfg.toml"));
    cases.push((v(&["run", "--lockstep", "--scenario", &d.join("missing.toml").display().to_string()]), 1, "missing.toml"));
    check(&cases);
}

#[test]
fn a_run_from_elsewhere_uses_the_built_in_copy_and_says_so() {
    let d = dir();
    let out = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(&d).env_remove("QUAD_CONFIG").args(["model", "fk", "--leg", "1", "--q", "0,0,0.7", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("built into this binary"), "{}", String::from_utf8_lossy(&out.stderr));
    // stdout stays the result alone
    serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("JSON on stdout");
    // the bus planner speaks for the real robot: never the built-in copy, and it says where it looked
    let out = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(&d).env_remove("QUAD_CONFIG").args(["bus", "plan"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("QUAD_CONFIG") && err.contains("/etc/quad/quad_v2.toml") && err.contains("config/quad_v2.toml"), "{err}");
    // QUAD_CONFIG is used, and named
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/quad_v2.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(&d).env("QUAD_CONFIG", cfg).args(["bus", "plan"]).output().unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("from QUAD_CONFIG"));
}
