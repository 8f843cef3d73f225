#!/usr/bin/env bash
# J23: J22's recipe (F300's attention pretraining, the J11 joint stage, the
# same motor fine-tuning) with the joint stage run to STEPS joint steps
# (default 1 200, 2x J22's 600) before the motor fine-tuning, then the
# validation scenes (seed 2, 20 a cell). `j23.sh SEED [STEPS]` trains
# /work/runs/J23-s<SEED>. It starts from J22's own 600-step joint state where
# one was kept (/work/runs/snap-J22-s<SEED>-600), else from F300's state
# (f300-joint.sh's sources) with J22's first 600 joint steps. The joint state
# at the end of the joint steps, before the motor fine-tuning, is kept as
# /work/runs/snap-J23-s<SEED>-<STEPS>, so that a later run can go on with
# more joint steps; committed as models/milestones/J23-s<SEED>-<STEPS>, it is
# where a later session starts. docs/experiments.md, "Fourteenth session". Resumable:
# rerun it.
set -euo pipefail
SEED=${1:?usage: j23.sh SEED [STEPS]}
STEPS=${2:-1200}
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
HERE="$(cd "$(dirname "$0")" && pwd)"
R=/work/runs/J23-s$SEED
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/J23-s$SEED.log; }
field() { python3 -c "import json;t=json.load(open('$R/checkpoint/trainer.json'));print(t['$1'])"; }
snap() { [ -d "$1" ] || { mkdir -p "$1" && cp -r $R/checkpoint $R/metrics.csv $R/metrics-att.csv "$1"/; log "kept $1"; }; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  S=/work/runs/snap-J22-s$SEED-600
  M="$HERE/../J23-s$SEED-$STEPS"
  if [ -f "$M/checkpoint/trainer.json" ]; then
    # A committed joint state at STEPS (before the motor fine-tuning).
    mkdir -p $R && cp -r "$M"/checkpoint "$M"/metrics.csv "$M"/metrics-att.csv $R/
    log "copied the committed milestone J23-s$SEED-$STEPS"
  elif [ -f $S/checkpoint/trainer.json ]; then
    mkdir -p $R && cp -r $S/checkpoint $S/metrics.csv $S/metrics-att.csv $R/
    log "copied J22-s$SEED's 600-step joint state"
  else
    P=/work/runs/F300-s$SEED
    bash "$HERE/f300-state.sh" "$SEED"
    mkdir -p $R && cp -r $P/checkpoint $P/metrics-att.csv $R/
    log "copied F300-s$SEED's pretraining"
  fi
fi
if [ "$(field step)" = 0 ]; then
  log "J22's joint stage: 600 steps"
  $B train --resume --out $R --steps 600 --motor-steps 0 --att-interleave 1 --att-interleave-every 4 --att-rc-pairs
fi
if [ "$(field step)" -lt "$STEPS" ]; then
  log "joint steps to $STEPS"
  $B train --resume --out $R --steps "$STEPS" --motor-steps 0
fi
if [ "$(field motor_done)" != True ]; then
  snap /work/runs/snap-J23-s$SEED-$STEPS
  log "motor 1 500"
  $B train --resume --out $R --steps "$STEPS" --motor-steps 1500
fi
log "state: $(field att_step) $(field step) $(field motor_done)"
log "evaluation (validation scenes, seed 2, 20 a cell)"
$B eval --checkpoint $R --tasks all --clutter none,2-3 --trials 20 --seed 2 --out /work/runs/eval-probe-J23-s$SEED
log done
