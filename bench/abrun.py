"""What the A/B scripts under bench/ share: the interleaved rounds (each round starts one
variant later, so that no variant always runs first) and the results file with the machine."""

import json
import os
import platform
import sys


def interleaved(variants, rounds, one):
    """Runs `one(variant, round)` for every variant in every round, printing each row."""
    rows = []
    for r in range(rounds):
        turn = r % len(variants)
        for variant in variants[turn:] + variants[:turn]:
            row = one(variant, r)
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def write_results(out, what, script, rows):
    result = {
        "what": what,
        "command": f"{script} " + " ".join(sys.argv[1:]),
        "machine": {"host": platform.node(), "kernel": platform.release(), "cpus": os.cpu_count()},
        "rows": rows,
    }
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
