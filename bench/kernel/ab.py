#!/usr/bin/env python3
"""Issue 18's A/B: what the kernel's record costs the loop, and what PM QoS at 0 buys.

Supervised runs of the default scenario through the real processes, one at a time,
interleaved (A B C D, then D C B A, ...), the same build:
  record+qos   the new defaults (kernel record on, PM QoS held at 0 us)
  qos          --no-kernel-record             (the record's cost: against record+qos)
  record       --no-pm-qos                    (PM QoS's effect: against record+qos)
  neither      --no-kernel-record --no-pm-qos (the defaults before issue 18)
With --set waits: the controller's wait, event / predictive / spin, with its CPU time.
With --set readers: the kernel's record read as binary pages / as text / not at all.
Usage: bench/kernel/ab.py [--set record|readers|waits] [--rate HZ] [--seconds S] [--rounds N] [--out FILE]
Run nothing else meanwhile: two cores are easily filled.
"""
import argparse, json, os, platform, subprocess, sys, tempfile, time

SETS = {
    # The kernel's record and PM QoS (issue 18, part 1 and 2).
    "record": {
        "record+qos": [],
        "qos": ["--no-kernel-record"],
        "record": ["--no-pm-qos"],
        "neither": ["--no-kernel-record", "--no-pm-qos"],
    },
    # How the kernel's record is read (the binary pages by default since 2026-12-18), against
    # no record at all.
    "readers": {
        "binary": ["--kernel-reader", "binary"],
        "text": ["--kernel-reader", "text"],
        "off": ["--no-kernel-record"],
    },
    # The controller's wait, with the other defaults (spin without SCHED_FIFO, as the docs
    # advise on two cores, where RT throttling stalls a FIFO spinner).
    "waits": {
        "event": ["--wait", "event"],
        "predictive": ["--wait", "predictive"],
        "spin": ["--wait", "spin", "--fifo-priority", "0"],
    },
}


def one(exe, rate, seconds, flags, out):
    cmd = [exe, "run", "--quiet", "--rate", str(rate), "--duration", str(seconds), "--out", out, *flags]
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=seconds * 3 + 120)
    r = json.load(open(os.path.join(out, "report.json")))
    bad = r.get("deadline_misses", 0) + r.get("skipped_cycles", 0)
    ex = r.get("misses_by_explanation", {})
    return {
        "cycles": r.get("cycles", 0),
        "planned": r.get("planned_cycles", 0),
        "tripped": r.get("trips", 0) > 0,
        "miss_ratio": r.get("miss_ratio"),
        "skipped": r.get("skipped_cycles", 0),
        "bad_cycles": bad,
        "unexplained": r.get("unexplained_misses", 0),
        "not_by_host": r.get("not_by_host_misses", 0),
        "by_explanation": ex,
        "culprits": r.get("misses_by_culprit", {}),
        "latency_p50_ns": r.get("latency_ns", {}).get("p50"),
        "latency_p99_ns": r.get("latency_ns", {}).get("p99"),
        "jitter_p99_ns": r.get("jitter_ns", {}).get("p99"),
        "steal": r.get("host", {}).get("steal_fraction"),
        "kernel_events": r.get("kernel_evidence", {}).get("events_read"),
        # The record's reader thread on CPU over the run (the kernel's text formatting included).
        "reader_cpu_ns": r.get("kernel_evidence", {}).get("reader_cpu_ns"),
        "kernel_lost": r.get("kernel_evidence", {}).get("events_lost"),
        "verdict": r.get("verdict"),
        "controller_cpu_ns": (r.get("processes", {}).get("controller_outcome") or {}).get("cpu_ns"),
        # The run's length on the loop's clock (a tripped run ends early).
        "run_s": r.get("cycles", 0) / rate,
    }


def median(xs):
    xs = sorted(x for x in xs if x is not None)
    return xs[len(xs) // 2] if xs else None


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--set", choices=sorted(SETS), default="record")
    p.add_argument("--rate", type=int, default=10000)
    p.add_argument("--seconds", type=float, default=5)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--exe", default="target/release/tightloop")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    configs = SETS[a.set]
    names = list(configs)
    runs = {n: [] for n in names}
    scratch = tempfile.mkdtemp(prefix="tl-kernel-ab-")
    for i in range(a.rounds):
        order = names if i % 2 == 0 else names[::-1]
        for n in order:
            r = one(a.exe, a.rate, a.seconds, configs[n], os.path.join(scratch, f"{n}-{i}"))
            runs[n].append(r)
            print(f"round {i} {n:<11} miss {r['miss_ratio']:.2e} skipped {r['skipped']} p50 {r['latency_p50_ns']} ns "
                  f"bad {r['bad_cycles']} unexplained {r['unexplained']} tripped {r['tripped']}", file=sys.stderr)
    summary = {}
    for n in names:
        rs = runs[n]
        bad = sum(r["bad_cycles"] for r in rs)
        summary[n] = {
            "runs": len(rs),
            "median_miss_ratio": median([r["miss_ratio"] for r in rs]),
            "median_latency_p50_ns": median([r["latency_p50_ns"] for r in rs]),
            "median_latency_p99_ns": median([r["latency_p99_ns"] for r in rs]),
            "trips": sum(r["tripped"] for r in rs),
            "bad_cycles": bad,
            "unexplained_share": (sum(r["unexplained"] for r in rs) / bad) if bad else 0.0,
            "median_reader_cpu_share": median(
                [r["reader_cpu_ns"] / (r["run_s"] * 1e9) if r.get("reader_cpu_ns") and r["run_s"] else None for r in rs]),
            "median_controller_cpu_share": median(
                [r["controller_cpu_ns"] / (r["run_s"] * 1e9) if r["controller_cpu_ns"] else None for r in rs]),
        }
    result = {
        "what": f"issue 18 A/B ({a.set}): default scenario, interleaved, same build",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, {platform.release()}",
        "rate_hz": a.rate,
        "seconds": a.seconds,
        "rounds": a.rounds,
        "set": a.set,
        "configs": configs,
        "summary": summary,
        "runs": runs,
    }
    text = json.dumps(result, indent=1)
    if a.out:
        open(a.out, "w").write(text + "\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
