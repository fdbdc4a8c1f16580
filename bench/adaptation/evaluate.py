#!/usr/bin/env python3
"""Issue 24's judgement of the searches of bench/adaptation/run.sh, on conditions they were
not tuned on. For every seed's tuned NFTSMC, tuned ANFTSMC, and that ANFTSMC with eq. 17's
adaptation frozen (adaptive_bound_max = 1e-300: m̂0 cannot grow), the lockstep study
(`tightloop study --scenario`) of each condition, 60 s at 1 kHz:
  case1            the tuning condition itself (not held out)
  case3            the paper's case 3
  dist_x2, dist_x5 case 1 with the disturbance's amplitude doubled, five times
  switch_1_3       case 1, switched to case 3 at 20 s
  payload          case 1, 1 kg put on the end effector at 20 s
Per condition: the settled RMSE (mean of both joints) per law and seed, the median and the
spread; for the mid-run changes also the RMSE after the step (the study's step window). Two
exact tests: ANFTSMC against NFTSMC with Mann-Whitney's U (the two laws' searches are
independent samples: a seed number pairs nothing), and ANFTSMC against its frozen self with
Wilcoxon's signed rank (the same gains, paired). Also, per ANFTSMC run, how often the floors
δ1 and δ2 of eqs. 15-16 bound in the settled window (study.json's floors_binding). Writes the
JSON, and with matplotlib the figure of m̂0(t) and its share of the switching term for the best
ANFTSMC on switch_1_3.

    python3 bench/adaptation/evaluate.py [CAMPAIGN_DIR] [OUT_JSON] [FIGURE]
    python3 bench/adaptation/evaluate.py --rejudge RESULTS_JSON   # the tests again, no runs

Environment: HORIZON (seconds per run, default 60), CONDITIONS (a comma list of the names
above, default all).
"""

import csv
import itertools
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
campaign = Path(sys.argv[1] if len(sys.argv) > 1 else "out/adaptation")
out_json = Path(sys.argv[2] if len(sys.argv) > 2 else ROOT / "bench" / "results-adaptation.json")
figure = Path(sys.argv[3] if len(sys.argv) > 3 else ROOT / "docs" / "figures" / "adaptation-m0.png")
exe = str(campaign / "tightloop")
HORIZON_S = float(os.environ.get("HORIZON", "60"))

CASE1 = (ROOT / "config" / "scenarios" / "case1.toml").read_text()
CASE3 = (ROOT / "config" / "scenarios" / "case3.toml").read_text()


def scenario(base, extra=""):
    text = base.replace("duration_s = 10.0", f"duration_s = {HORIZON_S}")
    assert f"duration_s = {HORIZON_S}" in text
    return text + extra


CONDITIONS = {
    "case1": scenario(CASE1),
    "case3": scenario(CASE3),
    "dist_x2": scenario(CASE1, "\n[[schedule]]\nat_s = 0.0\ndisturbance_amplitude = 0.2\n"),
    "dist_x5": scenario(CASE1, "\n[[schedule]]\nat_s = 0.0\ndisturbance_amplitude = 0.5\n"),
    "switch_1_3": scenario(CASE1, "\n[[schedule]]\nat_s = 20.0\ncase = 3\n"),
    "payload": scenario(CASE1, "\n[[schedule]]\nat_s = 20.0\npayload_kg = 1.0\n"),
}
if os.environ.get("CONDITIONS"):
    wanted = os.environ["CONDITIONS"].split(",")
    unknown = [c for c in wanted if c not in CONDITIONS]
    assert not unknown, f"CONDITIONS: unknown {unknown}; the conditions are {list(CONDITIONS)}"
    CONDITIONS = {c: CONDITIONS[c] for c in wanted}


def frozen(preset_text):
    """The same preset with m̂0 unable to grow (eq. 17 frozen at 0)."""
    text = re.sub(r"(?m)^adaptive_bound_max = .*\n", "", preset_text)
    assert "[anftsmc]\n" in text, "a preset without an [anftsmc] table"
    return text.replace("[anftsmc]\n", "[anftsmc]\nadaptive_bound_max = 1e-300\n", 1)


