"""Read a cdp run log with the official MCAP reader (PyPI `mcap`), knowing
nothing of cdp but what the file itself documents, and report as JSON.

stdin: {"path": "run.mcap", "seeking": true} or {"paths": [...], "seeking": false}
  seeking true: the indexed reader (needs the summary a finished file has);
  false: the streaming reader, which stops at the end of the last complete record.
  paths: the segments of one log (run.mcap, run.1.mcap, ...: a recorder
  restarted), read in order as one; how each earlier one ended is reported.
stdout: channels (schema name and encodings), counts per topic, the metadata,
the transitions decoded with the layout their schema publishes (per actor:
batches, sequence numbers contiguous, transitions), the policy weights
checked against their FNV-1a checksum, a few JSON messages, and each actor's
statuses in order ("actor_statuses": per actor id, [log time in s, env steps,
policy version] of each).
"""
import json
import struct
import sys

from mcap.reader import NonSeekingReader, SeekingReader
from mcap.exceptions import McapError


def fnv1a(payload: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in payload:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def header_fields(layout: dict, data: bytes) -> dict:
    out = {}
    for f in layout["header"]:
        t, off = f["type"], f["offset"]
        if t == "u32":
            out[f["name"]] = struct.unpack_from("<I", data, off)[0]
        elif t == "u64":
            out[f["name"]] = struct.unpack_from("<Q", data, off)[0]
        elif t == "f32":
            out[f["name"]] = struct.unpack_from("<f", data, off)[0]
        elif t == "u32[8]":
            out[f["name"]] = list(struct.unpack_from("<8I", data, off))
        else:
            raise ValueError(f"unknown field type {t}")
    return out


def take(schema, channel, message, report, layouts):
    topic = channel.topic
    if topic not in report["channels"]:
        report["channels"][topic] = {
            "schema": schema.name if schema else None,
            "schema_encoding": schema.encoding if schema else None,
            "message_encoding": channel.message_encoding,
        }
    if schema and topic not in layouts:
        if schema.encoding == "cdp-layout":
            layouts[topic] = json.loads(schema.data)
        elif schema.encoding == "jsonschema":
            json.loads(schema.data)  # a valid JSON document
    report["counts"][topic] = report["counts"].get(topic, 0) + 1
    data = message.data
    if topic == "/transitions":
        h = header_fields(layouts[topic], data)
        n, o, a, s = h["count"], h["obs_dim"], h["act_dim"], h["state_dim"]
        words = (len(data) - layouts[topic]["header_bytes"]) // 4
        assert words == 4 * n + n * (2 * o + a + s) + n, (words, h)
        key = f'{h["actor"]}/{h["incarnation"]}'
        st = report["actors"].setdefault(key, {"batches": 0, "transitions": 0, "contiguous": True, "next": 0, "gaps": [], "last_time": None})
        if h["seq"] != st["next"]:
            st["contiguous"] = False
            seconds = (message.log_time - st["last_time"]) / 1e9 if st["last_time"] is not None else None
            st["gaps"].append({"from_seq": st["next"], "missing": h["seq"] - st["next"], "seconds": seconds})
        st["next"] = h["seq"] + 1
        st["last_time"] = message.log_time
        st["batches"] += 1
        st["transitions"] += n
    elif topic == "/policy/weights":
        h = header_fields(layouts[topic], data)
        payload = data[layouts[topic]["header_bytes"]:]
        report["weights"].append({"version": h["version"], "checksum_ok": fnv1a(payload) == h["checksum"], "words": len(payload) // 4})
    elif channel.message_encoding == "json":
        body = json.loads(data)
        report["json"].setdefault(topic, []).append(body)
        if topic == "/status/actor":
            row = [message.log_time / 1e9, body["env_steps"], body["policy_version"]]
            report["actor_statuses"].setdefault(str(body["actor"]), []).append(row)
        if topic == "/queries":
            report.setdefault("query_ids", set()).add(body["id"])
        if topic == "/labels" and "Answer" in body:
            report.setdefault("answers", {})[str(body["Answer"]["query"])] = body["Answer"]["answer"]


def main():
    cfg = json.load(sys.stdin)
    paths = cfg.get("paths") or [cfg["path"]]
    report = {"counts": {}, "channels": {}, "actors": {}, "actor_statuses": {}, "weights": [], "json": {}, "ended_early": None, "segments": len(paths), "segment_ends": []}
    layouts = {}
    for i, path in enumerate(paths):
        f = open(path, "rb")
        reader = SeekingReader(f, validate_crcs=True) if cfg["seeking"] else NonSeekingReader(f, validate_crcs=True)
        ended = None
        try:
            # File order (log-time order would read the whole file before the first message).
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                take(schema, channel, message, report, layouts)
        except McapError as e:
            ended = f"{type(e).__name__}: {e}"
        except struct.error as e:
            ended = f"struct: {e}"
        if i + 1 == len(paths):
            report["ended_early"] = ended
        else:
            report["segment_ends"].append(ended)
    if cfg["seeking"]:
        summary = reader.get_summary()
        report["statistics_messages"] = summary.statistics.message_count if summary and summary.statistics else None
        report["metadata"] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    # Keep the report small: the first and last of each JSON topic.
    report["json"] = {t: {"first": v[0], "last": v[-1], "all_if_small": v if len(v) <= 8 else None} for t, v in report["json"].items()}
    report["query_ids"] = sorted(report.get("query_ids", ()))
    for st in report["actors"].values():
        del st["last_time"]
    json.dump(report, sys.stdout)


main()
