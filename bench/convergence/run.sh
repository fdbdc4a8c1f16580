#!/usr/bin/env bash
# Issue 14's campaign: both laws tuned from Table 1 at 1 and 10 kHz, over seeds, each law with
# the same CPU budget (CPU seconds, all threads together, so that what else runs on the
# machine does not favour one law). Runs at nice 19; one search at a time, using both cores.
# Every finished search is kept in OUT/<rate>/<law>-seed<seed>/ (tune.json, evaluations).
#
#   bench/convergence/run.sh [OUT]      # default out/convergence
#
# Settings (environment): SEEDS ("1 2 3 4 5"), SPAN (10000), CPU_1KHZ (300), CPU_10KHZ (400),
# SUBSTEPS_10KHZ (1: RK4 at 100 us, as at 1 kHz; the study of each result uses the shipped 10).
set -euo pipefail
out=${1:-out/convergence}
bin=${BIN:-target/release/tightloop}
seeds=${SEEDS:-1 2 3 4 5}
span=${SPAN:-10000}
# A copy of the binary, so that a rebuild during the campaign does not change it.
mkdir -p "$out"
cp "$bin" "$out/tightloop"
for rate in 1000 10000; do
  if [ "$rate" = 1000 ]; then cpu=${CPU_1KHZ:-300}; sub=10; else cpu=${CPU_10KHZ:-400}; sub=${SUBSTEPS_10KHZ:-1}; fi
  for seed in $seeds; do
    for law in nftsmc anftsmc; do
      dir="$out/$rate/$law-seed$seed"
      mkdir -p "$out/$rate"
      [ -f "$dir/tune.json" ] && continue
      nice -n 19 "$out/tightloop" tune --law "$law" --rate "$rate" --seed "$seed" --start paper \
        --span "$span" --substeps "$sub" --budget 1000000 --cpu-budget "$cpu" --quiet --out "$dir.partial" \
        > "$dir.log" 2>&1
      mv "$dir.partial" "$dir"
      echo "$(date -u +%FT%TZ) done $rate $law seed $seed"
    done
  done
done
