#!/usr/bin/env python3
"""The fleet's cost to the loop, and its latencies, across a veth pair between two network
namespaces (root). Interleaved 10 s supervised runs at 1 kHz, the supervisor in namespace A:
  - off:        no Zenoh flag (Zenoh stays off);
  - unwatched:  --zenoh-listen, and nobody subscribed;
  - watched:    --zenoh-listen, `tightloop watch --json` connected from namespace B, and a
                `set-case 1` command sent from B each second (its round trip measured).
Reported per round: the miss ratio and skips (the loop's side), the status stream's latency
(CLOCK_MONOTONIC at the watcher less the status's own stamp: one host, one clock) and the
commands' round trips.

Needs cargo build --release. Run nothing else meanwhile.
Usage: python3 bench/fleet/ab.py [--rounds 3] [--seconds 10]
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import abrun  # noqa: E402  (bench/abrun.py: the rounds and the results file)
TIGHTLOOP = str(ROOT / "target" / "release" / "tightloop")
A, B = "tlbench-a", "tlbench-b"


def sh(*args, check=True):
    return subprocess.run(args, check=check, capture_output=True, text=True)


def link_up():
    for ns in (A, B):
        sh("ip", "netns", "del", ns, check=False)
    sh("ip", "netns", "add", A)
    sh("ip", "netns", "add", B)
    sh("ip", "link", "add", "tlbva", "type", "veth", "peer", "name", "tlbvb")
    sh("ip", "link", "set", "tlbva", "netns", A)
    sh("ip", "link", "set", "tlbvb", "netns", B)
    sh("ip", "-n", A, "addr", "add", "10.77.0.1/24", "dev", "tlbva")
    sh("ip", "-n", B, "addr", "add", "10.77.0.2/24", "dev", "tlbvb")
    for ns, dev in ((A, "tlbva"), (B, "tlbvb")):
        sh("ip", "-n", ns, "link", "set", dev, "up")
        sh("ip", "-n", ns, "link", "set", "lo", "up")


def link_down():
    for ns in (A, B):
        sh("ip", "netns", "del", ns, check=False)


def pct(values, q):
    if not values:
        return None
    s = sorted(values)
    return s[max(0, -(-len(s) * q // 100) - 1)]


def one(variant, seconds, tmp, r):
    prefix = f"tl-fleet-ab-{os.getpid()}-{variant}-{r}"
    out = Path(tmp) / f"{variant}-{r}"
    cmd = ["ip", "netns", "exec", A, TIGHTLOOP, "run", "--duration", str(seconds), "--quiet", "--prefix", prefix,
           "--out", str(out)]
    if variant != "off":
        cmd += ["--zenoh-listen", "tcp/10.77.0.1:7447"]
    sup = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    latencies, round_trips = [], []
    if variant == "watched":
        watcher = subprocess.Popen(["ip", "netns", "exec", B, TIGHTLOOP, "watch", "--zenoh-connect",
                                    "tcp/10.77.0.1:7447", "--json", "--seconds", str(seconds + 4)],
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        host = platform.node()
        time.sleep(2)
        for _ in range(int(seconds) - 4):
            c = subprocess.run(["ip", "netns", "exec", B, TIGHTLOOP, "command", "--to", f"{host}/{prefix}", "--as",
                                "bench", "--zenoh-connect", "tcp/10.77.0.1:7447", "set-case", "1"],
                               capture_output=True, text=True)
            if c.returncode == 0:
                round_trips.append(json.loads(c.stdout)["round_trip_ns"])
            time.sleep(0.5)
        out_text, _ = watcher.communicate(timeout=seconds + 30)
        seen = set()
        for line in out_text.splitlines():
            v = json.loads(line)
            if v.get("prefix") == prefix and v.get("status_t_ns") and (v["status_t_ns"], v["received_ns"]) not in seen:
                seen.add((v["status_t_ns"], v["received_ns"]))
                latencies.append(v["received_ns"] - v["status_t_ns"])
    sup.wait(timeout=seconds + 120)
    report = json.loads((out / "report.json").read_text())
    return {
        "variant": variant, "round": r,
        "miss_ratio": report["miss_ratio"], "deadline_misses": report["deadline_misses"],
        "skipped_cycles": report["skipped_cycles"], "cycles": report["cycles"],
        "latency_p99_ns": report["latency_ns"]["p99"],
        "status_latency_ns": {"count": len(latencies), "p50": pct(latencies, 50), "max": max(latencies, default=None)},
        "command_round_trip_ns": {"count": len(round_trips), "p50": pct(round_trips, 50),
                                  "max": max(round_trips, default=None)},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / f"results-fleet-{time.strftime('%Y-%m-%d')}.json")
    a = ap.parse_args()
    if os.getuid() != 0:
        sys.exit("network namespaces need root")
    variants = ["off", "unwatched", "watched"]
    link_up()
    try:
        with tempfile.TemporaryDirectory(prefix="tl-fleet-ab-") as tmp:
            rows = abrun.interleaved(variants, a.rounds, lambda variant, r: one(variant, a.seconds, tmp, r))
    finally:
        link_down()
    abrun.write_results(a.out, "the fleet's cost and latencies: 1 kHz supervised runs, Zenoh off / on unwatched / on watched "
                "across a veth pair between two network namespaces", "python3 bench/fleet/ab.py", rows)


if __name__ == "__main__":
    main()
