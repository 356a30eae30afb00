//! MCAP logs and replay: a lockstep scenario recorded with `quadd run --log`
//! holds every cycle, reads back with the MCAP project's own Python reader
//! (every CRC checked), replays bit for bit; a log with one input byte changed
//! reports the first divergence; truncated, bit-flipped and foreign files get
//! clear errors naming the offset, never a panic.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use quad_telemetry::CycleFrame;
use quad_telemetry::log::{CONFIG_ATTACHMENT, CYCLE_TOPIC, LogMeta, LogOptions, LogWriter, URDF_ATTACHMENT};
use serde_json::Value;

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// The largest single allocation each thread has asked for since it last reset
/// its mark: what the property test below holds the reader and replay to.
struct PeakAlloc;

thread_local! {
    static PEAK: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the mark is a const thread-local Cell (no allocation, no destructor).
unsafe impl std::alloc::GlobalAlloc for PeakAlloc {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        let _ = PEAK.try_with(|p| p.set(p.get().max(l.size())));
        unsafe { std::alloc::System.alloc(l) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, l: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, l) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, l: std::alloc::Layout, new: usize) -> *mut u8 {
        let _ = PEAK.try_with(|p| p.set(p.get().max(new)));
        unsafe { std::alloc::System.realloc(ptr, l, new) }
    }
}

#[global_allocator]
static ALLOC: PeakAlloc = PeakAlloc;

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("quadd-log-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn quadd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadd"));
    c.current_dir(ROOT);
    c
}

/// Stand, a posture change, a push, sit: one recorded lockstep run shared by the tests.
const SCENARIO: &str = r#"
duration = 11.0
[[at]]
t = 0.5
do = "stand"
[[at]]
t = 5.0
do = "posture"
height = 0.22
pitch = 0.05
[[at]]
t = 6.0
push = { force = [0.0, 30.0, 0.0], seconds = 0.2 }
[[at]]
t = 7.0
do = "sit"
"#;

struct Recorded {
    log: PathBuf,
    summary: Value,
}

fn recorded() -> &'static Recorded {
    static R: OnceLock<Recorded> = OnceLock::new();
    R.get_or_init(|| {
        let d = dir();
        let (sc, log, sum) = (d.join("scenario.toml"), d.join("run.mcap"), d.join("summary.json"));
        std::fs::write(&sc, SCENARIO).unwrap();
        let o = quadd().args(["run", "--sim", "--lockstep", "--quiet", "--scenario"]).arg(&sc).arg("--log").arg(&log).arg("--summary-json").arg(&sum).output().unwrap();
        assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        Recorded { log, summary: serde_json::from_str(&std::fs::read_to_string(&sum).unwrap()).unwrap() }
    })
}

fn json_of(c: &mut Command) -> (bool, Value, String) {
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!err.contains("panicked"), "{err}");
    (o.status.success(), serde_json::from_slice(&o.stdout).unwrap_or(Value::Null), err)
}

