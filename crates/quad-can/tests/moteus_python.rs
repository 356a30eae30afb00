//! Frames byte-identical to mjbots' moteus Python library (fixtures made by
//! tests/fixtures/gen_moteus_frames.py with moteus 1.1.1; no Python here).

use std::f64::consts::TAU;

use moteus_protocol::command::{PositionCommand, PositionFormat, StopCommand};
use moteus_protocol::query::QueryFormat;
use moteus_protocol::{CanFdFrame, Resolution, calculate_arbitration_id};
use quad_can::protocol::{JointUnits, PositionTarget, ServoAddress, ServoCommand, decode_reply, encode};
use serde_json::Value;

fn fixtures() -> Value {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/moteus_frames.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn res(s: &Value) -> Resolution {
    match s.as_str().unwrap() {
        "INT8" => Resolution::Int8,
        "INT16" => Resolution::Int16,
        "INT32" => Resolution::Int32,
        "F32" => Resolution::Float,
        _ => Resolution::Ignore,
    }
}

fn query_format(c: &Value) -> QueryFormat {
    let q = &c["controller"]["query_resolution"];
    let mut f = QueryFormat::default();
    f.mode = res(&q["mode"]);
    f.position = res(&q["position"]);
    f.velocity = res(&q["velocity"]);
    f.torque = res(&q["torque"]);
    f.q_current = res(&q["q_current"]);
    f.d_current = res(&q["d_current"]);
    f.abs_position = res(&q["abs_position"]);
    f.power = res(&q["power"]);
    f.motor_temperature = res(&q["motor_temperature"]);
    f.trajectory_complete = res(&q["trajectory_complete"]);
    f.home_state = res(&q["home_state"]);
    f.voltage = res(&q["voltage"]);
    f.temperature = res(&q["temperature"]);
    f.fault = res(&q["fault"]);
    f
}

fn position_format(c: &Value) -> PositionFormat {
    let p = &c["controller"]["position_resolution"];
    let mut f = PositionFormat::default();
    f.position = res(&p["position"]);
    f.velocity = res(&p["velocity"]);
    f.feedforward_torque = res(&p["feedforward_torque"]);
    f.kp_scale = res(&p["kp_scale"]);
    f.kd_scale = res(&p["kd_scale"]);
    f.maximum_torque = res(&p["maximum_torque"]);
    f.stop_position = res(&p["stop_position"]);
    f.watchdog_timeout = res(&p["watchdog_timeout"]);
    f.velocity_limit = res(&p["velocity_limit"]);
    f.accel_limit = res(&p["accel_limit"]);
    f
}

fn arg(c: &Value, k: &str) -> Option<f64> {
    match &c["args"][k] {
        Value::Null => None,
        Value::String(s) if s == "nan" => Some(f64::NAN),
        v => v.as_f64(),
    }
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len() / 2).map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap()).collect()
}

/// Same registers and resolutions; integers within one LSB, floats equal.
fn within_one_lsb(ours: &[u8], theirs: &[u8], name: &str) {
    use moteus_protocol::{Subframe, Value as V, parse_frame};
    let regs = |d: &[u8]| -> Vec<(u16, Option<V>)> {
        parse_frame(d)
            .filter_map(|s| match s {
                Subframe::Register { register, value, .. } => Some((register, value)),
                _ => None,
            })
            .collect()
    };
    let (a, b) = (regs(ours), regs(theirs));
    assert_eq!(a.len(), b.len(), "{name}");
    for ((ra, va), (rb, vb)) in a.iter().zip(&b) {
        assert_eq!(ra, rb, "{name}");
        match (va, vb) {
            (Some(V::Float(x)), Some(V::Float(y))) => assert_eq!(x.to_bits(), y.to_bits(), "{name} reg {ra:#x}"),
            // one LSB, or f32's 24-bit precision for int32 fields
            (Some(x), Some(y)) => {
                let (x, y) = (x.to_i32() as i64, y.to_i32() as i64);
                assert!((x - y).abs() <= 1.max(y.abs() >> 23), "{name} reg {ra:#x}: {x} vs {y}")
            }
            (x, y) => assert_eq!(x.is_some(), y.is_some(), "{name}"),
        }
    }
}

fn hex(f: &CanFdFrame) -> String {
    f.payload().iter().map(|b| format!("{b:02x}")).collect()
}

fn cases<'a>(fx: &'a Value, method: &str) -> Vec<&'a Value> {
    fx["commands"].as_array().unwrap().iter().filter(|c| c["method"] == method).collect()
}

