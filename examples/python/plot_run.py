"""Draws a run's joint errors and its miss timeline from its recording.

    python examples/python/plot_run.py out/run            # writes out/run/python-errors.png
"""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import tightloop  # noqa: E402

run = tightloop.open_run(sys.argv[1])
trace, outcomes = run.trace, run.outcomes
period_s = 1.0 / run.report["rate_hz"]

fig, (errors, misses) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
answered = trace[trace["answered"] == 1]
for j in (1, 2):
    errors.plot(answered["t"], answered[f"e{j}"], label=f"e{j}", lw=0.8)
errors.set_ylabel("joint error, rad")
errors.legend()
errors.set_title(f"{sys.argv[1]}: {run.report['verdict']}, miss ratio {run.report['miss_ratio']:.2e}")

kinds = [k for k in ("late", "unanswered", "rejected", "skipped", "lost") if (outcomes["outcome"] == k).any()]
for row, kind in enumerate(kinds):
    ks = outcomes["k"][outcomes["outcome"] == kind]
    misses.plot(ks * period_s, np.full(len(ks), row), "|", ms=12, label=f"{kind} ({len(ks)})")
misses.set_yticks(range(len(kinds)), kinds)
misses.set_xlabel("t, s")
misses.set_title("cycles not on time")

out = Path(sys.argv[1]) / "python-errors.png"
fig.tight_layout()
fig.savefig(out, dpi=110)
print(f"wrote {out}")
