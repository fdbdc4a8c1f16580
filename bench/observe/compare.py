#!/usr/bin/env python3
"""`tightloop observe` against cyclictest's own histogram, and what observing costs it.

For each rate, cyclictest (rt-tests) runs under `tightloop observe` with its histogram on;
per measurement thread, cyclictest's p50, p99, p99.9, max and count over 100 us (from its
1-us histogram) are set beside observe's (from observe.json). Then cyclictest runs alone and
under observe, interleaved, ROUNDS times each, and its p99 and max are compared: the cost of
observing. Needs root and cyclictest. Writes one JSON file (argv[1]) and prints a table.

    python3 bench/observe/compare.py bench/results-observe-DATE.json [tightloop binary]
"""
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

OUT = sys.argv[1] if len(sys.argv) > 1 else "results-observe.json"
TIGHTLOOP = sys.argv[2] if len(sys.argv) > 2 else "target/release/tightloop"
RATES = [(1000, 1000, 10000), (10000, 100, 50000)]  # (Hz, interval us, loops)
ROUNDS = 3
THRESHOLD_US = 100


def parse_cyclictest(stdout, threads):
    """Per thread: the histogram's percentiles (us), max and count over the threshold."""
    hist = [[] for _ in range(threads)]
    summary = {}
    for line in stdout.splitlines():
        if line.startswith("#"):
            if ":" in line:
                key, _, values = line[1:].partition(":")
                summary[key.strip()] = [int(v) for v in values.split() if v.lstrip("-").isdigit()]
            continue
        parts = line.split()
        if len(parts) == threads + 1 and all(p.isdigit() for p in parts):
            for t in range(threads):
                hist[t].append((int(parts[0]), int(parts[t + 1])))
    out = []
    for t in range(threads):
        total = sum(c for _, c in hist[t]) + summary.get("Histogram Overflows", [0] * threads)[t]

        def q(p):
            need, acc = p * total, 0
            for us, c in hist[t]:
                acc += c
                if acc >= need:
                    return us
            return None

        out.append({
            "cycles": total,
            "p50_us": q(0.5), "p99_us": q(0.99), "p999_us": q(0.999),
            "max_us": summary["Max Latencies"][t],
            "over_threshold": sum(c for us, c in hist[t] if us > THRESHOLD_US)
                + summary.get("Histogram Overflows", [0] * threads)[t],
        })
    return out


def cyclictest_args(interval, loops, threads):
    return ["cyclictest", "-m", "-q", f"-t{threads}", "-p50", f"-i{interval}", f"-l{loops}", "-h20000"]


def observed(interval, loops, threads):
    d = tempfile.mkdtemp(prefix="observe-bench-")
    cmd = [TIGHTLOOP, "observe", "--quiet", "--threshold", f"{THRESHOLD_US}us", "--out", d, "--"]
    p = subprocess.run(cmd + cyclictest_args(interval, loops, threads), capture_output=True, text=True, check=True)
    report = json.load(open(os.path.join(d, "observe.json")))
    ours = sorted(
        (t for t in report["threads"]
         if t["wake"] == "timer" and t["period_ns"] and abs(t["period_ns"] - interval * 1000) < interval * 100),
        key=lambda t: t["tid"])
    return parse_cyclictest(p.stdout, threads), ours, report


def alone(interval, loops, threads):
    p = subprocess.run(cyclictest_args(interval, loops, threads), capture_output=True, text=True, check=True)
    return parse_cyclictest(p.stdout, threads)


def main():
    results = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.node()} {platform.release()}, {os.cpu_count()} CPUs",
        "cyclictest": subprocess.run(["cyclictest", "--help"], capture_output=True, text=True).stdout.splitlines()[0:1],
        "settings": "cyclictest -m -q -t2 -p50 (FIFO 50, no pinning), histogram 1 us bins; observe default",
        "comparison": [],
        "cost": [],
    }
    print(f"{'rate':>6} {'thread':>6} {'cycles c/o':>13} {'p50 c/o us':>12} {'p99 c/o us':>12} {'p99.9 c/o us':>14} {'max c/o us':>14} {'>100us c/o':>11} {'holes':>5}")
    for hz, interval, loops in RATES:
        theirs, ours, report = observed(interval, loops, 2)
        for i, (c, o) in enumerate(zip(theirs, ours)):
            l = o["latency_ns"]
            row = {
                "rate_hz": hz, "thread": i, "tid": o["tid"],
                "cyclictest": c,
                "observe": {"cycles": o["cycles"], "skipped": o["skipped"], "p50_us": l["p50"] / 1e3, "p99_us": l["p99"] / 1e3,
                            "p999_us": l["p999"] / 1e3, "max_us": l["max"] / 1e3, "over_threshold": o["over_threshold"],
                            "unseen_switch_ins": o["unseen_switch_ins"]},
                "observe_bad_cycles_by_explanation": o["bad_cycles_by_explanation"],
            }
            results["comparison"].append(row)
            ob = row["observe"]
            print(f"{hz:>6} {i:>6} {c['cycles']:>6}/{ob['cycles']:<6} {c['p50_us']:>5}/{ob['p50_us']:<6.1f} {c['p99_us']:>5}/{ob['p99_us']:<6.1f} "
                  f"{c['p999_us']:>6}/{ob['p999_us']:<7.1f} {c['max_us']:>6}/{ob['max_us']:<7.1f} {c['over_threshold']:>5}/{ob['over_threshold']:<5} {ob['unseen_switch_ins']:>5}")
        results.setdefault("record", []).append({"rate_hz": hz, "kernel_record": report["kernel_record"], "observer_cpu_ns": report["observer_cpu_ns"], "seconds": report["seconds"]})
    # The cost: cyclictest alone and observed, interleaved (1 kHz, one thread, 5 s each).
    for r in range(ROUNDS):
        a = alone(1000, 5000, 1)[0]
        o = observed(1000, 5000, 1)[0][0]
        results["cost"].append({"round": r, "alone": a, "observed": o})
        print(f"cost round {r}: cyclictest alone p99 {a['p99_us']} us max {a['max_us']} us; observed p99 {o['p99_us']} us max {o['max_us']} us")
    json.dump(results, open(OUT, "w"), indent=1)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
