//! Both builds of quadd: the default one, with the simulator, and the robot's
//! (`--no-default-features`), which leaves quad-sim and rapier out. The robot's
//! build refuses, with an error that says why and what to do, everything that
//! needs the simulator, and keeps the hardware paths (`scripts/test.sh` tests
//! it with `cargo test -p quadd --no-default-features --test robot_build`).

use std::process::Command;

fn quadd(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[cfg(not(feature = "sim"))]
#[test]
fn the_robot_build_refuses_the_simulator_and_says_what_to_do() {
    for args in [&["run"][..], &["run", "--lockstep"], &["run", "--sim", "--quiet"]] {
        let (ok, out, err) = quadd(args);
        assert!(!ok, "{args:?}: {out}");
        assert!(err.contains("built without the simulator") && err.contains("--pi3hat") && err.contains("--socketcan"), "{args:?}: {err}");
    }
    // no simulator subcommand at all
    let (ok, _, err) = quadd(&["sim", "serve", "--seconds", "1"]);
    assert!(!ok && err.contains("unrecognized subcommand 'sim'"), "{err}");
    let (_, out, _) = quadd(&["--help"]);
    assert!(!out.contains("The simulated robot"), "{out}");
}

#[cfg(not(feature = "sim"))]
#[test]
fn the_robot_build_keeps_the_hardware_paths() {
    // the pi3hat path goes as far as the device (this machine has none), never to the simulator
    let (ok, _, err) = quadd(&["run", "--pi3hat", "--quiet"]);
    assert!(!ok && err.contains("spidev") && !err.contains("simulator"), "{err}");
    let (ok, _, err) = quadd(&["run", "--socketcan", "nosuchcan0,nosuchcan1,nosuchcan2,nosuchcan3", "--quiet"]);
    assert!(!ok && err.contains("nosuchcan0") && !err.contains("simulator"), "{err}");
    // the tools that need no simulator work
    let (ok, out, err) = quadd(&["model", "fk", "--leg", "1", "--q", "0,0.5,1.2", "--json"]);
    assert!(ok, "{err}");
    assert!(out.contains("foot_chassis_frame_m"), "{out}");
    let (ok, out, err) = quadd(&["bus", "plan", "--json"]);
    assert!(ok && out.contains("max_rate_hz"), "{out}\n{err}");
}

#[cfg(feature = "sim")]
#[test]
fn the_default_build_has_the_simulator() {
    let (ok, out, err) = quadd(&["run", "--help"]);
    assert!(ok && out.contains("--lockstep") && out.contains("--sim"), "{out}\n{err}");
    let (ok, out, err) = quadd(&["sim", "serve", "--help"]);
    assert!(ok && out.contains("--on-stand"), "{out}\n{err}");
}
