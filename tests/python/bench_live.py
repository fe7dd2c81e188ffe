"""The live view's cost on the demo's wall time (run by scripts/bench-live).

Runs `learner-node demo` three ways, alternating, ROUNDS times: `off` (no
live view), `live` (`--live`, no client) and `client` (`--live` and one
independent Foxglove client subscribed to every channel). Prints a JSON row
per run, then the median wall time of each way and its ratio to `off`.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def run(way, bin_dir, session):
    cmd = [os.path.join(bin_dir, "learner-node"), "demo", "--session-dir", session,
           "--control-bin", os.path.join(bin_dir, "control-node")]
    if way != "off":
        cmd.append("--live")
    row = {}
    t0 = time.monotonic()
    demo = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    client = None
    url = None
    log = []
    for line in demo.stderr:
        log.append(line)
        if way == "client" and url is None and "live view at ws://" in line:
            url = next(w for w in line.split() if w.startswith("ws://"))
            client = subprocess.Popen(
                [sys.executable, os.path.join(HERE, "foxglove_client.py"), url, "--seconds", "3600"],
                stdout=subprocess.PIPE, text=True)
    rc = demo.wait()
    for line in log:
        if "live view stopped after sending" in line:
            words = line.split()
            row["live_messages"] = int(words[words.index("sending") + 1])
            row["live_publish_ms"] = float(words[words.index("ms") - 1])
    wall = time.monotonic() - t0
    row.update({"way": way, "wall_s": round(wall, 2), "exit": rc})
    if rc != 0:
        row["log_tail"] = "".join(log[-10:])
    if client is not None:
        summary = json.loads(client.communicate(timeout=60)[0])
        chans = summary["channels"].values()
        row["client_messages"] = sum(c["messages"] for c in chans)
        row["client_mb"] = round(sum(c["bytes"] for c in chans) / 1e6, 2)
        row["client_errors"] = len(summary["errors"])
    shutil.rmtree(session, ignore_errors=True)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", default="sessions/bench-live")
    ap.add_argument("--bin", default="target/debug")
    ap.add_argument("--order", default="off,live,client", help="the first round's order (later rounds alternate)")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    walls = {"off": [], "live": [], "client": []}
    order = a.order.split(",")
    if sorted(order) != ["client", "live", "off"]:
        print("--order must name off, live and client once each", file=sys.stderr)
        return 2
    for r in range(a.rounds):
        ways = order if r % 2 == 0 else order[::-1]
        for way in ways:
            row = run(way, a.bin, os.path.join(a.out, f"{way}-{r}"))
            row["round"] = r
            print(json.dumps(row), flush=True)
            if row["exit"] != 0:
                return 1
            walls[way].append(row["wall_s"])
    med = {w: statistics.median(v) for w, v in walls.items()}
    print(json.dumps({
        "median_wall_s": med,
        "live_over_off": round(med["live"] / med["off"], 3),
        "client_over_off": round(med["client"] / med["off"], 3),
        "rounds": a.rounds,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
