#!/usr/bin/env python3
"""Issue 14's ablations, on the campaign's tuned gains (bench/convergence/run.sh first).

For every seed of the 1 kHz campaign, the study (`tightloop study`, lockstep, the shipped
integrator) of:
  anftsmc            the seed's tuned ANFTSMC
  anftsmc_frozen     the same with eq. 17's adaptation frozen at m̂0 = 0 (adaptive_bound_max
                     = 1e-300: the bound can never grow)
  anftsmc_at_10khz   the same gains run at 10 kHz (the zero-order hold of 1 ms removed)
  nftsmc             the seed's tuned NFTSMC
  nftsmc_anftsmc_surface  NFTSMC's tuned m0, ξ, ρ on the ANFTSMC seed's surface
  nftsmc_at_10khz    the NFTSMC gains run at 10 kHz
Writes bench/results-ablations.json (settled RMSE per case and joint; medians over seeds).

    bench/convergence/ablations.py [CAMPAIGN_DIR] [OUT_JSON]
"""
import json
import os
import statistics
import subprocess
import sys
import tempfile
import tomllib

campaign = sys.argv[1] if len(sys.argv) > 1 else "out/convergence"
out_json = sys.argv[2] if len(sys.argv) > 2 else "bench/results-ablations.json"
exe = os.path.join(campaign, "tightloop")


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(v)


def preset_text(name, nftsmc, anftsmc):
    lines = [f"name = {json.dumps(name)}"]
    for law, gains in (("nftsmc", nftsmc), ("anftsmc", anftsmc)):
        lines.append(f"\n[{law}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in gains.items() if k != "surface"]
        lines.append(f"\n[{law}.surface]")
        lines += [f"{k} = {toml_value(v)}" for k, v in gains["surface"].items()]
    return "\n".join(lines) + "\n"


def study(preset, rate, law):
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "p.toml")
        with open(path, "w") as f:
            f.write(preset)
        subprocess.run([exe, "study", "--preset", path, "--rate", str(rate), "--no-plots", "--out", d],
                       check=True, stdout=subprocess.DEVNULL)
        with open(os.path.join(d, "study.json")) as f:
            runs = json.load(f)["runs"]
    return {str(r["case"]): r["rmse_settled"] for r in runs if r["law"] == law and not r["diverged"]}


def load(law, seed):
    with open(os.path.join(campaign, "1000", f"{law}-seed{seed}", "preset.toml"), "rb") as f:
        return tomllib.load(f)


results = {}
seeds = [s for s in range(1, 65) if os.path.isfile(os.path.join(campaign, "1000", f"anftsmc-seed{s}", "tune.json"))
         and os.path.isfile(os.path.join(campaign, "1000", f"nftsmc-seed{s}", "tune.json"))]
for seed in seeds:
    a, n = load("anftsmc", seed), load("nftsmc", seed)
    base_a, base_n = a["anftsmc"], n["nftsmc"]
    frozen = dict(base_a, adaptive_bound_max=1e-300)
    mixed = dict(base_n, surface=base_a["surface"])
    variants = {
        "anftsmc": (preset_text("a", base_n, base_a), 1000, "anftsmc"),
        "anftsmc_frozen": (preset_text("a", base_n, frozen), 1000, "anftsmc"),
        "anftsmc_at_10khz": (preset_text("a", base_n, base_a), 10000, "anftsmc"),
        "nftsmc": (preset_text("n", base_n, base_a), 1000, "nftsmc"),
        "nftsmc_anftsmc_surface": (preset_text("n", mixed, base_a), 1000, "nftsmc"),
        "nftsmc_at_10khz": (preset_text("n", base_n, base_a), 10000, "nftsmc"),
    }
    for name, (text, rate, law) in variants.items():
        results.setdefault(name, {})[seed] = study(text, rate, law)
        print(seed, name, results[name][seed], flush=True)

summary = {}
for name, per_seed in results.items():
    summary[name] = {}
    for case in ("1", "2", "3"):
        vals = [per_seed[s][case] for s in per_seed if case in per_seed[s]]
        summary[name][case] = {
            "median": [statistics.median(v[j] for v in vals) for j in (0, 1)] if vals else None,
            "seeds": len(vals),
        }
with open(out_json, "w") as f:
    json.dump({"campaign": campaign, "seeds": seeds, "per_seed": results, "median": summary}, f, indent=1)
print(json.dumps(summary, indent=1))
