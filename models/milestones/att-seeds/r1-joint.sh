#!/usr/bin/env bash
# J18: R1's attention pretraining (att-recipe.sh R1 SEED /work/data/d2), then
# J11m600's joint stage and motor fine-tuning on top, then the validation
# scenes (seed 2, 20 a cell). `r1-joint.sh SEED` trains /work/runs/J18-s<SEED>.
# docs/experiments.md, "Eleventh session". Resumable: rerun it.
set -euo pipefail
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
SEED=${1:?usage: r1-joint.sh SEED}
P=/work/runs/R1-s$SEED
R=/work/runs/J18-s$SEED
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/J18-s$SEED.log; }
state() { python3 -c "import json;t=json.load(open('$R/checkpoint/trainer.json'));print(t['att_step'],t['step'],t['motor_done'],t['plan']['steps'])"; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  if [ ! -f $P/checkpoint/trainer.json ] || [ "$(python3 -c "import json;print(json.load(open('$P/checkpoint/trainer.json'))['att_step'])")" -lt 1500 ]; then
    bash "$(dirname "$0")/att-recipe.sh" R1 $SEED /work/data/d2
  fi
  mkdir -p $R && cp -r $P/checkpoint $P/metrics-att.csv $R/
  log "copied R1-s$SEED's pretraining"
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
$B eval --checkpoint $R --tasks all --clutter none,2-3 --trials 20 --seed 2 --out /work/runs/eval-probe-J18-s$SEED
log done
