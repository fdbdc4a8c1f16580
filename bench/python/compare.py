#!/usr/bin/env python3
"""What a plant written in Python costs the loop: 10 s supervised runs at 1 kHz, interleaved
round by round, of
  - sim:    the Rust simulator (the five-bar), launched by the supervisor;
  - c:      the rotor plant in C (examples/c-plant) on the runtime, --plant external;
  - python: the same rotor plant in Python (examples/python/plant.py), --plant external;
every plant on core 1 at SCHED_FIFO 50 with PM QoS held at 0 us, as the supervisor's own.
The C and Python plants are the same model on the same runtime: their difference is Python.

Needs: cargo build --release; the package installed in target/python-venv (tests/run makes
it, or python3 -m venv target/python-venv && target/python-venv/bin/pip install ./python).
Run nothing else meanwhile.  Usage: python3 bench/python/compare.py [--rounds 3] [--seconds 10]
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TIGHTLOOP = ROOT / "target" / "release" / "tightloop"
VENV_PYTHON = ROOT / "target" / "python-venv" / "bin" / "python"
C_PLANT = ROOT / "target" / "release" / "c-plant"
PLANT_FLAGS = ["--core", "1", "--fifo-priority", "50", "--cpu-dma-latency", "0", "--start-timeout", "60"]


def build_c_plant():
    if not C_PLANT.exists() or C_PLANT.stat().st_mtime < (ROOT / "target/release/libtightloop_c.a").stat().st_mtime:
        subprocess.run(["cc", "-O2", "-std=c11", f"-I{ROOT}/include", str(ROOT / "examples/c-plant/plant.c"),
                        str(ROOT / "target/release/libtightloop_c.a"), "-lpthread", "-ldl", "-lm", "-o", str(C_PLANT)],
                       check=True)


def one(variant: str, seconds: float, out: Path, round_no: int) -> dict:
    prefix = f"tl-bench-py-{os.getpid()}-{variant}-{round_no}"
    run = out / f"{variant}-{round_no}"
    cmd = [str(TIGHTLOOP), "run", "--duration", str(seconds), "--quiet", "--prefix", prefix, "--out", str(run)]
    callbacks = out / f"{variant}-{round_no}-callbacks.json"
    plant = None
    if variant != "sim":
        cmd += ["--plant", "external"]
    sup = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if variant == "c":
        plant = subprocess.Popen([str(C_PLANT), "--prefix", prefix, *PLANT_FLAGS],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    elif variant == "python":
        plant = subprocess.Popen([str(VENV_PYTHON), str(ROOT / "bench/python/timed_plant.py"), str(callbacks),
                                  "--prefix", prefix, *PLANT_FLAGS], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sup.communicate(timeout=seconds + 120)
    if plant:
        plant.wait(timeout=60)
    report = json.loads((run / "report.json").read_text())
    row = {k: report[k] for k in ["cycles", "answered_on_time", "deadline_misses", "miss_ratio", "skipped_cycles",
                                   "skipped_ratio", "lost_cycles", "verdict"]}
    row["misses_by_cause"] = {c: v["count"] for c, v in report["misses_by_cause"].items() if v["count"]}
    row["latency_p50_ns"] = report["latency_ns"]["p50"]
    row["latency_p99_ns"] = report["latency_ns"]["p99"]
    row["jitter_p99_ns"] = report["jitter_ns"]["p99"]
    row["plant"] = {k: report["processes"]["plant"].get(k) for k in ["pinning", "sched_fifo", "mlockall", "pm_qos"]}
    row["host_steal_pct"] = report.get("host", {}).get("steal_pct")
    if callbacks.exists():
        row["callback_ns"] = json.loads(callbacks.read_text())["callback_ns"]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / f"results-python-{time.strftime('%Y-%m-%d')}.json")
    a = ap.parse_args()
    for need in [TIGHTLOOP, VENV_PYTHON]:
        if not need.exists():
            sys.exit(f"{need} is missing: see the usage at the top of this file")
    build_c_plant()
    variants = ["sim", "c", "python"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="tl-bench-py-") as tmp:
        for r in range(a.rounds):
            # The order turns each round, so that no variant always runs first.
            for variant in variants[r % 3:] + variants[: r % 3]:
                row = one(variant, a.seconds, Path(tmp), r)
                row.update(variant=variant, round=r)
                rows.append(row)
                cb = row.get("callback_ns")
                extra = f"  read p50/p99 {cb['read']['p50']}/{cb['read']['p99']} ns, write {cb['write']['p50']}/{cb['write']['p99']} ns" if cb else ""
                print(f"round {r} {variant:6s}: miss ratio {row['miss_ratio']:.2e}, skipped {row['skipped_cycles']}, "
                      f"latency p50 {row['latency_p50_ns'] / 1e3:.1f} us, p99 {row['latency_p99_ns'] / 1e3:.1f} us{extra}",
                      flush=True)
    result = {
        "what": "10 s supervised runs at 1 kHz, interleaved: the Rust simulator, the C rotor plant, the Python rotor plant",
        "command": "python3 bench/python/compare.py " + " ".join(sys.argv[1:]),
        "machine": {"host": platform.node(), "kernel": platform.release(), "cpus": os.cpu_count(),
                    "python": platform.python_version()},
        "settings": {"rate_hz": 1000, "seconds": a.seconds, "plant_flags": PLANT_FLAGS},
        "rows": rows,
    }
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
