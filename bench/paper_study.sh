#!/usr/bin/env bash
# The paper's simulation study (docs/results.md), exactly as run for that page.
# Two chains, one per core: the ideal sim and the sim with the prototype's
# hardware-like effects (with the controller's matched compensation,
# ltdm_bringup/config/prototype.yaml). About 30 minutes on 2 cores.
# Then: bash bench/paper_study.sh analyze   (tables and plots into docs/results/)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$("$root/scripts/venv" | tail -n 1)"
ltdm="$venv/bin/ltdm"
export MPLBACKEND=Agg
if [ "${1:-run}" = "run" ]; then
  mkdir -p runs  # each chain's output goes to runs/study-*.log
  (
    "$ltdm" sweep compare --iterations 100 --out-dir runs/study-ideal
    "$ltdm" sweep load --iterations 20 --out-dir runs/study-ideal
  ) > runs/study-ideal.log 2>&1 &
  (
    "$ltdm" sweep compare --effects --iterations 40 --out-dir runs/study-effects
    "$ltdm" sweep load --effects --iterations 20 --out-dir runs/study-effects
  ) > runs/study-effects.log 2>&1 &
  wait
  # Open-loop replay of the 40th iteration (k = 39) of the comparison's DDILC run under every
  # load: the same as `ltdm sweep replay`, without learning again.
  for s in ideal effects; do
    d=runs/study-$s
    for f in 0.0 0.05 0.1 0.15 0.2 0.25 0.3; do
      pct=$(printf '%02d' "$(echo "$f * 100 / 1" | bc)")
      "$ltdm" replay $d/compare/ddilc.mcap --iteration 39 --load-fraction $f \
        --out $d/replay/replay39-load${pct}pct.mcap --set record.overwrite=true
    done >> runs/study-$s.log 2>&1
  done
else
  for s in ideal effects; do
    d=runs/study-$s
    "$ltdm" analyze $d/compare/ddilc.mcap $d/compare/pilc.mcap $d/compare/cmc.mcap $d/compare/pid.mcap \
      --plots docs/results/compare-$s > docs/results/compare-$s.txt
    "$ltdm" analyze $d/load/*.mcap --plots docs/results/load-$s > docs/results/load-$s.txt
    "$ltdm" analyze $d/replay/*.mcap --plots docs/results/replay-$s > docs/results/replay-$s.txt
  done
fi
