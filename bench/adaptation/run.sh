#!/usr/bin/env bash
# Issue 24's searches: both laws tuned on case 1 only, in the box that keeps ANFTSMC's
# adaptation on (--box adaptive: λ1 < 1 < λ2, δ floors below the errors, c away from 0, the
# fixed switching gain capped at 20 rad/s² for both laws), on the settled RMSE alone with
# clamping and chattering as constraints, the same CPU budget per law, over seeds. Runs at
# nice 19 in the background; never run a timing measurement beside it. Every finished search
# is kept in OUT/<law>-seed<seed>/ (tune.json, preset.toml, evaluations).
#
#   bench/adaptation/run.sh [OUT]      # default out/adaptation
#
# Settings (environment): SEEDS ("1 2 ... 10"), CPU (30 CPU seconds per search), DURATION (10),
# CAP (the fixed switching gain's cap, rad/s², default the box's 20).
set -euo pipefail
out=${1:-out/adaptation}
bin=${BIN:-target/release/tightloop}
seeds=${SEEDS:-1 2 3 4 5 6 7 8 9 10}
cpu=${CPU:-30}
duration=${DURATION:-10}
cap=${CAP:-20}
# A copy of the binary, so that a rebuild during the campaign does not change it (a resumed
# campaign keeps the copy it started with).
mkdir -p "$out"
[ -x "$out/tightloop" ] || cp "$bin" "$out/tightloop"
for seed in $seeds; do
  for law in nftsmc anftsmc; do
    dir="$out/$law-seed$seed"
    [ -f "$dir/tune.json" ] && continue
    nice -n 19 "$out/tightloop" tune --law "$law" --cases 1 --seed "$seed" --start paper \
      --box adaptive --switching-cap "$cap" --objective rmse --duration "$duration" --budget 1000000 --cpu-budget "$cpu" \
      --quiet --out "$dir.partial" > "$dir.log" 2>&1
    rm -rf "$dir"
    mv "$dir.partial" "$dir"
    echo "$(date -u +%FT%TZ) done $law seed $seed"
  done
done