/// Our frame for a fixture case: the codec directly in revolutions (exact), and
/// through our SI API (radians at the joint, direction +1) where it has a query.
#[test]
fn position_commands_match_the_python_library() {
    let fx = fixtures();
    let mut n = 0;
    let mut mismatched = Vec::new();
    for c in cases(&fx, "make_position") {
        if c["args"].get("query_override").is_some() {
            continue;
        }
        let id = c["servo_id"].as_u64().unwrap() as u8;
        let turns = |k| arg(c, k).map(|v| v as f32);
        let mut cmd = PositionCommand::new();
        cmd.position = turns("position");
        cmd.velocity = turns("velocity");
        cmd.feedforward_torque = turns("feedforward_torque");
        cmd.kp_scale = turns("kp_scale");
        cmd.kd_scale = turns("kd_scale");
        cmd.maximum_torque = turns("maximum_torque");
        cmd.stop_position = turns("stop_position");
        cmd.watchdog_timeout = turns("watchdog_timeout");
        cmd.velocity_limit = turns("velocity_limit");
        cmd.accel_limit = turns("accel_limit");
        let query = c["args"]["query"].as_bool().unwrap_or(false) || c["reply_required"].as_bool().unwrap();
        let mut frame = CanFdFrame::new();
        frame.arbitration_id = calculate_arbitration_id(0, id as i8, 0, query);
        cmd.serialize(&mut frame, &position_format(c));
        if query {
            query_format(c).serialize(&mut frame);
        }
        if hex(&frame) != c["data_hex"].as_str().unwrap() {
            within_one_lsb(frame.payload(), &unhex(c["data_hex"].as_str().unwrap()), c["name"].as_str().unwrap());
            mismatched.push(c["name"].as_str().unwrap().to_string());
            continue;
        }
        assert_eq!(frame.arbitration_id, c["arbitration_id"].as_u64().unwrap() as u32, "{}", c["name"]);
        n += 1;

        // the same through our API, in joint units, where the case queries (every cycle does)
        if query && c["args"].get("stop_position").is_none() {
            let rad = |k| arg(c, k).map(|v| v * TAU);
            let t = PositionTarget {
                position_rad: rad("position"),
                velocity_rad_s: rad("velocity"),
                feedforward_torque_nm: arg(c, "feedforward_torque"),
                kp_scale: arg(c, "kp_scale"),
                kd_scale: arg(c, "kd_scale"),
                max_torque_nm: arg(c, "maximum_torque"),
                watchdog_timeout_s: arg(c, "watchdog_timeout"),
                velocity_limit_rad_s: rad("velocity_limit"),
                accel_limit_rad_s2: rad("accel_limit"),
            };
            let mut ours = CanFdFrame::new();
            encode(ServoAddress { bus: 1, id }, &ServoCommand::Position(t), &JointUnits::new(1), &position_format(c), &query_format(c), &mut ours);
            assert_eq!(hex(&ours), c["data_hex"].as_str().unwrap(), "SI API: {}", c["name"]);
            assert_eq!(ours.arbitration_id, c["arbitration_id"].as_u64().unwrap() as u32);
        }
    }
    // mjbots' Rust codec scales integer resolutions in f32, the Python library in
    // f64 with truncation: integer fields may differ by one LSB (e.g. 0.3 rev at
    // int16: 3000 vs 2999), int32 ones by f32's precision. Float fields — what
    // our cycle sends — are identical.
    assert_eq!(mismatched, ["position_int16_resolution", "position_int16_truncation", "position_int32_resolution", "position_int32_resolution_query"], "only integer-resolution cases may differ");
    assert_eq!(n + mismatched.len(), 16, "{n} identical cases");
}

#[test]
fn queries_and_stops_match_the_python_library() {
    let fx = fixtures();
    for c in cases(&fx, "make_query") {
        if c["args"].get("query_override").is_some() {
            continue;
        }
        let id = c["servo_id"].as_u64().unwrap() as u8;
        let mut f = CanFdFrame::new();
        encode(ServoAddress { bus: 1, id }, &ServoCommand::Query, &JointUnits::new(1), &PositionFormat::default(), &query_format(c), &mut f);
        assert_eq!(hex(&f), c["data_hex"].as_str().unwrap(), "{}", c["name"]);
        assert_eq!(f.arbitration_id, c["arbitration_id"].as_u64().unwrap() as u32);
    }
    for c in cases(&fx, "make_stop") {
        let id = c["servo_id"].as_u64().unwrap() as u8;
        let query = c["reply_required"].as_bool().unwrap();
        let mut f = CanFdFrame::new();
        if query {
            encode(ServoAddress { bus: 1, id }, &ServoCommand::Stop, &JointUnits::new(1), &PositionFormat::default(), &query_format(c), &mut f);
        } else {
            f.arbitration_id = calculate_arbitration_id(0, id as i8, 0, false);
            StopCommand::serialize(&mut f);
        }
        assert_eq!(hex(&f), c["data_hex"].as_str().unwrap(), "{}", c["name"]);
        assert_eq!(f.arbitration_id, c["arbitration_id"].as_u64().unwrap() as u32);
    }
}

