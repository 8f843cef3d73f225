#!/usr/bin/env bash
# A variant of P7's attention pretraining (1 500 attention-only steps), as
# `att-seed.sh` but on data directory DATA and with EXTRA train flags:
# `att-recipe.sh NAME SEED DATA [EXTRA...]` trains /work/runs/NAME-s<SEED> (or
# /work/runs/$RUN when RUN is set), then
# runs `asor diagnose` on it (held-out seed 9001). docs/experiments.md,
# "Eleventh session". Resumable: rerun it.
set -euo pipefail
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
NAME=${1:?usage: att-recipe.sh NAME SEED DATA [EXTRA...]}
SEED=${2:?usage: att-recipe.sh NAME SEED DATA [EXTRA...]}
DATA=${3:?usage: att-recipe.sh NAME SEED DATA [EXTRA...]}
shift 3
RUN=${RUN:-$NAME-s$SEED}
R=/work/runs/$RUN
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/$RUN.log; }
att() { python3 -c "import json;print(json.load(open('$R/checkpoint/trainer.json'))['att_step'])"; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  log "attention pretraining (1 500 steps), seed $SEED, data $DATA, extra: $*"
  $B train --method asor-ea --data "$DATA" --steps 0 --motor-steps 0 --seqs 2 --seed $SEED \
    --checkpoint-every 100 --att-warmup 200 --att-ramp 300 --mask-grad straight-through --cut-rec-att --no-cut-split \
    --motor-batch 100 --motor-copies 8 --motor-target-noise 0.05 --att-pretrain 1500 --att-seqs 4 \
    --att-negatives --att-clutter-negatives --att-classify-local --out $R --att-local-sum "$@"
fi
if [ "$(att)" -lt 1500 ]; then log "resume"; $B train --resume --out $R; fi
log "diagnose"
$B diagnose --checkpoint $R --data /work/data/d1 --out /work/runs/diag-$RUN
$B diagnose --checkpoint $R --data /work/data/d1 --out /work/runs/diag-$RUN-bs --batch-stats
log done
