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
  (
    "$ltdm" sweep compare --iterations 100 --out-dir runs/study-ideal
    "$ltdm" sweep load --iterations 20 --out-dir runs/study-ideal
    "$ltdm" sweep replay --iterations 41 --replay-iteration 40 --out-dir runs/study-ideal
  ) > runs/study-ideal.log 2>&1 &
  (
    "$ltdm" sweep compare --effects --iterations 40 --out-dir runs/study-effects
    "$ltdm" sweep load --effects --iterations 20 --out-dir runs/study-effects
    "$ltdm" sweep replay --effects --iterations 41 --replay-iteration 40 --out-dir runs/study-effects
  ) > runs/study-effects.log 2>&1 &
  wait
else
  for s in ideal effects; do
    d=runs/study-$s
    "$ltdm" analyze $d/compare/ddilc.mcap $d/compare/pilc.mcap $d/compare/cmc.mcap $d/compare/pid.mcap \
      --plots docs/results/compare-$s > docs/results/compare-$s.txt
    "$ltdm" analyze $d/load/*.mcap --plots docs/results/load-$s > docs/results/load-$s.txt
    "$ltdm" analyze $d/replay/*.mcap --plots docs/results/replay-$s > docs/results/replay-$s.txt
  done
fi
