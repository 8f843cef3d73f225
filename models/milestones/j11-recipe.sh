#!/usr/bin/env bash
# J11m600's whole recipe (docs/experiments.md, J11 and J11m600) as one run NAME with
# training seed SEED: `j11-recipe.sh NAME SEED`; evaluated on the validation scenes
# (seed 2, 20 a cell) only. Resumable: rerun it; every stage resumes from its
# checkpoint.
set -euo pipefail
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
NAME=${1:?usage: j11-recipe.sh NAME SEED}
SEED=${2:?usage: j11-recipe.sh NAME SEED}
R=/work/runs/$NAME
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/$NAME.log; }
state() { python3 -c "import json;t=json.load(open('$R/checkpoint/trainer.json'));print(t['att_step'],t['step'],t['motor_done'],t['plan']['steps'])"; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  log "attention pretraining (1 500 steps), seed $SEED"
  $B train --method asor-ea --data /work/data/d1 --steps 0 --motor-steps 0 --seqs 2 --seed $SEED \
    --checkpoint-every 100 --att-warmup 200 --att-ramp 300 --mask-grad straight-through --cut-rec-att --no-cut-split \
    --motor-batch 100 --motor-copies 8 --motor-target-noise 0.05 --att-pretrain 1500 --att-seqs 4 \
    --att-negatives --att-clutter-negatives --att-classify-local --out $R --att-local-sum
fi
read att step motor steps <<<"$(state)"
log "state: $att $step $motor $steps"
if [ "$steps" = 0 ]; then
  if [ "$att" -lt 1500 ]; then $B train --resume --out $R; fi
  log "joint 600 + motor 1 500"
  $B train --resume --out $R --steps 600 --motor-steps 1500 --att-interleave 1 --att-interleave-every 4 --att-rc-pairs
elif [ "$motor" != True ] || [ "$step" -lt 600 ]; then
  log "resume joint/motor"
  $B train --resume --out $R
fi
log "state: $(state)"
log "evaluation (validation scenes, seed 2, 20 a cell)"
$B eval --checkpoint $R --tasks all --clutter none,2-3 --trials 20 --seed 2 --out /work/runs/eval-probe-$NAME
log done
