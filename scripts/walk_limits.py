#!/usr/bin/env python3
"""How far past the walking targets each gait goes before it falls: runs
`quadd run --sim --lockstep` over sweeps of speed, push, slope and payload and
prints one Markdown table row per run, scored by the simulator's truth (the
summary's truth_start/truth_end, fell, limits_violated). BENCHMARKS.md's
"Walking" tables are this script's output.

    cargo build -p quadd && python3 scripts/walk_limits.py [--quadd target/debug/quadd] [--only trot-speed,...]

Standard library only; each run takes a few seconds of simulated-time-as-fast-as-possible.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def scenario(gait, v, walk_s, world="", push=None, push_at=None, stand_only=False):
    """Stand at 0.5 s, walk from 5 s for walk_s, stop, stand 5 s; an optional push."""
    lines = [f"duration = {5.0 + walk_s + 5.0}"]
    if world:
        lines += ["[world]", world]
    lines += ["[[at]]", "t = 0.5", 'do = "stand"']
    entries = []
    if not stand_only:
        entries.append((5.0, f'do = "walk"\ngait = "{gait}"\nvelocity = [{v[0]}, {v[1]}, {v[2]}]'))
        entries.append((5.0 + walk_s, 'do = "stop"'))
    if push is not None:
        entries.append((push_at, f"push = {{ force = [0.0, {push}, 0.0], seconds = 0.2 }}"))
    for t, body in sorted(entries):
        lines += ["[[at]]", f"t = {t}", body]
    return "\n".join(lines) + "\n"


def fast_config(d):
    """The shipped configuration with the operator's speed bound raised to what the trot's
    timing and reach allow (0.96 m/s), so that the sweep finds where the robot, not the bound, gives out."""
    src = open(os.path.join(ROOT, "config/quad_v2.toml")).read()
    old = "max_velocity = [0.5, 0.25, 1.0]"
    if old not in src:
        sys.exit("config/quad_v2.toml: teleop.max_velocity is not the one this script raises")
    with open(os.path.join(d, "quad_v2.toml"), "w") as f:
        f.write(src.replace(old, "max_velocity = [1.0, 0.5, 2.0]"))
    with open(os.path.join(ROOT, "config/quad_v2.urdf")) as u, open(os.path.join(d, "quad_v2.urdf"), "w") as f:
        f.write(u.read())
    return os.path.join(d, "quad_v2.toml")


def run(quadd, text, config=None):
    with tempfile.TemporaryDirectory() as d:
        s, j = os.path.join(d, "s.toml"), os.path.join(d, "s.json")
        with open(s, "w") as f:
            f.write(text)
        cfg = ["--config", config] if config else []
        r = subprocess.run([quadd, "run", *cfg, "--sim", "--lockstep", "--quiet", "--scenario", s, "--summary-json", j], cwd=ROOT, capture_output=True, text=True)
        if not os.path.exists(j):
            sys.exit(f"quadd failed: {r.stderr}")
        with open(j) as f:
            return json.load(f)


def seg(v, t0):
    return next(s for s in v["segments"] if abs(s["t0"] - t0) < 1e-9)


def walked(s):
    a, b = s["truth_start"], s["truth_end"]
    d = math.hypot(b[0] - a[0], b[1] - a[1])
    return d / (s["t1"] - s["t0"])


def verdict(v):
    if v["fell"]:
        return f"**falls** at {v['fell_at']:.1f} s"
    if v["faults"]:
        return f"**fault**: {v['faults'][0]['cause']}"
    if v["limits_violated"]:
        return f"**{v['limits_violated']} frames outside the limits**"
    return "no fall"


def fmt(x, p=3):
    return "–" if x is None else f"{x:.{p}f}"


def walk_row(label, v, t0=5.0):
    s = seg(v, t0)
    return f"| {label} | {walked(s):.3f} | {fmt(s['cost_of_transport'], 2)} | {fmt(s['min_margin_k_m'])} | {fmt(s['min_static_margin_m'])} | {s['max_tilt_rad']:.3f} | {s['touchdowns_early']}/{s['touchdowns_late']} | {verdict(v)} |"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quadd", default=os.environ.get("QUADD", os.path.join(ROOT, "target/debug/quadd")))
    ap.add_argument("--only", default="")
    a = ap.parse_args()
    only = set(filter(None, a.only.split(",")))
    want = lambda k: not only or k in only
    head = "| run | speed (m/s, truth) | cost of transport | min K (m) | min static margin (m) | max tilt (rad) | touchdowns early/late | result |\n|---|---|---|---|---|---|---|---|"

    if want("trot-speed"):
        print("Trot, forward, 20 s on flat ground (teleop.max_velocity raised to 1 m/s for the sweep):\n\n" + head)
        with tempfile.TemporaryDirectory() as d:
            cfg = fast_config(d)
            for v in (0.5, 0.6, 0.7, 0.8, 0.9, 0.96):
                print(walk_row(f"trot {v} m/s", run(a.quadd, scenario("trot", (v, 0, 0), 20.0), cfg)))
        print()
    if want("crawl-speed"):
        print("Crawl, forward, 30 s on flat ground:\n\n" + head)
        for v in (0.05, 0.08, 0.1, 0.12, 0.137):
            print(walk_row(f"crawl {v} m/s", run(a.quadd, scenario("crawl", (v, 0, 0), 30.0))))
        print()
    if want("terrain"):
        print("Trot 0.3 m/s and crawl 0.1 m/s, 15 s (slope: positive is downhill walking +x):\n\n" + head)
        for gait, v in (("trot", 0.3), ("crawl", 0.1)):
            for world in ("slope_deg = 5.0", "slope_deg = -5.0", "slope_deg = 2.0", "slope_deg = -10.0", "slope_deg = 10.0", "payload_kg = 2.0", "payload_kg = 4.0", "friction = 0.5", "friction = 0.3"):
                print(walk_row(f"{gait}, {world}", run(a.quadd, scenario(gait, (v, 0, 0), 15.0, world))))
        print()
    if want("push"):
        print("Lateral push of 0.2 s at the chassis, standing and trotting at 0.3 m/s:\n")
        print("| run | max tilt (rad) | steps in the push's segment | min K (m) | result |\n|---|---|---|---|---|")
        for f in (50, 80, 100, 120):
            v = run(a.quadd, scenario("trot", (0, 0, 0), 0.0, push=f, push_at=6.0, stand_only=True))
            s = seg(v, 6.0)
            print(f"| standing, {f} N | {s['max_tilt_rad']:.3f} | {s['steps']} | {fmt(s['min_margin_k_m'])} | {verdict(v)} |")
        for f in (50, 80, 100, 120, 150):
            v = run(a.quadd, scenario("trot", (0.3, 0, 0), 15.0, push=f, push_at=10.0))
            s = seg(v, 10.0)
            print(f"| trot 0.3 m/s, {f} N | {s['max_tilt_rad']:.3f} | {s['steps']} | {fmt(s['min_margin_k_m'])} | {verdict(v)} |")
        print()


if __name__ == "__main__":
    main()
