#!/usr/bin/env python3
"""Issue 24's Table 2 question: how far is the study from the paper's Table 2 with Table 1's
gains, and which of the differences the paper's text lets us name accounts for how much.

The paper prints neither its robot's geometry nor its masses (docs/study.md), nor its solver's
step. Two of the study's choices are therefore free, and are measured here, alone and together:
  jr    the reflected rotor inertia per active joint (kg m², this project's choice, 0.3 by
        default), with the torque limit (also this project's, 100 N m at 0.3) in proportion.
        Table 1's gains act in acceleration units: NFTSMC's switching gain
        m0 + ξ = 45 rad/s² must exceed |M⁻¹ F|, so the paper's gains presume an inertia; the
        paper's printed F (case 3: F1 up to 27.8 N m) and a working NFTSMC in its Table 2
        imply M of about 0.6 kg m² or more.
  rate  the paper simulates in continuous time (no rate is given); the study samples at 1 kHz
        with a zero-order hold. 10 kHz is the study's nearest to continuous time.
Beside each robot, F's peak-to-peak per case (both joints summed, NFTSMC, after the first
second) against the paper's printed ranges (section 5). Each variant runs the study with
`--preset paper` (Table 1), 10 s, whole-run RMSE as in Table 2.

    python3 bench/adaptation/table2.py [OUT_JSON]        # about 15 s
"""

import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
EXE = str(ROOT / "target" / "release" / "tightloop")
OUT = Path(sys.argv[1] if len(sys.argv) > 1 else ROOT / "bench" / "results-table2.json")

# Section 5's printed ranges of F per case, joint 1 and joint 2, N m; and Table 2 (rad).
PAPER_F = {1: [(-3.9, 3.9), (-2.8, 3.4)], 2: [(-9.1, 8.1), (-6.1, 7.3)], 3: [(-9.2, 27.8), (-16.2, 17.2)]}
PAPER_TABLE2 = {
    1: {"nftsmc": [4.84e-4, 4.76e-4], "anftsmc": [4.52e-4, 4.48e-4]},
    2: {"nftsmc": [7.08e-4, 6.96e-4], "anftsmc": [5.55e-4, 5.46e-4]},
    3: {"nftsmc": [9.61e-4, 9.45e-4], "anftsmc": [5.57e-4, 5.48e-4]},
}
JR = "jr = 0.3 "
LIMIT = "torque_limit = [100.0, 100.0]"


def robot_file(tmp, jr):
    path = Path(tmp) / f"robot-jr{jr}.toml"
    text = (ROOT / "config" / "robots" / "five-bar.toml").read_text()
    assert JR in text and LIMIT in text, "five-bar.toml's jr or torque_limit moved"
    # The torque limit (this project's choice too) grows with the inertia, so that a heavier
    # robot is not also a clamped one.
    limit = 100.0 * jr / 0.3
    path.write_text(text.replace(JR, f"jr = {jr} ").replace(LIMIT, f"torque_limit = [{limit:g}, {limit:g}]"))
    return path


def study(tmp, case, jr, rate, duration):
    d = Path(tmp) / f"c{case}-jr{jr}-r{rate}-d{duration}"
    done = subprocess.run([EXE, "study", "--no-plots", "--preset", "paper", "--scenario", f"case{case}",
                           "--robot", str(robot_file(tmp, jr)), "--rate", str(rate), "--duration", str(duration),
                           "--out", str(d)], capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"case {case}: tightloop study failed: {done.stderr.strip()}")
    return d, json.loads((d / "study.json").read_text())


def f_peak_to_peak(d, report):
    """F's peak-to-peak per joint under NFTSMC after the first second, summed over the joints."""
    run = next(r for r in report["runs"] if r["law"] == "nftsmc")
    with open(d / run["trace"]) as f:
        rows = [r for r in csv.DictReader(f) if float(r["t"]) >= 1.0]
    if not rows:
        return None  # diverged within the first second
    return sum(max(float(r[f"F{j}"]) for r in rows) - min(float(r[f"F{j}"]) for r in rows) for j in (1, 2))


def main():
    result = {"what": __doc__.split("\n\n")[0].replace("\n", " "), "paper_table2": PAPER_TABLE2,
              "paper_f_ranges": PAPER_F, "variants": {}}
    result["paper_f_peak_to_peak"] = {c: sum(hi - lo for lo, hi in PAPER_F[c]) for c in (1, 2, 3)}
    with tempfile.TemporaryDirectory(prefix="tl-table2-") as tmp:
        for jr in (0.3, 0.6, 1.2, 2.4):
            for rate in (1000, 10000):
                entries, f_width = {}, {}
                for case in (1, 2, 3):
                    d, report = study(tmp, case, jr, rate, 10)
                    f_width[case] = f_peak_to_peak(d, report)
                    entries[case] = {r["law"]: {"rmse": r["rmse"], "rmse_settled": r["rmse_settled"], "diverged": r["diverged"],
                                                "over_paper": [r["rmse"][j] / PAPER_TABLE2[case][r["law"]][j]
                                                               for j in (0, 1)]}
                                     for r in report["runs"]}
                lower = sum(entries[c]["anftsmc"]["rmse"][j] < entries[c]["nftsmc"]["rmse"][j]
                            for c in (1, 2, 3) for j in (0, 1))
                ratios = [entries[c][law]["over_paper"][j]
                          for c in (1, 2, 3) for law in ("nftsmc", "anftsmc") for j in (0, 1)]
                name = f"jr {jr}, {rate // 1000} kHz"
                result["variants"][name] = {"jr": jr, "rate_hz": rate, "cases": entries,
                                            "f_peak_to_peak": f_width, "anftsmc_lower_in_of_6": lower,
                                            "over_paper_min": min(ratios), "over_paper_max": max(ratios)}
                print(f"{name}: RMSE / Table 2 from {min(ratios):.1f} to {max(ratios):.1f}; ANFTSMC lower in "
                      f"{lower} of 6; F p-p {[f_width[c] and round(f_width[c], 1) for c in (1, 2, 3)]}", flush=True)
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