#[test]
fn a_lockstep_log_holds_every_cycle_and_says_what_ran() {
    let r = recorded();
    let cycles = r.summary["loop"]["cycles"].as_u64().unwrap();
    assert_eq!(r.summary["log"]["cycles"].as_u64(), Some(cycles), "{}", r.summary["log"]);
    assert_eq!(r.summary["log"]["missed"], 0);
    let (ok, info, err) = json_of(quadd().args(["log", "info", "--json"]).arg(&r.log));
    assert!(ok, "{err}");
    assert_eq!(info["complete"], true);
    assert_eq!(info["cycles"].as_u64(), Some(cycles));
    assert_eq!(info["first_cycle"], 1);
    assert_eq!(info["dropped_cycles"], 0);
    assert_eq!(info["metadata"]["format"], "quad-log");
    assert_eq!(info["metadata"]["source"], "lockstep simulation");
    let names: Vec<&str> = info["attachments"].as_array().unwrap().iter().map(|a| a["name"].as_str().unwrap()).collect();
    assert!(names.contains(&CONFIG_ATTACHMENT) && names.contains(&URDF_ATTACHMENT), "{names:?}");
    // the attached configuration is the file that ran
    let mut cfg_text = None;
    quad_telemetry::log::read(&r.log, |m| {
        cfg_text.get_or_insert_with(|| m.attachments[CONFIG_ATTACHMENT].clone());
        Ok(())
    })
    .unwrap();
    assert_eq!(cfg_text.unwrap(), std::fs::read(Path::new(ROOT).join("config/quad_v2.toml")).unwrap());
    // the states the run went through, in the log's events and cycles
    let states: Vec<&str> = info["states"].as_array().unwrap().iter().map(|s| s["state"].as_str().unwrap()).collect();
    assert_eq!(states, ["idle", "homing", "folded", "standing_up", "standing", "sitting_down", "idle"], "{states:?}");
    for (topic, at_least) in [("/joint_states", 800), ("/tf", 800), ("/quad/telemetry", 800), ("/events", 7), ("/operator", 3)] {
        assert!(info["channels"][topic].as_u64().unwrap_or(0) >= at_least, "{topic}: {}", info["channels"]);
    }
    // the raw CAN frames: one sent to every servo each cycle, and a reply taken from each
    let (mut sent, mut received, mut frames) = (0u64, 0u64, 0u64);
    quad_telemetry::log::read(&r.log, |m| {
        if m.topic == CYCLE_TOPIC {
            let f = CycleFrame::from_bytes(m.data).unwrap();
            sent += f.can.sent.iter().filter(|c| c.present == 1 && c.size > 0).count() as u64;
            received += f.can.received.iter().filter(|c| c.present == 1).count() as u64;
            frames += 1;
            // per-foot position, velocity and contact in every cycle once the joints are known
            if frames > 10 {
                let r = &f.output.record;
                assert!(r.est_feet_m.iter().chain(&r.est_feet_vel_mps).flatten().all(|v| v.is_finite()), "cycle {}", f.cycle);
            }
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(sent, 12 * frames);
    assert!(received >= 12 * (frames - 1), "{received} replies in {frames} cycles");
}

#[test]
fn an_independent_mcap_reader_validates_the_log() {
    let r = recorded();
    let Ok(py) = std::env::var("QUAD_MOTEUS_PYTHON") else {
        return quad_can::test_support::skip(
            "log_replay::an_independent_mcap_reader_validates_the_log",
            "QUAD_MOTEUS_PYTHON (a Python with the `mcap` package) is not set",
            std::env::var("QUAD_REQUIRE_MOTEUS").is_ok_and(|v| v == "1"),
        );
    };
    let o = Command::new(py).current_dir(ROOT).arg("tests/clients/mcap_check.py").arg(&r.log).output().unwrap();
    assert!(o.status.success(), "the MCAP reader refused the log: {}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let cycles = r.summary["loop"]["cycles"].as_u64().unwrap();
    assert_eq!(v["cycle_count"].as_u64(), Some(cycles), "{v}");
    assert_eq!(v["consecutive"], true);
    assert_eq!(v["first_cycle"], 1);
    assert_eq!(v["data_end"], true);
    assert_eq!(v["frame_bytes"].as_u64(), Some(std::mem::size_of::<CycleFrame>() as u64));
    assert_eq!(v["schemas"]["/joint_states"], "foxglove.JointStates");
    assert_eq!(v["schemas"]["/tf"], "foxglove.FrameTransforms");
    assert_eq!(v["schemas"]["/events"], "foxglove.Log");
    let total: u64 = v["topics"].as_object().unwrap().values().map(|t| t["count"].as_u64().unwrap()).sum();
    assert_eq!(v["summary_messages"].as_u64(), Some(total), "the summary's statistics count every message");
    assert_eq!(v["metadata"]["quad"]["format_version"], "1");
}

#[test]
fn a_lockstep_log_replays_bit_identically() {
    let r = recorded();
    let (ok, v, err) = json_of(quadd().args(["replay", "--json"]).arg(&r.log));
    assert!(ok, "{v}\n{err}");
    assert_eq!(v["identical"], true, "{v}");
    assert_eq!(v["cycles"], r.summary["loop"]["cycles"]);
    assert_eq!(v["diverged_cycles"], 0);
}

/// Rewrites the log with one byte of one cycle's input changed.
fn with_changed_input(src: &Path, dst: &Path, cycle: u64, change: impl Fn(&mut CycleFrame)) {
    rewritten(
        src,
        dst,
        |_| {},
        |f| {
            if f.cycle == cycle {
                change(f)
            }
        },
    );
}

/// Rewrites the log with its metadata and every frame passed through the changes.
fn rewritten(src: &Path, dst: &Path, meta_change: impl Fn(&mut LogMeta), change: impl Fn(&mut CycleFrame)) {
    let mut frames = Vec::new();
    let mut meta = None;
    quad_telemetry::log::read(src, |m| {
        if meta.is_none() {
            let md = m.metadata;
            let text = |k: &str| String::from_utf8(m.attachments[k].clone()).unwrap();
            meta = Some(LogMeta {
                config_text: text(CONFIG_ATTACHMENT),
                urdf_text: text(URDF_ATTACHMENT),
                joint_names: std::array::from_fn(|i| md["joint_names"].split(',').nth(i).unwrap().to_string()),
                rate_hz: md["rate_hz"].parse().unwrap(),
                source: md["source"].clone(),
                period_s: f64::from_bits(u64::from_str_radix(&md["period_s_bits"], 16).unwrap()),
                imu_available: md["imu_available"] == "true",
            });
        }
        if m.topic == CYCLE_TOPIC {
            frames.push(CycleFrame::from_bytes(m.data).unwrap());
        }
        Ok(())
    })
    .unwrap();
    let mut meta = meta.unwrap();
    meta_change(&mut meta);
    let _ = std::fs::remove_file(dst);
    let mut w = LogWriter::create(dst, meta, LogOptions::default()).unwrap();
    for mut f in frames {
        change(&mut f);
        w.cycle(&f).unwrap();
    }
    w.finish().unwrap();
}

/// Reads and replays `p` in this process, as `quadd log info` and `quadd
/// replay` do: `Err` if either panicked or asked for one allocation larger
/// than the file plus a chunk's worth.
fn read_and_replay_hold(p: &Path) -> Result<(), String> {
    let len = std::fs::metadata(p).unwrap().len() as usize;
    PEAK.with(|m| m.set(0));
    let r = std::panic::catch_unwind(|| {
        let _ = quad_telemetry::log::read(p, |_| Ok(()));
        let _ = quad_telemetry::replay::replay(p);
    });
    let peak = PEAK.with(|m| m.get());
    if r.is_err() {
        return Err(format!("{}: panicked", p.display()));
    }
    // (the controller's own buffers and a decompressed chunk are far below this)
    let bound = len + (8 << 20);
    if peak > bound {
        return Err(format!("{}: one allocation of {peak} bytes for a file of {len}", p.display()));
    }
    Ok(())
}

#[test]
fn item12_crafted_metadata_and_mutated_bytes_never_panic_replay_or_log_info_nor_over_allocate() {
    let r = recorded();
    let d = dir();
    // metadata a writer never gives, with every cycle at one timestamp (dt = 0: the period stands in)
    for (k, period) in [f64::NAN, -0.0025, 0.0, f64::INFINITY, 1e300, 5e-324].into_iter().enumerate() {
        let p = d.join(format!("period{k}.mcap"));
        rewritten(&r.log, &p, |m| m.period_s = period, |f| f.input.time_ns = 1_000_000_000);
        read_and_replay_hold(&p).unwrap();
        let o = quadd().arg("replay").arg(&p).output().unwrap();
        let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(!o.status.success() && !err.contains("panicked"), "{out}{err}");
        assert!(format!("{out}{err}").contains("loop period"), "names the bad value: {out}{err}");
    }
    for (k, (cfg, urdf)) in [("not toml [[[", None), ("", Some("<robot name=\"x\">")), ("[control]\nloop_rate_hz = -1\n", None)].into_iter().enumerate() {
        let p = d.join(format!("attach{k}.mcap"));
        rewritten(
            &r.log,
            &p,
            |m| {
                m.config_text = cfg.into();
                if let Some(u) = urdf {
                    m.urdf_text = u.into();
                }
            },
            |_| {},
        );
        read_and_replay_hold(&p).unwrap();
    }
    // the bytes of a real log, mutated: overwritten runs (record lengths, opcodes,
    // chunk headers, metadata strings among them), then cut anywhere
    let bytes = std::fs::read(&r.log).unwrap();
    let n = bytes.len();
    let case = d.join("mutated.mcap");
    // targeted: a record claiming 100 MiB more than the file holds, a chunk claiming 32 MiB
    // uncompressed (each within the old caps of 256 and 64 MiB)
    let first_chunk = {
        // walk the records from after the magic to the first chunk (opcode 0x06)
        let mut at = 8;
        while bytes[at] != 0x06 {
            at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        }
        at
    };
    for (name, at, value) in [("long.mcap", first_chunk + 1, (n as u64) + (100 << 20)), ("zip.mcap", first_chunk + 9 + 16, 32u64 << 20)] {
        let mut b = bytes.clone();
        b[at..at + 8].copy_from_slice(&value.to_le_bytes());
        let p = d.join(name);
        std::fs::write(&p, &b).unwrap();
        read_and_replay_hold(&p).unwrap();
    }
    let mut runner = proptest::test_runner::TestRunner::new_with_rng(
        proptest::test_runner::Config { cases: 48, failure_persistence: None, ..Default::default() },
        proptest::test_runner::TestRng::deterministic_rng(proptest::test_runner::RngAlgorithm::ChaCha),
    );
    use proptest::prelude::*;
    let strategy = (proptest::collection::vec((0..n, any::<u64>(), 1usize..=8), 1..4), prop_oneof![Just(n), 8..n]);
    runner
        .run(&strategy, |(writes, cut)| {
            let mut b = bytes.clone();
            for (at, v, width) in writes {
                for (i, byte) in v.to_le_bytes().iter().take(width).enumerate() {
                    if let Some(x) = b.get_mut(at + i) {
                        *x = *byte;
                    }
                }
            }
            b.truncate(cut);
            std::fs::write(&case, &b).unwrap();
            read_and_replay_hold(&case).map_err(TestCaseError::fail)
        })
        .unwrap_or_else(|e| panic!("{e}; the case is in {}", case.display()));
}

#[test]
fn a_changed_input_byte_reports_the_first_divergence() {
    let r = recorded();
    let d = dir();
    // standing (t ≈ 5 s at 400 Hz): one byte of the front-right knee's measured position
    let bad = d.join("changed.mcap");
    with_changed_input(&r.log, &bad, 2000, |f| {
        let mut b = f.input.servos[2].position_rad.to_le_bytes();
        b[6] ^= 0x01;
        f.input.servos[2].position_rad = f64::from_le_bytes(b);
    });
    let (ok, v, err) = json_of(quadd().args(["replay", "--json"]).arg(&bad));
    assert!(!ok, "a divergence is a failure: {v}");
    assert_eq!(v["identical"], false, "{v}\n{err}");
    assert_eq!(v["first_divergence"]["cycle"], 2000, "{v}");
    let field = v["first_divergence"]["field"].as_str().unwrap();
    assert!(field.starts_with("commands[") || field.starts_with("record."), "{field}");
    // the unchanged copy still replays: the rewrite itself changed nothing else
    let same = d.join("same.mcap");
    with_changed_input(&r.log, &same, 2000, |_| {});
    let (ok, v, _) = json_of(quadd().args(["replay", "--json"]).arg(&same));
    assert!(ok && v["identical"] == true, "{v}");
}

#[test]
fn truncated_and_bit_flipped_logs_get_clear_errors() {
    let r = recorded();
    let d = dir();
    let bytes = std::fs::read(&r.log).unwrap();
    // cut in the middle: what was readable is read, and the offset is named
    let cut = d.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let (ok, v, err) = json_of(quadd().args(["log", "info", "--json"]).arg(&cut));
    assert!(!ok, "a damaged file is not a success");
    assert_eq!(v["complete"], false, "{err}");
    let damage = v["damage"].as_str().unwrap();
    assert!(damage.starts_with("at byte ") && damage.contains("cut short"), "{damage}");
    assert!(v["cycles"].as_u64().unwrap() > 1000, "the cycles before the cut are read: {v}");
    let o = quadd().arg("replay").arg(&cut).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(!o.status.success() && text.contains("damaged at byte"), "{text}");

    // one bit flipped inside a chunk: its CRC catches it
    let flipped = d.join("flipped.mcap");
    let mut b = bytes.clone();
    let at = b.len() / 2;
    b[at] ^= 0x10;
    std::fs::write(&flipped, &b).unwrap();
    let (ok, v, err) = json_of(quadd().args(["log", "info", "--json"]).arg(&flipped));
    assert!(!ok, "{v}");
    let damage = v["damage"].as_str().unwrap_or_else(|| panic!("{v}\n{err}"));
    assert!(damage.starts_with("at byte ") && (damage.contains("CRC") || damage.contains("crc") || damage.contains("damaged") || damage.contains("not MCAP")), "{damage}");

    // a byte of the summary section (indexes, statistics) changed: its CRC catches it, every cycle still reads
    let summary_start = u64::from_le_bytes(bytes[bytes.len() - 28..bytes.len() - 20].try_into().unwrap()) as usize;
    let mut b = bytes.clone();
    b[summary_start + 30] ^= 0x01;
    let changed = d.join("summary.mcap");
    std::fs::write(&changed, &b).unwrap();
    let (ok, v, err) = json_of(quadd().args(["log", "info", "--json"]).arg(&changed));
    assert!(!ok && v["complete"] == false, "{v}\n{err}");
    assert!(v["damage"].as_str().unwrap().contains("summary"), "{}", v["damage"]);
    assert_eq!(v["cycles"], r.summary["loop"]["cycles"], "the data section is intact");

    // not a log at all, and an empty file
    for (name, content) in [("foreign.mcap", b"PK\x03\x04 not an mcap file at all".to_vec()), ("empty.mcap", Vec::new())] {
        let p = d.join(name);
        std::fs::write(&p, content).unwrap();
        let o = quadd().args(["log", "info"]).arg(&p).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("not an MCAP file") && !e.contains("panicked"), "{e}");
    }
}

#[test]
fn a_log_of_another_format_version_is_refused_by_name() {
    let d = dir();
    let p = d.join("old.mcap");
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&p).unwrap())).unwrap();
    let mut md = std::collections::BTreeMap::new();
    md.insert("format".to_string(), "quad-log".to_string());
    md.insert("format_version".to_string(), "0".to_string());
    w.write_metadata(&mcap::records::Metadata { name: "quad".into(), metadata: md }).unwrap();
    w.finish().unwrap();
    drop(w);
    for args in [&["log", "info"][..], &["replay"][..]] {
        let o = quadd().args(args).arg(&p).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("format version 0") && e.contains("reads version 1"), "{args:?}: {e}");
    }
}

