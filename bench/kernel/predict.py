#!/usr/bin/env python3
"""Issue 18: the doctor's predicted miss ratio beside real runs, under the default settings.

Rounds of: `tightloop doctor --seconds S --json` (the host's gaps on the loop cores, the
wake-ups), then a supervised run of the default scenario at each rate, one at a time, the same
build. Each run is set beside the prediction of the doctor that ran just before it: the default
(sleep pacing, predictive wait), the event wait's, and the spinning bound.
Usage: bench/kernel/predict.py [--rates 1000,10000] [--seconds 10] [--doctor-seconds 2]
                               [--rounds 3] [--out FILE]
Run nothing else meanwhile: two cores are easily filled.
"""
import argparse, json, os, platform, subprocess, tempfile, time


def doctor(exe, seconds):
    out = subprocess.run([exe, "doctor", "--seconds", str(seconds), "--json"], capture_output=True, text=True,
                         timeout=seconds * 10 + 60)
    return json.loads(out.stdout)


def run(exe, rate, seconds, out):
    cmd = [exe, "run", "--quiet", "--rate", str(rate), "--duration", str(seconds), "--out", out]
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=seconds * 3 + 120)
    r = json.load(open(os.path.join(out, "report.json")))
    cycles = max(r.get("cycles", 0), 1)
    return {
        "cycles": r.get("cycles", 0),
        "planned": r.get("planned_cycles", 0),
        "tripped": r.get("trips", 0) > 0,
        "miss_ratio": r.get("miss_ratio"),
        # Skipped cycles are misses of the plant's own: the prediction counts both.
        "bad_ratio": (r.get("deadline_misses", 0) + r.get("skipped_cycles", 0)) / cycles,
        "steal": r.get("host", {}).get("steal_fraction"),
        "wait": r.get("wait"),
        "pacing": r.get("pacing"),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", default="1000,10000")
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--doctor-seconds", type=float, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--exe", default="target/release/tightloop")
    ap.add_argument("--out", default="bench/results-predict.json")
    a = ap.parse_args()
    rates = [int(r) for r in a.rates.split(",")]
    rows = []
    for rnd in range(a.rounds):
        d = doctor(a.exe, a.doctor_seconds)
        by_rate = {v["hz"]: v for v in d["rates"]}
        for rate in rates:
            with tempfile.TemporaryDirectory() as tmp:
                got = run(a.exe, rate, a.seconds, tmp)
            p = by_rate.get(rate, {})
            row = {"round": rnd, "rate_hz": rate, **got,
                   "predicted": p.get("predicted_miss_ratio"),
                   "predicted_event": p.get("predicted_miss_ratio_event"),
                   "predicted_spinning": p.get("predicted_miss_ratio_spinning"),
                   "loop_path_ns": p.get("loop_path_ns"),
                   "doctor_verdict": p.get("verdict")}
            bad = row["bad_ratio"]
            row["measured_over_predicted"] = bad / row["predicted"] if row["predicted"] else None
            row["measured_over_spinning"] = bad / row["predicted_spinning"] if row["predicted_spinning"] else None
            rows.append(row)
            print(f"round {rnd} {rate} Hz: measured {bad:.2e} (misses {got['miss_ratio']:.2e}"
                  f"{', tripped' if got['tripped'] else ''}), predicted {row['predicted']:.2e} "
                  f"(event {row['predicted_event']:.2e}, spinning {row['predicted_spinning']:.2e})", flush=True)
    result = {"date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "machine": platform.node(),
              "kernel": platform.release(), "cpus": os.cpu_count(), "settings": vars(a), "rows": rows}
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
