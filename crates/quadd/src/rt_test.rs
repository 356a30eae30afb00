//! `quadd rt-test`: a cyclictest-style measurement of this machine's wake-up
//! lateness at the loop's rate, on a thread set up exactly as the control
//! loop's (SCHED_FIFO, mlockall, CPU affinity, absolute `clock_nanosleep`
//! deadlines: `rt.rs`), doing no work — so a user can qualify a Pi (kernel,
//! isolated cores, governor) before the robot moves.

use serde_json::json;

use crate::rt::{Deadlines, Histogram, RtSetup, prepare_thread};

/// The lateness p99.9 the robot's loop is meant to keep under on a Pi 4 with PREEMPT_RT, µs.
pub const TARGET_P999_US: f64 = 50.0;

/// Bucket edges of the printed histogram, µs.
const EDGES_US: [f64; 9] = [5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 10_000.0];

pub struct RtTestOptions {
    pub seconds: f64,
    pub rate_hz: f64,
    pub rt: RtSetup,
    pub json: bool,
}

/// Counts of wake-ups per printed bucket (the last: beyond the last edge), from the 1 µs histogram.
fn buckets(h: &Histogram) -> [u64; EDGES_US.len() + 1] {
    let mut out = [0u64; EDGES_US.len() + 1];
    for (us, n) in h.iter_us() {
        let k = EDGES_US.iter().position(|&e| us < e).unwrap_or(EDGES_US.len());
        out[k] += n;
    }
    out
}

pub fn run(o: &RtTestOptions) -> Result<String, String> {
    if !(o.seconds.is_finite() && o.seconds > 0.0 && o.seconds <= 86_400.0) {
        return Err(format!("--seconds {}: must be in (0, 86400]", o.seconds));
    }
    if !(o.rate_hz.is_finite() && o.rate_hz > 0.0 && o.rate_hz <= 10_000.0) {
        return Err(format!("--rate {}: must be a loop rate in (0, 10000] Hz", o.rate_hz));
    }
    let period_ns = (1e9 / o.rate_hz).round() as u64;
    let cycles = (o.seconds * o.rate_hz).ceil() as u64;
    let rt = o.rt;
    let h = std::thread::Builder::new()
        .name("rt-test".into())
        .spawn(move || {
            let (warnings, done) = prepare_thread(&rt);
            let mut d = Deadlines::start(period_ns);
            for _ in 0..cycles {
                d.wait();
                d.end_cycle();
            }
            (d.stats, warnings, done)
        })
        .map_err(|e| e.to_string())?;
    let (stats, warnings, done) = h.join().map_err(|_| "the measuring thread panicked".to_string())?;
    let e = &stats.period_error;
    let kernel = crate::doctor::kernel_version();
    let realtime = crate::doctor::kernel_is_preempt_rt(std::path::Path::new("/"));
    let b = buckets(e);
    let p999 = e.percentile_us(0.999).unwrap_or(f64::NAN);
    let verdict = if p999 <= TARGET_P999_US {
        format!("p99.9 {p999:.0} µs is within the robot's {TARGET_P999_US:.0} µs")
    } else {
        format!("p99.9 {p999:.0} µs is beyond the robot's {TARGET_P999_US:.0} µs{}", if realtime { "" } else { " (this kernel is not PREEMPT_RT: `quadd doctor` says what to change)" })
    };
    if o.json {
        let labels: Vec<String> = EDGES_US.iter().map(|e| format!("<{e}")).chain([format!(">={}", EDGES_US[EDGES_US.len() - 1])]).collect();
        let hist: serde_json::Map<String, serde_json::Value> = labels.into_iter().zip(b).map(|(l, n)| (l, json!(n))).collect();
        let v = json!({
            "rate_hz": o.rate_hz,
            "seconds": o.seconds,
            "kernel": kernel,
            "preempt_rt": realtime,
            "setup": done,
            "warnings": warnings,
            "timing": stats.to_json(),
            "histogram_us": hist,
            "target_p999_us": TARGET_P999_US,
            "within_target": p999 <= TARGET_P999_US,
        });
        return serde_json::to_string_pretty(&v).map_err(|e| e.to_string());
    }
    let mut s = String::new();
    for w in &warnings {
        s += &format!("{w}\n");
    }
    s += &format!(
        "rt-test: {} wake-ups at {} Hz ({} s) on {kernel}{}; {}\n",
        stats.cycles,
        o.rate_hz,
        o.seconds,
        if realtime { " (PREEMPT_RT)" } else { "" },
        if done.is_empty() { "no real-time setup".to_string() } else { done.join(", ") }
    );
    s += &format!(
        "lateness: p50 {} / p99 {} / p99.9 {} / max {:.0} µs; {} overrun(s)\n",
        e.percentile_us(0.5).map_or("–".into(), |v| format!("{v:.0}")),
        e.percentile_us(0.99).map_or("–".into(), |v| format!("{v:.0}")),
        e.percentile_us(0.999).map_or("–".into(), |v| format!("{v:.0}")),
        e.max_us(),
        stats.overruns
    );
    let width = 40.0;
    let most = *b.iter().max().unwrap_or(&1) as f64;
    let mut lo = 0.0;
    for (k, &n) in b.iter().enumerate() {
        let label = if k < EDGES_US.len() { format!("{lo:>6.0}–{:<6.0} µs", EDGES_US[k]) } else { format!("{:>6.0}+        µs", EDGES_US[EDGES_US.len() - 1]) };
        let bar = "#".repeat(((n as f64 / most.max(1.0)) * width).ceil() as usize);
        s += &format!("  {label} {n:>9} {bar}\n");
        lo = EDGES_US.get(k).copied().unwrap_or(lo);
    }
    s += &verdict;
    Ok(s)
}
