"""Reads a quad log with the MCAP project's own Python reader (pip `mcap`),
validating every CRC (chunks, attachments, the data section), and prints what
it found as JSON: per-topic counts and encodings, schema names, attachments,
metadata, and the cycle numbers of the /quad/cycle frames (their first 16
bytes: magic "QCYC", layout version, cycle number, little-endian).

Used by tests/log_replay.rs as the independent reader; exits non-zero on any
error the reader raises."""
import json
import struct
import sys

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import DataEnd, Attachment, Metadata

path = sys.argv[1]
out = {"topics": {}, "schemas": {}, "attachments": {}, "metadata": {}, "cycles": [], "data_end": False}

# 1. the streaming reader, CRCs on: every record, chunk and attachment, and the data section's CRC
with open(path, "rb") as f:
    for record in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
        if isinstance(record, DataEnd):
            out["data_end"] = True
        elif isinstance(record, Attachment):
            out["attachments"][record.name] = len(record.data)
        elif isinstance(record, Metadata):
            out["metadata"][record.name] = dict(record.metadata)

# 2. the indexed reader: summary, channels, messages in log-time order
with open(path, "rb") as f:
    reader = make_reader(f, validate_crcs=True)
    summary = reader.get_summary()
    out["summary_messages"] = summary.statistics.message_count if summary and summary.statistics else None
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        t = out["topics"].setdefault(channel.topic, {"count": 0, "encoding": channel.message_encoding})
        t["count"] += 1
        if schema is not None:
            out["schemas"][channel.topic] = schema.name
        if channel.topic == "/quad/cycle":
            magic, version, cycle = struct.unpack_from("<4sIQ", message.data, 0)
            assert magic == b"QCYC", magic
            out["cycles"].append(cycle)
            out["frame_bytes"] = len(message.data)
            out["frame_version"] = version

c = out["cycles"]
out["cycle_count"] = len(c)
out["consecutive"] = all(b == a + 1 for a, b in zip(c, c[1:]))
out["first_cycle"] = c[0] if c else None
out["last_cycle"] = c[-1] if c else None
del out["cycles"]
print(json.dumps(out))
