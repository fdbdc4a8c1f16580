#!/usr/bin/env python3
"""`tightloop observe` on the plant of a running `tightloop run`: its wake-up latency
percentiles beside the run's own jitter (the plant's wake-up lateness, which it measures
itself). ROUNDS runs of the default scenario; writes one JSON file (argv[1]). Needs root.

    python3 bench/observe/plant.py bench/results-observe-plant-DATE.json [rate] [rounds]
"""
import json
import os
import subprocess
import sys
import tempfile
import time

OUT = sys.argv[1] if len(sys.argv) > 1 else "results-observe-plant.json"
RATE = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
ROUNDS = int(sys.argv[3]) if len(sys.argv) > 3 else 3
TIGHTLOOP = "target/release/tightloop"
SECONDS = 10


def find(comm, timeout=30.0):
    end = time.time() + timeout
    while time.time() < end:
        for pid in os.listdir("/proc"):
            if pid.isdigit():
                try:
                    if open(f"/proc/{pid}/comm").read().strip() == comm:
                        return int(pid)
                except OSError:
                    pass
        time.sleep(0.005)
    raise SystemExit(f"no {comm} process came up")


def one(round_):
    d = tempfile.mkdtemp(prefix="observe-plant-")
    run = subprocess.Popen([TIGHTLOOP, "run", "--quiet", "--rate", str(RATE), "--duration", str(SECONDS),
                            "--prefix", f"obs-plant-{os.getpid()}-{round_}", "--out", f"{d}/run"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    plant = find("tightloop-plant")
    period = f"{1_000_000 // RATE}us"
    subprocess.run([TIGHTLOOP, "observe", "--quiet", "--pid", str(plant), "--period", period, "--out", f"{d}/observe"],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run.wait()
    report = json.load(open(f"{d}/run/report.json"))
    observed = json.load(open(f"{d}/observe/observe.json"))
    main = next(t for t in observed["threads"] if t["tid"] == plant and t["wake"] == "timer")
    j, l = report["jitter_ns"], main["latency_ns"]
    row = {
        "round": round_,
        "run": {"cycles": report["cycles"], "p50_us": j["p50"] / 1e3, "p99_us": j["p99"] / 1e3, "max_us": j["max"] / 1e3,
                "skipped": report["skipped_cycles"], "verdict": report["verdict"]},
        "observe": {"cycles": main["cycles"], "p50_us": l["p50"] / 1e3, "p99_us": l["p99"] / 1e3, "max_us": l["max"] / 1e3,
                    "skipped": main["skipped"], "late": main["late"], "unseen_switch_ins": main["unseen_switch_ins"],
                    "bad_cycles_by_explanation": main["bad_cycles_by_explanation"]},
    }
    print(f"round {round_}: run jitter p50/p99/max {row['run']['p50_us']:.1f}/{row['run']['p99_us']:.1f}/{row['run']['max_us']:.0f} us "
          f"({row['run']['cycles']} cycles); observe latency {row['observe']['p50_us']:.1f}/{row['observe']['p99_us']:.1f}/{row['observe']['max_us']:.0f} us "
          f"({row['observe']['cycles']} cycles, {row['observe']['skipped']} skipped)")
    return row


def main():
    rows = [one(r) for r in range(ROUNDS)]
    json.dump({"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rate_hz": RATE, "seconds": SECONDS,
               "settings": "tightloop run defaults (sleep pacing, predictive controller wait, FIFO 50, PM QoS 0); observe --pid PLANT --period",
               "rounds": rows}, open(OUT, "w"), indent=1)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
