#!/usr/bin/env bash
# Makes docs/report/report.svg, the README's picture of a run: the demo
# scenario in lockstep with a log, `quadd report` on it, and the page's
# figures (joint tracking of two legs, the loop-period histogram) cut out of
# its HTML into one standalone SVG.
set -euo pipefail
cd "$(dirname "$0")/../.."
t=$(mktemp -d)
quadd=${QUADD:-cargo run -q -p quadd --}  # or QUADD=target/debug/quadd
$quadd run --lockstep --quiet --log "$t/demo.mcap"
$quadd report "$t/demo.mcap" --out "$t/demo.html"
python3 - "$t/demo.html" docs/report/report.svg <<'PY'
import re, sys
html = open(sys.argv[1]).read()
# each figure: its label paragraph and its svg
figs = re.findall(r'<p class="l">([^<]*)</p>(<svg width="(\d+)" height="(\d+)"[^>]*>.*?</svg>)', html, re.S)
pick = [f for f in figs if f[0].startswith(("leg 0", "FR", "front-right", "foot"))][:2] or figs[:2]
hist = re.findall(r'(<svg width="(\d+)" height="(\d+)"[^>]*>(?:(?!<svg).)*?µs</text></svg>)', html, re.S)
parts, y, width = [], 0, 0
for label, svg, w, h in pick:
    parts.append(f'<text x="4" y="{y + 14}" class="t">{label}</text><g transform="translate(0,{y + 20})">{svg}</g>')
    y += int(h) + 28
    width = max(width, int(w))
for svg, w, h in hist[:1]:
    parts.append(f'<text x="4" y="{y + 14}" class="t">loop period</text><g transform="translate(0,{y + 20})">{svg}</g>')
    y += int(h) + 28
    width = max(width, int(w))
out = (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{y}" viewBox="0 0 {width} {y}">'
       '<style>.l{font-size:11px;font-family:sans-serif}.t{font-size:13px;font-family:sans-serif;font-weight:bold}</style>'
       f'<rect width="100%" height="100%" fill="#fff"/>{"".join(parts)}</svg>\n')
open(sys.argv[2], "w").write(out)
print(f"{sys.argv[2]}: {len(pick)} figures and the loop-period histogram")
PY
rm -rf "$t"
