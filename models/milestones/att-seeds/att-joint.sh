#!/usr/bin/env bash
# An attention pretraining (att-recipe.sh PRE SEED DATA [EXTRA...], run
# /work/runs/PRE-s<SEED>), then J11m600's joint stage and motor fine-tuning on
# top, then the validation scenes (seed 2, 20 a cell):
# `att-joint.sh PRE JOINT SEED DATA [EXTRA...]` trains /work/runs/JOINT-s<SEED>.
# docs/experiments.md, "Eleventh session" (J18) and "Twelfth session" (J20).
# Resumable: rerun it.
set -euo pipefail
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
USAGE="usage: att-joint.sh PRE JOINT SEED DATA [EXTRA...]"
PRE=${1:?$USAGE}
JOINT=${2:?$USAGE}
SEED=${3:?$USAGE}
DATA=${4:?$USAGE}
shift 4
P=/work/runs/$PRE-s$SEED
R=/work/runs/$JOINT-s$SEED
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/$JOINT-s$SEED.log; }
state() { python3 -c "import json;t=json.load(open('$R/checkpoint/trainer.json'));print(t['att_step'],t['step'],t['motor_done'],t['plan']['steps'])"; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  if [ ! -f $P/checkpoint/trainer.json ] || [ "$(python3 -c "import json;print(json.load(open('$P/checkpoint/trainer.json'))['att_step'])")" -lt 1500 ]; then
    bash "$(dirname "$0")/att-recipe.sh" "$PRE" "$SEED" "$DATA" "$@"
  fi
  mkdir -p $R && cp -r $P/checkpoint $P/metrics-att.csv $R/
  log "copied $PRE-s$SEED's pretraining"
fi
read att step motor steps <<<"$(state)"
log "state: $att $step $motor $steps"
if [ "$steps" = 0 ]; then
  log "joint 600 + motor 1 500"
  $B train --resume --out $R --steps 600 --motor-steps 1500 --att-interleave 1 --att-interleave-every 4 --att-rc-pairs
elif [ "$motor" != True ] || [ "$step" -lt 600 ]; then
  log "resume joint/motor"
  $B train --resume --out $R
fi
log "state: $(state)"
log "evaluation (validation scenes, seed 2, 20 a cell)"
$B eval --checkpoint $R --tasks all --clutter none,2-3 --trials 20 --seed 2 --out /work/runs/eval-probe-$JOINT-s$SEED
log done