#[test]
fn export_gives_one_csv_row_per_cycle() {
    let r = recorded();
    let out = dir().join("cycles.csv");
    let o = quadd().args(["log", "export"]).arg(&r.log).args(["--csv", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&head[..4], &["cycle", "time_s", "state", "step"]);
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len() as u64, r.summary["loop"]["cycles"].as_u64().unwrap());
    assert!(rows.iter().all(|c| c.len() == head.len()), "every row has every column");
    assert_eq!(rows[0][0], "1");
    // the states column matches the run's transitions
    assert!(rows.iter().any(|c| c[2] == "standing") && rows.last().unwrap()[2] == "idle");
}

#[test]
fn rotated_logs_are_each_self_describing_and_together_hold_every_cycle() {
    let d = dir();
    let (sc, log, sum) = (d.join("rot.toml"), d.join("rot.mcap"), d.join("rot.json"));
    std::fs::write(&sc, "duration = 7.0\n[[at]]\nt = 0.5\ndo = \"stand\"\n").unwrap();
    let o = quadd().args(["run", "--sim", "--lockstep", "--quiet", "--scenario"]).arg(&sc).arg("--log").arg(&log).args(["--log-rotate-s", "2"]).arg("--summary-json").arg(&sum).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let files = [log.clone(), d.join("rot.1.mcap"), d.join("rot.2.mcap"), d.join("rot.3.mcap")];
    let mut total = 0;
    let mut next_cycle = 1;
    for f in &files {
        let (ok, v, err) = json_of(quadd().args(["log", "info", "--json"]).arg(f));
        assert!(ok && v["complete"] == true, "{}: {v}\n{err}", f.display());
        assert_eq!(v["first_cycle"], next_cycle, "{}: continues where the last file ended", f.display());
        assert_eq!(v["metadata"]["format"], "quad-log");
        assert_eq!(v["attachments"].as_array().unwrap().len(), 2);
        next_cycle = v["last_cycle"].as_u64().unwrap() + 1;
        total += v["cycles"].as_u64().unwrap();
    }
    assert!(!d.join("rot.4.mcap").exists());
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&sum).unwrap()).unwrap();
    assert_eq!(Some(total), s["loop"]["cycles"].as_u64(), "every cycle in one of the files");
    assert_eq!(s["log"]["files"].as_array().unwrap().len(), 4, "{}", s["log"]);
}

