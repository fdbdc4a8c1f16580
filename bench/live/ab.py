#!/usr/bin/env python3
"""The live view's cost to the loop: interleaved 10 s supervised runs at 1 kHz, side by side in
one run of this script:
  - off:     no --foxglove;
  - served:  --foxglove, and no client;
  - client:  --foxglove, a WebSocket client on Foxglove's protocol subscribed to every topic,
             reading all it is sent;
  - slow:    --foxglove, a client subscribed to every topic that reads nothing after the
             subscription (its socket fills; the server's queue for it drops its oldest);
  - churn:   --foxglove, a client that connects, subscribes to every topic, reads for 0.5 s
             and goes, again and again.
Per run: the miss ratio, skips and the loop's latency p99 from report.json, and what the
client received.

Needs `cargo build --release` and a Python with `websockets` (the test venv has it:
target/python-venv/bin/python bench/live/ab.py). Run nothing else meanwhile.
"""

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import websockets

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import abrun  # noqa: E402  (bench/abrun.py: the rounds and the results file)
TIGHTLOOP = str(ROOT / "target" / "release" / "tightloop")
VARIANTS = ["off", "served", "client", "slow", "churn"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def session(url, read_for, stop, count):
    """One client: connect, subscribe to every channel, then read for `read_for` s (None:
    until `stop`; 0: read nothing), counting the messages in `count`. False if it never
    connected."""
    until = time.monotonic() + 20
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, close_timeout=0.2)
            break
        except OSError:
            if time.monotonic() > until or stop.is_set():
                return False
            await asyncio.sleep(0.05)
    try:
        async with ws:
            channels = []
            while not channels:
                op = json.loads(await ws.recv())
                if op.get("op") == "advertise":
                    channels = op["channels"]
            subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            end = time.monotonic() + (1e9 if read_for is None else read_for)
            while time.monotonic() < end and not stop.is_set():
                if read_for == 0:
                    await asyncio.sleep(0.1)
                    continue
                try:
                    m = await asyncio.wait_for(ws.recv(), timeout=0.2)
                    count["messages"] += isinstance(m, bytes)
                except asyncio.TimeoutError:
                    pass
    except websockets.exceptions.ConnectionClosed:
        pass  # the run ended: what came before counts
    return True


async def client(variant, url, stop):
    count = {"messages": 0, "sessions": 0}
    read_for = {"churn": 0.5, "slow": 0}.get(variant)
    while not stop.is_set():
        if not await session(url, read_for, stop, count):
            break
        count["sessions"] += 1
        if variant != "churn":
            break
    return count


def one(variant, seconds, tmp, r):
    prefix = f"tl-live-ab-{os.getpid()}-{variant}-{r}"
    out = Path(tmp) / f"{variant}-{r}"
    port = free_port()
    cmd = [TIGHTLOOP, "run", "--duration", str(seconds), "--quiet", "--prefix", prefix, "--out", str(out)]
    if variant != "off":
        cmd += ["--foxglove", f"127.0.0.1:{port}"]
    sup = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen, stop = {}, threading.Event()
    worker = None
    if variant in ("client", "slow", "churn"):
        worker = threading.Thread(target=lambda: seen.update(asyncio.run(client(variant, f"ws://127.0.0.1:{port}", stop))))
        worker.start()
    sup.wait(timeout=seconds + 120)
    stop.set()
    if worker:
        worker.join(timeout=30)
    report = json.loads((out / "report.json").read_text())
    return {
        "variant": variant, "round": r,
        "miss_ratio": report["miss_ratio"], "deadline_misses": report["deadline_misses"],
        "skipped_cycles": report["skipped_cycles"], "cycles": report["cycles"],
        "lost_samples": report["lost_samples"], "latency_p99_ns": report["latency_ns"]["p99"],
        "by_cause": {c: v["count"] for c, v in report["misses_by_cause"].items() if v["count"]},
        "by_explanation": {e: n for e, n in report["misses_by_explanation"].items() if n},
        "client": seen or None,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / f"results-live-{time.strftime('%Y-%m-%d')}.json")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="tl-live-ab-") as tmp:
        rows = abrun.interleaved(VARIANTS, a.rounds, lambda variant, r: one(variant, a.seconds, tmp, r))
    abrun.write_results(a.out, "the live Foxglove server's cost to the loop: 1 kHz supervised runs, off / served without a client / "
                "a client reading all / a client reading nothing / clients coming and going", "bench/live/ab.py", rows)


if __name__ == "__main__":
    main()
