#!/usr/bin/env bash
# F300's attention pretraining at SEED in /work/runs/F300-s<SEED>: left as it
# is if there, else copied from the committed milestone
# models/milestones/F300-s<SEED>, else trained again (`att-more.sh F F300
# SEED 1800`, deterministic). Used by f300-joint.sh and j23.sh.
set -euo pipefail
SEED=${1:?usage: f300-state.sh SEED}
HERE="$(cd "$(dirname "$0")" && pwd)"
P=/work/runs/F300-s$SEED
if [ ! -f $P/checkpoint/trainer.json ]; then
  if [ -f "$HERE/../F300-s$SEED/checkpoint/trainer.json" ]; then
    mkdir -p $P && cp -r "$HERE/../F300-s$SEED/checkpoint" "$HERE/../F300-s$SEED/metrics-att.csv" $P/
  else
    bash "$HERE/att-more.sh" F F300 "$SEED" 1800
  fi
fi