#[test]
fn the_report_page_holds_the_logs_data() {
    let r = recorded();
    let page = dir().join("report.html");
    let o = quadd().arg("report").arg(&r.log).arg("--out").arg(&page).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.starts_with("<!doctype html>") && html.matches("<svg").count() >= 8, "tracking (4 legs), forces, margins (2), histogram");
    let start = html.find("<script type=\"application/json\" id=\"quad-report-data\">").unwrap();
    let body = &html[start..];
    let json = &body[body.find('>').unwrap() + 1..body.find("</script>").unwrap()];
    let v: Value = serde_json::from_str(json).unwrap();
    assert_eq!(v["cycles"], r.summary["loop"]["cycles"]);
    // every plotted point is the log's own value at that cycle
    let mut by_cycle = std::collections::HashMap::new();
    quad_telemetry::log::read(&r.log, |m| {
        if m.topic == CYCLE_TOPIC {
            let f = CycleFrame::from_bytes(m.data).unwrap();
            by_cycle.insert(f.cycle, f);
        }
        Ok(())
    })
    .unwrap();
    let s = &v["series"];
    let cycles = s["cycle"].as_array().unwrap();
    assert!(cycles.len() > 500 && cycles.len() <= 1500, "{}", cycles.len());
    let same = |a: &Value, b: f64| if b.is_finite() { (a.as_f64().unwrap() - b).abs() < 1e-12 } else { a.is_null() };
    for (k, c) in cycles.iter().enumerate() {
        let f = &by_cycle[&c.as_u64().unwrap()];
        for i in 0..12 {
            assert!(same(&s["q_rad"][k][i], f.input.servos[i].position_rad), "q at cycle {c}");
            assert!(same(&s["q_cmd_rad"][k][i], f.output.record.q_cmd_rad[i]), "q_cmd at cycle {c}");
        }
        assert!(same(&s["static_margin_m"][k], f.output.record.static_margin_m));
        assert!(same(&s["foot_force_z_n"][k][0], f.output.record.foot_force_n[0][2]));
    }
    // the histogram counts every period, the events hold the run's states
    let bins: u64 = v["period_histogram"]["bins"].as_array().unwrap().iter().map(|b| b.as_u64().unwrap()).sum();
    assert_eq!(bins + 1, v["cycles"].as_u64().unwrap());
    let events: Vec<&str> = v["events"].as_array().unwrap().iter().map(|e| e["what"].as_str().unwrap()).collect();
    assert!(events.contains(&"state: standing") && events.contains(&"state: sitting_down"), "{events:?}");
}
