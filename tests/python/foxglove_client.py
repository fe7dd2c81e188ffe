"""An independent Foxglove WebSocket client, written from the published
protocol spec (foxglove/ws-protocol docs/spec.md), not from the server's code.

Usage: foxglove_client.py URL [--seconds S] [--subscribe all|none]
                           [--subprotocol NAME]

Connects offering one subprotocol, `foxglove.sdk.v1` by default (the Foxglove
SDK's name for the v1 protocol) or `foxglove.websocket.v1` (the spec's own
name, the one Lichtblick and ws-protocol clients offer), retrying until the
server is up, and reports an error if the server chose another. It reads
`serverInfo` and every `advertise`, subscribes to each advertised channel,
and decodes every binary MessageData frame (opcode 0x01, subscription id u32
LE, log time u64 LE, payload):

- `cdr` payloads with a `ros2msg` schema through mcap-ros2-support's
  decoders, built from the schema text the server advertised;
- `json` payloads as JSON.

It stops when the server closes the connection or after S seconds, and
prints a JSON summary: per topic the encoding, schema, when it was
advertised and when its first message came (seconds after the connection
opened), and how many came; plus any protocol errors.
"""

import argparse
import json
import struct
import sys
import time

from mcap_ros2._dynamic import generate_dynamic
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def connect_retrying(url, subprotocol, deadline):
    while True:
        try:
            return connect(url, subprotocols=[subprotocol], max_size=None, open_timeout=5)
        except (OSError, TimeoutError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=600)
    ap.add_argument("--subscribe", choices=["all", "none"], default="all")
    ap.add_argument("--subprotocol", choices=SUBPROTOCOLS, default=SUBPROTOCOLS[0])
    a = ap.parse_args()
    deadline = time.monotonic() + a.seconds
    ws = connect_retrying(a.url, a.subprotocol, time.monotonic() + 30)
    t0 = time.monotonic()
    errors = []
    server_info = None
    channels = {}  # id -> summary
    subs = {}  # subscription id -> channel id
    decoders = {}  # channel id -> callable(bytes)
    if ws.subprotocol != a.subprotocol:
        errors.append(f"server chose subprotocol {ws.subprotocol!r}")
    try:
        while time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            now = round(time.monotonic() - t0, 3)
            if isinstance(frame, str):
                msg = json.loads(frame)
                op = msg.get("op")
                if op == "serverInfo":
                    server_info = msg
                elif op == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        for key in ("id", "topic", "encoding", "schemaName", "schema"):
                            if key not in ch:
                                errors.append(f"advertised channel without {key}: {ch}")
                        channels[ch["id"]] = {
                            "topic": ch["topic"],
                            "encoding": ch["encoding"],
                            "schema_name": ch["schemaName"],
                            "schema_encoding": ch.get("schemaEncoding"),
                            "advertised_s": now,
                            "first_message_s": None,
                            "messages": 0,
                            "bytes": 0,
                        }
                        if ch["encoding"] == "cdr" and ch.get("schemaEncoding") == "ros2msg":
                            try:
                                decoders[ch["id"]] = generate_dynamic(ch["schemaName"], ch["schema"])[
                                    ch["schemaName"]
                                ]
                            except Exception as e:  # noqa: BLE001 - report, do not crash
                                errors.append(f"{ch['topic']}: schema does not parse: {e}")
                        elif ch["encoding"] == "json":
                            decoders[ch["id"]] = json.loads
                        else:
                            errors.append(f"{ch['topic']}: unexpected encoding {ch['encoding']}")
                        new.append(ch["id"])
                    if a.subscribe == "all" and new:
                        start = len(subs)
                        req = [{"id": start + i, "channelId": cid} for i, cid in enumerate(new)]
                        for r in req:
                            subs[r["id"]] = r["channelId"]
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": req}))
                elif op == "unadvertise":
                    pass
                elif op == "status":
                    if msg.get("level", 0) >= 2:
                        errors.append(f"server error status: {msg.get('message')}")
            else:
                if len(frame) < 13 or frame[0] != 0x01:
                    if frame and frame[0] == 0x02:  # Time
                        continue
                    errors.append(f"binary frame opcode {frame[:1].hex()} of {len(frame)} bytes")
                    continue
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                payload = frame[13:]
                cid = subs.get(sub_id)
                if cid is None:
                    errors.append(f"message for unknown subscription {sub_id}")
                    continue
                ch = channels[cid]
                try:
                    decoders[cid](payload)
                except Exception as e:  # noqa: BLE001
                    errors.append(f"{ch['topic']}: message does not decode: {e}")
                if log_time < 1_600_000_000 * 10**9:
                    errors.append(f"{ch['topic']}: log time {log_time} is not a Unix time in ns")
                ch["messages"] += 1
                ch["bytes"] += len(payload)
                if ch["first_message_s"] is None:
                    ch["first_message_s"] = now
    except ConnectionClosed:
        pass
    finally:
        try:
            ws.close()
        except Exception:  # noqa: BLE001
            pass
    if server_info is None:
        errors.append("no serverInfo")
    print(
        json.dumps(
            {
                "server": server_info and server_info.get("name"),
                "subprotocol": ws.subprotocol,
                "seconds": round(time.monotonic() - t0, 3),
                "channels": {c["topic"]: c for c in channels.values()},
                "errors": errors[:20],
            }
        )
    )
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