def study(tmp, name, scenario_text, preset_text, law):
    d = Path(tmp) / name
    d.mkdir()
    (d / "scenario.toml").write_text(scenario_text)
    (d / "preset.toml").write_text(preset_text)
    done = subprocess.run([exe, "study", "--no-plots", "--scenario", str(d / "scenario.toml"), "--preset",
                           str(d / "preset.toml"), "--out", str(d / "out")], capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{name}: tightloop study failed: {done.stderr.strip()}")
    report = json.loads((d / "out" / "study.json").read_text())
    run = next(r for r in report["runs"] if r["law"] == law)
    # Every 20th cycle of the law's trace is kept (for the figure); the folder goes: 60 s
    # traces are 15 MB each.
    with open(d / "out" / run["trace"]) as f:
        trace = [row for i, row in enumerate(csv.DictReader(f)) if i % 20 == 0]
    shutil.rmtree(d)
    return run, trace


def wilcoxon_exact(a, b):
    """Two-sided exact Wilcoxon signed-rank p of a - b (zeros dropped, ties averaged)."""
    d = [x - y for x, y in zip(a, b) if x != y]
    n = len(d)
    if n == 0:
        return 1.0
    order = sorted(range(n), key=lambda i: abs(d[i]))
    ranks = [0.0] * n
    i = 0
    while i < n:
        j = i
        while j + 1 < n and abs(d[order[j + 1]]) == abs(d[order[i]]):
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    w = sum(r for r, x in zip(ranks, d) if x > 0)
    total = sum(ranks)
    centre = total / 2
    extreme = sum(1 for signs in itertools.product((0, 1), repeat=n)
                  if abs(sum(r for r, s in zip(ranks, signs) if s) - centre) >= abs(w - centre) - 1e-12)
    return extreme / 2 ** n


def mann_whitney_exact(a, b):
    """Two-sided exact Mann-Whitney p for samples a and b (ties counted as halves), by
    enumerating every split of the pooled values; U counts the pairs where a is below b."""
    pooled = a + b
    u_of = lambda xs, ys: sum(1.0 if x < y else 0.5 if x == y else 0.0 for x in xs for y in ys)
    u = u_of(a, b)
    centre = len(a) * len(b) / 2
    splits = list(itertools.combinations(range(len(pooled)), len(a)))
    extreme = 0
    for chosen in splits:
        picked = set(chosen)
        xs = [pooled[i] for i in chosen]
        ys = [pooled[i] for i in range(len(pooled)) if i not in picked]
        extreme += abs(u_of(xs, ys) - centre) >= abs(u - centre) - 1e-12
    return u, extreme / len(splits)


def summary(values):
    """Median and range; a diverged run (None) counts as worse than any."""
    finite = [v for v in values if v is not None]
    ranked = [v if v is not None else float("inf") for v in values]
    return {"median": statistics.median(ranked) if ranked else None, "min": min(finite, default=None),
            "max": max(ranked) if finite == ranked else None, "diverged": len(values) - len(finite), "values": values}


INF = float("inf")


def ranked(values):
    return [v if v is not None else INF for v in values]


# The tuning's constraints (run.sh: --max-clamped 0.01 --max-chattering 10000), checked on the
# held-out conditions too: a low RMSE bought by a torque pinned at its limit is not a win.
MAX_CLAMPED = 0.01
MAX_CHATTERING = 1e4
# What a broken constraint adds to a run's score, rad: the tuner's CONSTRAINT_BROKEN, so that a
# broken run ranks below every kept one and broken runs stay ordered by their RMSE.
CONSTRAINT_BROKEN = 1.0


def judged(r, after, floors, effort):
    """One condition's table row."""
    a, n, f = ranked(r["anftsmc"]), ranked(r["nftsmc"]), ranked(r["anftsmc_frozen"])
    u, p = mann_whitney_exact(a, n)
    out = {
        **{v: summary(x) for v, x in r.items()},
        "mann_whitney_u_anftsmc_below_nftsmc": u,
        "p_anftsmc_vs_nftsmc": p,
        "p_anftsmc_vs_frozen": wilcoxon_exact(a, f),
        # Seeds where both diverged say nothing of the ratio, and are left out of both.
        "frozen_no_worse_in": sum(x <= y for x, y in zip(f, a) if (x, y) != (INF, INF)),
        "frozen_over_adaptive_median_of_ratios": statistics.median(x / y for x, y in zip(f, a) if (x, y) != (INF, INF)),
        # The share of settled cycles each floor bound, mean of both joints, per seed.
        "floors_binding": {v: {d: summary(x[d]) for d in ("delta1", "delta2")} for v, x in floors.items()},
        # The share of cycles the torque clamp bound, the chattering index (N m/s), and the
        # seeds whose run broke a tuning constraint, per variant.
        "effort": {v: {"clamped_fraction": summary(x["clamped"]), "chattering": summary(x["chattering"]),
                       "constraints_broken_in": sum(c > MAX_CLAMPED or ch > MAX_CHATTERING
                                                    for c, ch in zip(x["clamped"], x["chattering"]))}
                   for v, x in effort.items()},
    }
    # The same test on the constrained score, as the tuner's objective has it: a run that broke
    # a constraint scores its RMSE + CONSTRAINT_BROKEN (a diverged one stays last).
    def constrained(variant):
        e = effort[variant]
        return [v if c <= MAX_CLAMPED and ch <= MAX_CHATTERING else v + CONSTRAINT_BROKEN
                for v, c, ch in zip(ranked(r[variant]), e["clamped"], e["chattering"])]
    ca, cn, cf = constrained("anftsmc"), constrained("nftsmc"), constrained("anftsmc_frozen")
    cu, cp = mann_whitney_exact(ca, cn)
    out["constrained"] = {
        "mann_whitney_u_anftsmc_below_nftsmc": cu, "p_anftsmc_vs_nftsmc": cp,
        "p_anftsmc_vs_frozen": wilcoxon_exact(ca, cf),
        **{v: statistics.median(x) for v, x in (("nftsmc", cn), ("anftsmc", ca), ("anftsmc_frozen", cf))},
    }
    # Per seed, None where the run diverged: the pairs stay the seeds'.
    if any(after.values()):
        out["after_step"] = {v: summary(x) for v, x in after.items()}
        aa, an, af = ranked(after["anftsmc"]), ranked(after["nftsmc"]), ranked(after["anftsmc_frozen"])
        out["after_step"]["p_anftsmc_vs_nftsmc"] = mann_whitney_exact(aa, an)[1]
        out["after_step"]["p_anftsmc_vs_frozen"] = wilcoxon_exact(aa, af)
    return out


def rejudge(path):
    """The tests again from a results file's per-seed values, without simulating (files written
    before the after-step values kept one entry per seed are realigned on the diverged runs)."""
    result = json.loads(path.read_text())
    for cond, v in result["conditions"].items():
        variants = ("nftsmc", "anftsmc", "anftsmc_frozen")
        r = {x: v[x]["values"] for x in variants}
        after = {x: [] for x in variants}
        if "after_step" in v:
            for x in variants:
                kept = iter(v["after_step"][x]["values"])
                stored = v["after_step"][x]["values"]
                after[x] = stored if len(stored) == len(r[x]) else [None if y is None else next(kept) for y in r[x]]
        floors = {x: {d: v["floors_binding"][x][d]["values"] for d in ("delta1", "delta2")}
                  for x in v["floors_binding"]}
        effort = {x: {"clamped": v["effort"][x]["clamped_fraction"]["values"],
                      "chattering": v["effort"][x]["chattering"]["values"]} for x in variants}
        result["conditions"][cond] = judged(r, after, floors, effort)
    result["constraints"]["broken_adds_rad"] = CONSTRAINT_BROKEN
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"rejudged {path}")


