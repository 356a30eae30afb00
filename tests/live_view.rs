//! `quadd log --live`: the log's channels served live over foxglove's
//! WebSocket server from the logger process, read by an independent client
//! (`tests/clients/foxglove_live_check.py`: the Foxglove WebSocket protocol
//! through Python's `websockets`) while a daemon runs the simulated robot in
//! real time. Built only with the `live` feature (the test command enables it).

#[path = "common/rt.rs"]
mod common;

#[cfg(not(feature = "live"))]
#[test]
fn the_live_view_serves_the_logs_channels_to_an_independent_client() {
    quad_can::test_support::skip("the_live_view_serves_the_logs_channels_to_an_independent_client", "quadd was built without the `live` feature (cargo test --features quadd/live)", false);
}

#[cfg(feature = "live")]
#[test]
fn the_live_view_serves_the_logs_channels_to_an_independent_client() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    use std::time::{Duration, Instant};

    use common::{ROOT, instance, rt_lock, vm_tolerant_config};
    use serde_json::Value;

    let Ok(python) = std::env::var("QUAD_MOTEUS_PYTHON") else {
        return quad_can::test_support::skip(
            "the_live_view_serves_the_logs_channels_to_an_independent_client",
            "no Python with `websockets` (QUAD_MOTEUS_PYTHON; scripts/test.sh makes the venv)",
            std::env::var_os("QUAD_REQUIRE_MOTEUS").is_some(),
        );
    };
    let _rt = rt_lock();
    let inst = instance();
    let quadd = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_quadd"));
        c.current_dir(ROOT).env("QUAD_INSTANCE", &inst);
        c
    };
    let d = std::env::temp_dir().join(format!("quadd-live-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let sc = d.join("live.toml");
    std::fs::write(&sc, "duration = 9.0\n[[at]]\nt = 0.5\ndo = \"stand\"\n").unwrap();
    let mut daemon = quadd().args(["run", "--sim", "--quiet", "--config"]).arg(vm_tolerant_config()).arg("--scenario").arg(&sc).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    // the live view alone (no file), on a port of its own choosing
    let mut lg = quadd().args(["log", "--live", "127.0.0.1:0"]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let mut err = BufReader::new(lg.stderr.take().unwrap());
    let t0 = Instant::now();
    let url = loop {
        let mut l = String::new();
        assert!(err.read_line(&mut l).unwrap() > 0, "the logger ended before serving");
        if let Some(i) = l.find("ws://") {
            break l[i..].split_whitespace().next().unwrap().to_string();
        }
        assert!(t0.elapsed() < Duration::from_secs(30));
    };
    std::thread::spawn(move || for _ in err.lines() {});
    let o = Command::new(&python).arg(std::path::Path::new(ROOT).join("tests/clients/foxglove_live_check.py")).arg(&url).arg("3").output().unwrap();
    let _ = lg.kill();
    let _ = lg.wait();
    let _ = daemon.wait();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["server"]["name"], "quadd", "{}", v["server"]);
    // every channel of the log, as the log declares it
    let mut topics: Vec<&str> = v["channels"].as_array().unwrap().iter().map(|c| c["topic"].as_str().unwrap()).collect();
    topics.sort();
    let mut want: Vec<&str> = quad_telemetry::log::channel_specs().iter().map(|c| c.topic).collect();
    want.sort();
    assert_eq!(topics, want);
    let js = v["channels"].as_array().unwrap().iter().find(|c| c["topic"] == "/joint_states").unwrap();
    assert_eq!((js["encoding"].as_str(), js["schemaName"].as_str()), (Some("protobuf"), Some("foxglove.JointStates")));
    // the cycle frames whole, at the loop's rate (400 Hz for 3 s, give or take a slow VM)
    let cyc = &v["topics"]["/quad/cycle"];
    let n = cyc["count"].as_u64().unwrap();
    assert!(n > 300, "{n} cycle frames in 3 s");
    assert_eq!(cyc["sizes"], serde_json::json!([std::mem::size_of::<quad_telemetry::CycleFrame>()]));
    assert!(cyc["sample"].as_str().unwrap().starts_with(&hex(b"QCYC")), "{}", cyc["sample"]);
    // stamped in wall-clock time (Foxglove's clock), not the daemon's monotonic one
    let now_ns = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as f64;
    assert!((now_ns - cyc["last_t"].as_f64().unwrap()).abs() < 60e9, "{}", cyc["last_t"]);
    // the view channels, decimated, and the URDF for a viewer that joined late
    assert!(v["topics"]["/joint_states"]["count"].as_u64().unwrap() > 30);
    let tel: Value = serde_json::from_str(v["topics"]["/quad/telemetry"]["sample"].as_str().unwrap()).unwrap();
    assert!(tel["state"].is_string(), "{tel}");
    let desc: Value = serde_json::from_str(v["topics"]["/robot_description"]["sample"].as_str().unwrap()).unwrap();
    assert!(desc["data"].as_str().unwrap().contains("<robot"));
}

#[cfg(feature = "live")]
fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}
