//! What `scripts/deploy.sh` installs on the robot: the systemd units and the
//! udev rule. The units' command lines are ones this quadd accepts (a typo in
//! a flag would only show on the robot), they carry the real-time limits and
//! share iceoryx2's directory, the daemon never restarts into motion, and
//! systemd itself finds nothing wrong with them (`systemd-analyze verify`,
//! where this machine has systemd).

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn unit(name: &str) -> String {
    std::fs::read_to_string(root().join("deploy/systemd").join(name)).unwrap()
}

fn key<'a>(text: &'a str, k: &str) -> Vec<&'a str> {
    text.lines().filter_map(|l| l.strip_prefix(&format!("{k}="))).collect()
}

/// Runs a unit's ExecStart with this build's quadd and the repository's
/// configuration; returns stderr. `edit` adjusts the arguments for this machine.
fn exec_start(text: &str, edit: &dyn Fn(Vec<String>) -> Vec<String>) -> String {
    let line = key(text, "ExecStart")[0];
    let mut args: Vec<String> = line.split_whitespace().skip(1).map(str::to_string).collect();
    for a in args.iter_mut() {
        if a == "/etc/quad/quad_v2.toml" {
            *a = root().join("config/quad_v2.toml").display().to_string();
        }
    }
    let args = edit(args);
    let o = Command::new(env!("CARGO_BIN_EXE_quadd")).args(&args).env("QUAD_IPC_ROOT", std::env::temp_dir().join(format!("quad-deploy-ipc-{}", std::process::id()))).output().unwrap();
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn the_daemon_s_unit_runs_quadd_on_the_pi3hat_with_real_time_limits_and_never_restarts_into_motion() {
    let u = unit("quadd.service");
    assert_eq!(key(&u, "LimitRTPRIO"), ["99"]);
    assert_eq!(key(&u, "LimitMEMLOCK"), ["infinity"]);
    // a crash restarts it, idle: no scenario, no walk on the command line
    assert_eq!(key(&u, "Restart"), ["on-failure"]);
    // a stop waits for the walk's stop and the sit-down (the daemon gives them 15 s) before systemd's SIGKILL
    assert_eq!((key(&u, "KillSignal"), key(&u, "TimeoutStopSec")), (vec!["SIGTERM"], vec!["20"]));
    let cmd = key(&u, "ExecStart")[0];
    assert!(cmd.contains("run --pi3hat") && !cmd.contains("--scenario"), "{cmd}");
    // the command line is one quadd takes: here it stops at the missing pi3hat, not at its flags
    let err = exec_start(&u, &|a| a);
    assert!(!err.contains("Usage:") && err.contains("spidev"), "{err}");
}

#[test]
fn the_logger_s_unit_shares_the_daemon_s_iceoryx2_directory_and_its_command_line_is_quadd_s() {
    let (d, l) = (unit("quadd.service"), unit("quadd-logger.service"));
    let ipc = key(&d, "Environment");
    assert!(ipc.iter().any(|e| e.starts_with("QUAD_IPC_ROOT=/run/quad/")), "{ipc:?}");
    assert_eq!(key(&l, "Environment"), ipc);
    assert_eq!(key(&d, "RuntimeDirectoryPreserve"), ["yes"], "the directory outlives a daemon restart");
    let out = std::env::temp_dir().join(format!("quad-deploy-logs-{}", std::process::id()));
    // never one fixed file a restart would truncate: a directory of recordings under a cap
    let cmd = key(&l, "ExecStart")[0];
    assert!(cmd.contains("--dir /var/lib/quad/logs") && cmd.contains("--keep-mb") && !cmd.contains("--out"), "{cmd}");
    let err = exec_start(&l, &|a| {
        a.into_iter()
            .map(|x| {
                if x == "/var/lib/quad/logs" {
                    out.display().to_string()
                } else if x == "30" {
                    "0.2".into()
                } else {
                    x
                }
            })
            .collect()
    });
    // no daemon here: it says so (after 0.2 s), never a usage error
    assert!(!err.contains("Usage:") && !err.contains("unexpected argument"), "{err}");
}

#[test]
fn systemd_finds_nothing_wrong_with_the_units_and_the_deploy_script_ships_every_file() {
    // the script's plan, printed, names every file it copies, and they exist
    let o = Command::new("bash").arg(root().join("scripts/deploy.sh")).args(["--dry-run", "--no-build", "robot.invalid"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let plan = String::from_utf8_lossy(&o.stdout);
    for f in ["config/quad_v2.toml", "config/quad_v2.urdf", "deploy/systemd/quadd.service", "deploy/systemd/quadd-logger.service", "deploy/udev/99-quad.rules", "deploy/sudoers/quad"] {
        assert!(plan.contains(f) && root().join(f).exists(), "{f}: {plan}");
    }
    assert!(plan.contains("systemctl restart quadd.service"), "{plan}");
    // staged in a fresh private directory, never a fixed path another user could make first
    assert!(plan.contains("mktemp -d") && !plan.contains("/tmp/quad-deploy/"), "{plan}");
    if Command::new("systemd-analyze").arg("--version").output().is_err() {
        eprintln!("note: no systemd-analyze on this machine: the units were checked by the tests above only");
        return;
    }
    let dir = std::env::temp_dir().join(format!("quad-units-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut paths = Vec::new();
    for name in ["quadd.service", "quadd-logger.service"] {
        // (systemd checks that ExecStart's binary exists: this build's stands in for /usr/bin/quadd)
        let text = unit(name).replace("/usr/bin/quadd", env!("CARGO_BIN_EXE_quadd"));
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        paths.push(p);
    }
    let o = Command::new("systemd-analyze").arg("verify").arg("--man=no").args(&paths).current_dir(Path::new(&dir)).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    // (a unit it cannot load, an unknown key or section, a bad value: all say the unit's name)
    assert!(!err.contains("quadd.service") && !err.contains("quadd-logger.service"), "systemd-analyze verify: {err}");
}

#[test]
fn the_deb_s_metadata_names_files_that_exist_and_its_postinst_is_sound_shell() {
    // (scripts/aarch64.sh builds the .deb with cargo-deb and checks what is in it)
    let manifest: toml::Value = toml::from_str(&std::fs::read_to_string(root().join("crates/quadd/Cargo.toml")).unwrap()).unwrap();
    let deb = &manifest["package"]["metadata"]["deb"];
    let crate_dir = root().join("crates/quadd");
    for a in deb["assets"].as_array().unwrap() {
        let src = a[0].as_str().unwrap();
        // the binary is cargo's (target/<triple>/release/quadd when cross-built)
        assert!(src == "target/release/quadd" || crate_dir.join(src).exists(), "asset {src} does not exist");
    }
    for c in deb["conf-files"].as_array().unwrap() {
        let c = c.as_str().unwrap();
        assert!(deb["assets"].as_array().unwrap().iter().any(|a| format!("/{}", a[1].as_str().unwrap()) == c), "conffile {c} is not installed");
    }
    for u in deb["systemd-units"].as_array().unwrap() {
        let name = u["unit-name"].as_str().unwrap();
        assert!(crate_dir.join(u["unit-scripts"].as_str().unwrap()).join(format!("{name}.service")).exists(), "{name}.service");
        // never started by an install, never restarted by an upgrade
        assert_eq!((u["start"].as_bool(), u["restart-after-upgrade"].as_bool(), u["stop-on-upgrade"].as_bool()), (Some(false), Some(false), Some(false)), "{name}");
    }
    let postinst = crate_dir.join(deb["maintainer-scripts"].as_str().unwrap()).join("postinst");
    let text = std::fs::read_to_string(&postinst).unwrap();
    assert_eq!(text.matches("#DEBHELPER#").count(), 1, "cargo-deb replaces every #DEBHELPER#, comments too");
    let o = Command::new("sh").arg("-n").arg(&postinst).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