def main():
    seeds = sorted({int(m.group(1)) for p in campaign.iterdir() if (m := re.match(r"anftsmc-seed(\d+)$", p.name))
                    and (campaign / f"nftsmc-seed{m.group(1)}" / "tune.json").exists()})
    assert seeds, f"no finished pairs of searches in {campaign}"
    presets = {(law, s): (campaign / f"{law}-seed{s}" / "preset.toml").read_text()
               for law in ("nftsmc", "anftsmc") for s in seeds}
    rows, after_step, floors, effort, traces = {}, {}, {}, {}, {}
    with tempfile.TemporaryDirectory(prefix="tl-adaptation-") as tmp:
        for cond, text in CONDITIONS.items():
            rows[cond] = {"nftsmc": [], "anftsmc": [], "anftsmc_frozen": []}
            after_step[cond] = {"nftsmc": [], "anftsmc": [], "anftsmc_frozen": []}
            floors[cond] = {v: {"delta1": [], "delta2": []} for v in ("anftsmc", "anftsmc_frozen")}
            effort[cond] = {v: {"clamped": [], "chattering": []} for v in rows[cond]}
            for s in seeds:
                for variant, law, preset in [("nftsmc", "nftsmc", presets[("nftsmc", s)]),
                                             ("anftsmc", "anftsmc", presets[("anftsmc", s)]),
                                             ("anftsmc_frozen", "anftsmc", frozen(presets[("anftsmc", s)]))]:
                    run, trace = study(tmp, f"{cond}-{variant}-{s}", text, preset, law)
                    rmse = 0.5 * (run["rmse_settled"][0] + run["rmse_settled"][1])
                    rows[cond][variant].append(None if run["diverged"] else rmse)
                    step = (run.get("steps") or [{}])[0]
                    if step.get("at_s", 0) > 0:
                        after_step[cond][variant].append(
                            None if run["diverged"] or not step.get("rmse_after")
                            else 0.5 * (step["rmse_after"][0] + step["rmse_after"][1]))
                    effort[cond][variant]["clamped"].append(run["clamped_cycles"] / max(1, run["cycles"]))
                    # The mean of both joints, as the tuner scores it.
                    chattering = run["chattering"]
                    effort[cond][variant]["chattering"].append(0.5 * (chattering[0] + chattering[1]) if chattering
                                                               else float("inf"))
                    if variant in floors[cond] and not run["diverged"]:
                        for d in ("delta1", "delta2"):
                            floors[cond][variant][d].append(statistics.mean(run["floors_binding"][d]))
                    if cond == "switch_1_3" and variant == "anftsmc":
                        traces[s] = (rmse, trace)
            print(cond, {v: summary(x)["median"] for v, x in rows[cond].items()}, flush=True)
    result = {
        "what": "issue 24: both laws tuned on case 1 only in the adaptive box (bench/adaptation/run.sh), judged on "
                f"held-out conditions, {HORIZON_S:g} s at 1 kHz in lockstep; settled RMSE, mean of both joints, rad",
        "horizon_s": HORIZON_S,
        "search_box": json.loads((campaign / f"anftsmc-seed{seeds[0]}" / "tune.json").read_text())["search_box"],
        "seeds": seeds,
        "searches": {f"{law}-seed{s}": json.loads((campaign / f"{law}-seed{s}" / "tune.json").read_text())["searches"][0]["stopped_by"]
                     for law in ("nftsmc", "anftsmc") for s in seeds},
        "constraints": {"max_clamped_fraction": MAX_CLAMPED, "max_chattering": MAX_CHATTERING,
                        "broken_adds_rad": CONSTRAINT_BROKEN},
        "conditions": {cond: judged(r, after_step[cond], floors[cond], effort[cond]) for cond, r in rows.items()},
    }
    out_json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out_json}")
    # m̂0(t) of the best ANFTSMC on the switch, and its share of the switching gain.
    if not traces:
        return
    best = min(traces, key=lambda s: traces[s][0])
    cycles = traces[best][1]
    t = [float(c["t"]) for c in cycles]
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("no matplotlib: no figure")
        return
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j in (1, 2):
        m0 = [float(c[f"m0hat{j}"]) for c in cycles]
        kd = [float(c[f"kdhat{j}"]) for c in cycles]
        top.plot(t, m0, label=f"m̂0 joint {j}")
        bottom.plot(t, [m / (m + k) if m + k > 0 else 0 for m, k in zip(m0, kd)], label=f"joint {j}")
    top.axvline(20, color="grey", linestyle="--", label="case 1 → 3")
    bottom.axvline(20, color="grey", linestyle="--")
    top.set_ylabel("m̂0 (rad/s²), eq. 17")
    bottom.set_ylabel("m̂0 / (m̂0 + K̂d)")
    bottom.set_xlabel("t (s)")
    top.set_title(f"ANFTSMC tuned on case 1 (seed {best}), held-out switch to case 3 at 20 s")
    top.legend()
    bottom.legend()
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=100)
    print(f"wrote {figure}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--rejudge":
        rejudge(Path(sys.argv[2]))
    else:
        main()
