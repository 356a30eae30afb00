//! `quadd report FILE`: one self-contained HTML page of a recorded run — joint
//! tracking (commanded against measured), planned foot forces, the stability
//! margins over time, the loop-period histogram, the events — drawn as inline
//! SVG from the log's cycle frames. The page also carries the plotted data as
//! JSON (`<script id="quad-report-data">`), so a script (or a test) can read
//! back exactly what is drawn.

use std::fmt::Write as _;
use std::path::Path;

use quad_config::{LEGS, SERVOS};
use quad_telemetry::CycleFrame;
use quad_telemetry::frame::state_of;
use quad_telemetry::log::CYCLE_TOPIC;
use serde_json::json;

/// Points per plotted series at most (the log is decimated evenly).
const MAX_POINTS: usize = 1500;

struct Series {
    cycles: Vec<u64>,
    t: Vec<f64>,
    q: Vec<[f64; SERVOS]>,
    q_cmd: Vec<[f64; SERVOS]>,
    fz: Vec<[f64; LEGS]>,
    margin: Vec<f64>,
    k: Vec<f64>,
}

fn num(v: f64) -> serde_json::Value {
    if v.is_finite() { json!(v) } else { serde_json::Value::Null }
}

pub fn run(file: &Path, out: Option<&Path>) -> Result<String, String> {
    // first pass: how many cycles (to decimate evenly), the periods, the events
    let mut n = 0u64;
    let mut periods_us: Vec<f64> = Vec::new();
    let mut last_t: Option<u64> = None;
    let mut first_t: Option<u64> = None;
    let mut events: Vec<(f64, String)> = Vec::new();
    let mut prev: Option<CycleFrame> = None;
    let mut names: Vec<String> = Vec::new();
    let mut source = String::new();
    let rep = quad_telemetry::log::read(file, |m| {
        if names.is_empty() {
            names = m.metadata.get("joint_names").map(|s| s.split(',').map(str::to_string).collect()).unwrap_or_default();
            source = m.metadata.get("source").cloned().unwrap_or_default();
        }
        if m.topic != CYCLE_TOPIC {
            return Ok(());
        }
        let f = CycleFrame::from_bytes(m.data).map_err(|e| e.to_string())?;
        n += 1;
        if let Some(t0) = last_t {
            periods_us.push(f.input.time_ns.saturating_sub(t0) as f64 * 1e-3);
        }
        last_t = Some(f.input.time_ns);
        first_t.get_or_insert(f.input.time_ns);
        let r = &f.output.record;
        let t = f.input.time_ns as f64 * 1e-9;
        let p = prev.map(|p| p.output.record);
        if p.is_none_or(|p| p.state != r.state) {
            events.push((t, format!("state: {}", state_of(r.state).map_or("?", |s| s.name()))));
        }
        if r.fault_kind != 0 && p.is_none_or(|p| p.fault_kind != r.fault_kind) {
            events.push((t, format!("fault: {} (servo can id {})", r.fault_kind().unwrap_or("?"), r.fault_can_id)));
        }
        if r.command_result != 0 && p.is_none_or(|p| p.command_seq != r.command_seq) {
            events.push((t, format!("command {} {}", r.command_seq, if matches!(r.command_result, 1 | 3) { "accepted" } else { "refused" })));
        }
        prev = Some(f);
        Ok(())
    })
    .map_err(|e| e.to_string())?;
    if n == 0 {
        return Err(format!("{}: no cycle to report", file.display()));
    }
    let every = (n as usize).div_ceil(MAX_POINTS) as u64;
    let mut s = Series { cycles: vec![], t: vec![], q: vec![], q_cmd: vec![], fz: vec![], margin: vec![], k: vec![] };
    let mut k = 0u64;
    quad_telemetry::log::read(file, |m| {
        if m.topic != CYCLE_TOPIC {
            return Ok(());
        }
        let f = CycleFrame::from_bytes(m.data).map_err(|e| e.to_string())?;
        k += 1;
        if (k - 1).is_multiple_of(every) {
            let r = &f.output.record;
            s.cycles.push(f.cycle);
            s.t.push(f.input.time_ns as f64 * 1e-9);
            s.q.push(std::array::from_fn(|i| if f.input.servos[i].has_state == 1 { f.input.servos[i].position_rad } else { f64::NAN }));
            s.q_cmd.push(r.q_cmd_rad);
            s.fz.push(std::array::from_fn(|l| r.foot_force_n[l][2]));
            s.margin.push(r.static_margin_m);
            s.k.push(r.margin_k);
        }
        Ok(())
    })
    .map_err(|e| e.to_string())?;

    // the loop-period histogram: 40 bins between the 0.1 % and 99.9 % periods
    let mut sorted = periods_us.clone();
    sorted.sort_by(f64::total_cmp);
    let (lo, hi) = if sorted.is_empty() { (0.0, 1.0) } else { (sorted[sorted.len() / 1000], sorted[(sorted.len() - 1) * 999 / 1000].max(sorted[sorted.len() / 1000] + 1.0)) };
    let mut bins = [0u64; 40];
    for p in &periods_us {
        let b = (((p - lo) / (hi - lo)) * 40.0).floor().clamp(0.0, 39.0) as usize;
        bins[b] += 1;
    }
    let data = json!({
        "file": file.display().to_string(),
        "source": source,
        "cycles": n,
        "decimation": every,
        "joint_names": names,
        "series": {
            "cycle": s.cycles,
            "t_s": s.t,
            "q_rad": s.q.iter().map(|a| a.map(num)).collect::<Vec<_>>(),
            "q_cmd_rad": s.q_cmd.iter().map(|a| a.map(num)).collect::<Vec<_>>(),
            "foot_force_z_n": s.fz.iter().map(|a| a.map(num)).collect::<Vec<_>>(),
            "static_margin_m": s.margin.iter().map(|&v| num(v)).collect::<Vec<_>>(),
            "margin_k": s.k.iter().map(|&v| num(v)).collect::<Vec<_>>(),
        },
        "period_histogram": { "lo_us": lo, "hi_us": hi, "bins": bins.to_vec() },
        "events": events.iter().map(|(t, e)| json!({"t": t, "what": e})).collect::<Vec<_>>(),
        "damage": rep.damage.as_ref().map(|d| d.to_string()),
    });

    let mut html = String::new();
    let title = format!("quad run report: {}", file.file_name().map_or("log".into(), |f| f.to_string_lossy().to_string()));
    let _ = write!(
        html,
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>{}</title><style>body{{font-family:sans-serif;margin:1.5em;max-width:1100px}}svg{{background:#fafafa;border:1px solid #ddd}}h2{{margin-top:1.4em}}td{{padding:0 .6em}}.l{{font-size:11px}}</style></head><body><h1>{}</h1><p>{} cycles, {:.2} s, source: {}{}</p>",
        esc(&title),
        esc(&title),
        n,
        last_t.unwrap_or(0).saturating_sub(first_t.unwrap_or(0)) as f64 * 1e-9,
        esc(&source),
        rep.damage.as_ref().map_or(String::new(), |d| format!(" — <b>damaged {}</b>: what is shown was read before it", esc(&d.to_string())))
    );
    html += "<h2>Joint tracking: commanded (dashed) against measured, rad</h2>";
    for leg in 0..LEGS {
        let mut lines = Vec::new();
        for j in 0..3 {
            let i = leg * 3 + j;
            let color = ["#d62728", "#1f77b4", "#2ca02c"][j];
            lines.push((s.q.iter().map(|a| a[i]).collect::<Vec<_>>(), color, false));
            lines.push((s.q_cmd.iter().map(|a| a[i]).collect::<Vec<_>>(), color, true));
        }
        let label = (0..3).map(|j| names.get(leg * 3 + j).cloned().unwrap_or_default()).collect::<Vec<_>>().join(", ");
        html += &plot(&s.t, &lines, &format!("leg {}: {label}", leg + 1));
    }
    html += "<h2>Planned ground force on each foot, vertical, N</h2>";
    let colors = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd"];
    html += &plot(&s.t, &(0..LEGS).map(|l| (s.fz.iter().map(|a| a[l]).collect(), colors[l], false)).collect::<Vec<_>>(), "legs 1–4 (red, blue, green, purple)");
    html += "<h2>Stability: static margin (m, red) and K (paper Eq. 7, blue, own scale)</h2>";
    html += &plot(&s.t, &[(s.margin.clone(), "#d62728", false)], "static margin, m");
    html += &plot(&s.t, &[(s.k.clone(), "#1f77b4", false)], "K");
    html += &format!("<h2>Loop period, µs ({} periods)</h2>", periods_us.len());
    html += &histogram(&bins, lo, hi);
    html += "<h2>Events</h2><table>";
    for (t, e) in events.iter().take(500) {
        let _ = write!(html, "<tr><td>{t:.3} s</td><td>{}</td></tr>", esc(e));
    }
    html += "</table>";
    // the data, for scripts; `</` cannot occur in serde_json's output of these values except in strings: escape it
    // no `<` inside the script element at all (JSON's \u003c is the same string)
    let _ = writeln!(html, "<script type=\"application/json\" id=\"quad-report-data\">{}</script></body></html>", data.to_string().replace('<', "\\u003c"));
    let out_path = out.map(Path::to_path_buf).unwrap_or_else(|| file.with_extension("html"));
    if out_path == file {
        return Err(format!("{}: the report would overwrite its own log; give --out", file.display()));
    }
    std::fs::write(&out_path, html).map_err(|e| format!("{}: {e}", out_path.display()))?;
    Ok(format!("{}: {n} cycles, {} events → {}", file.display(), events.len(), out_path.display()))
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// An SVG line plot (gaps where a value is not finite).
fn plot(t: &[f64], lines: &[(Vec<f64>, &str, bool)], label: &str) -> String {
    let (w, h, pad) = (1000.0, 220.0, 40.0);
    let (t0, t1) = (t.first().copied().unwrap_or(0.0), t.last().copied().unwrap_or(1.0).max(t.first().copied().unwrap_or(0.0) + 1e-9));
    let vals = lines.iter().flat_map(|l| l.0.iter().copied()).filter(|v| v.is_finite());
    let (mut lo, mut hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        hi = lo + 1.0;
    }
    let x = |v: f64| pad + (v - t0) / (t1 - t0) * (w - 2.0 * pad);
    let y = |v: f64| h - pad + (v - lo) / (hi - lo) * -(h - 2.0 * pad);
    let mut s = format!("<p class=\"l\">{}</p><svg width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\">", esc(label));
    let _ = write!(
        s,
        "<text x=\"2\" y=\"{:.0}\" class=\"l\">{hi:.3}</text><text x=\"2\" y=\"{:.0}\" class=\"l\">{lo:.3}</text><text x=\"{pad}\" y=\"{:.0}\" class=\"l\">{t0:.2} s</text><text x=\"{:.0}\" y=\"{:.0}\" class=\"l\">{t1:.2} s</text>",
        pad,
        h - pad,
        h - 8.0,
        w - pad - 40.0,
        h - 8.0
    );
    for (vals, color, dashed) in lines {
        let mut d = String::new();
        let mut pen = false;
        for (tt, v) in t.iter().zip(vals) {
            if v.is_finite() {
                let _ = write!(d, "{}{:.1},{:.1} ", if pen { "L" } else { "M" }, x(*tt), y(*v));
                pen = true;
            } else {
                pen = false;
            }
        }
        let _ = write!(s, "<path d=\"{d}\" fill=\"none\" stroke=\"{color}\" stroke-width=\"1.2\"{}/>", if *dashed { " stroke-dasharray=\"4 3\"" } else { "" });
    }
    s + "</svg>"
}

fn histogram(bins: &[u64], lo: f64, hi: f64) -> String {
    let (w, h, pad) = (1000.0, 200.0, 40.0);
    let max = bins.iter().copied().max().unwrap_or(1).max(1) as f64;
    let bw = (w - 2.0 * pad) / bins.len() as f64;
    let mut s = format!("<svg width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\">");
    for (i, &b) in bins.iter().enumerate() {
        let bh = b as f64 / max * (h - 2.0 * pad);
        let _ = write!(s, "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#1f77b4\"><title>{b}</title></rect>", pad + i as f64 * bw, h - pad - bh, bw - 1.0);
    }
    let _ = write!(s, "<text x=\"{pad}\" y=\"{:.0}\" class=\"l\">{lo:.0} µs</text><text x=\"{:.0}\" y=\"{:.0}\" class=\"l\">{hi:.0} µs</text></svg>", h - 10.0, w - pad - 50.0, h - 10.0);
    s
}
