#!/usr/bin/env python3
"""An independent client of `quadd log --live`: the Foxglove WebSocket
protocol (foxglove.sdk.v1, the Foxglove app's; formerly foxglove.websocket.v1) through the
`websockets` library, not foxglove's SDK. Subscribes to every channel the
server advertises for a few seconds and prints, as JSON, what it saw: the
advertisements, and per topic the message count, sizes, timestamps and a
sample (text channels whole, binary ones as their first bytes in hex).

    foxglove_live_check.py ws://127.0.0.1:PORT SECONDS
"""
import json
import struct
import sys
import time

from websockets.sync.client import connect

url, seconds = sys.argv[1], float(sys.argv[2])
out = {"server": None, "channels": [], "topics": {}}
with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None, open_timeout=10) as ws:
    subs = {}
    # the window starts with the first cycle frame (the daemon may still be starting)
    give_up = time.time() + 30
    end = None
    while time.time() < (end or give_up):
        try:
            m = ws.recv(timeout=max(0.01, (end or give_up) - time.time()))
        except TimeoutError:
            break
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "serverInfo":
                out["server"] = j
            elif j["op"] == "advertise":
                new = []
                for c in j["channels"]:
                    out["channels"].append({k: c.get(k) for k in ("id", "topic", "encoding", "schemaName", "schemaEncoding")})
                    sid = len(subs) + 1
                    subs[sid] = c
                    new.append({"id": sid, "channelId": c["id"]})
                ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            continue
        # binary: opcode 1 (message data), subscription id u32, log time u64 (ns), payload
        op = m[0]
        if op != 1:
            continue
        sid, t = struct.unpack_from("<IQ", m, 1)
        payload = m[13:]
        c = subs.get(sid)
        if c is None:
            continue
        if end is None:
            if c["topic"] != "/quad/cycle":
                continue
            end = time.time() + seconds
        s = out["topics"].setdefault(c["topic"], {"count": 0, "sizes": set(), "first_t": t, "last_t": t, "sample": None})
        s["count"] += 1
        s["sizes"].add(len(payload))
        s["last_t"] = t
        if s["sample"] is None or c["topic"] == "/quad/telemetry":
            s["sample"] = payload.decode() if c["encoding"] == "json" else payload[:16].hex()
for s in out["topics"].values():
    s["sizes"] = sorted(s["sizes"])[:8]
print(json.dumps(out))