#[test]
fn diagnostic_frames_match_the_python_library() {
    use moteus_protocol::diagnostic::{write_client_poll, write_client_to_server};
    let fx = fixtures();
    for c in cases(&fx, "make_diagnostic_write") {
        let data = c["call"].as_str().unwrap();
        let text = data.split("data=b'").nth(1).unwrap().split("', channel").next().unwrap().replace("\\n", "\n");
        let mut f = CanFdFrame::new();
        f.size = write_client_to_server(1, text.as_bytes(), &mut f.data);
        assert_eq!(hex(&f), c["data_hex"].as_str().unwrap(), "{}", c["name"]);
    }
    for c in cases(&fx, "make_diagnostic_read") {
        let max = c["args"]["max_length"].as_u64().unwrap() as u8;
        let mut f = CanFdFrame::new();
        f.size = write_client_poll(1, max, &mut f.data);
        assert_eq!(hex(&f), c["data_hex"].as_str().unwrap(), "{}", c["name"]);
    }
}

/// Replies the library parsed: our decoding into joint units agrees.
#[test]
fn replies_decode_as_the_python_library_does() {
    let fx = fixtures();
    let mut n = 0;
    for r in fx["replies"].as_array().unwrap() {
        let name = r["name"].as_str().unwrap();
        if name.starts_with("diag") || name.contains("mixed") {
            continue;
        }
        let bytes: Vec<u8> = (0..r["payload_hex"].as_str().unwrap().len() / 2).map(|i| u8::from_str_radix(&r["payload_hex"].as_str().unwrap()[2 * i..2 * i + 2], 16).unwrap()).collect();
        let mut f = CanFdFrame::new();
        f.arbitration_id = r["arbitration_id"].as_u64().unwrap() as u32;
        f.data[..bytes.len()].copy_from_slice(&bytes);
        f.size = bytes.len() as u8;
        // the reply's own registers are what was asked
        let asked = |n: &str| if r["values"].as_array().unwrap().iter().any(|v| v["name"] == n) { Resolution::Float } else { Resolution::Ignore };
        let expected = quad_can::QueryResolutions {
            mode: asked("MODE"),
            position: asked("POSITION"),
            velocity: asked("VELOCITY"),
            torque: asked("TORQUE"),
            voltage: asked("VOLTAGE"),
            temperature: asked("TEMPERATURE"),
            fault: asked("FAULT"),
            home_state: asked("HOME_STATE"),
        };
        let (id, s) = decode_reply(&f, &JointUnits::new(-1), &expected).unwrap();
        assert_eq!(id as u64, r["parsed_id"].as_u64().unwrap());
        for v in r["values"].as_array().unwrap() {
            let want = match &v["value"] {
                Value::String(s) if s == "nan" => f64::NAN,
                x => x.as_f64().unwrap(),
            };
            let (got, expect) = match v["name"].as_str().unwrap() {
                "MODE" => (s.mode as u8 as f64, want),
                "POSITION" => (s.position_rad, -want * TAU),
                "VELOCITY" => (s.velocity_rad_s, -want * TAU),
                "TORQUE" => (s.torque_nm, -want),
                "VOLTAGE" => (s.voltage_v, want),
                "TEMPERATURE" => (s.temperature_c, want),
                "FAULT" => (s.fault as f64, want),
                _ => continue,
            };
            assert!(got == expect || (got.is_nan() && expect.is_nan()) || (got - expect).abs() < 1e-5 * (1.0 + expect.abs()), "{name} {}: {got} vs {expect}", v["name"]);
            n += 1;
        }
    }
    assert!(n >= 20, "{n} values");
}

#[test]
fn fdcanusb_lines_match_the_python_library() {
    use moteus_protocol::fdcanusb::{EncodeOptions, encode_can_send};
    let fx = fixtures();
    for c in fx["commands"].as_array().unwrap() {
        let Some(line) = c["fdcanusb_line"].as_str() else { continue };
        let bytes: Vec<u8> = (0..c["data_hex"].as_str().unwrap().len() / 2).map(|i| u8::from_str_radix(&c["data_hex"].as_str().unwrap()[2 * i..2 * i + 2], 16).unwrap()).collect();
        let mut f = CanFdFrame::new();
        f.arbitration_id = c["arbitration_id"].as_u64().unwrap() as u32;
        f.data[..bytes.len()].copy_from_slice(&bytes);
        f.size = bytes.len() as u8;
        for (checksum, want) in [(false, line), (true, c["fdcanusb_line_checksum"].as_str().unwrap())] {
            let mut buf = [0u8; 200];
            let n = encode_can_send(&f, &EncodeOptions { disable_brs: false, checksum }, &mut buf).unwrap();
            assert_eq!(std::str::from_utf8(&buf[..n]).unwrap(), want, "{}", c["name"]);
        }
    }
}
