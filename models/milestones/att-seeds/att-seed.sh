#!/usr/bin/env bash
# The attention pretraining of J11m600's recipe alone (P7's command: 1 500
# attention-only steps), with training seed SEED, into /work/runs/A<SEED>, then
# `asor diagnose` on it (held-out seed 9001). The step in docs/experiments.md
# "Eleventh session": is the pretraining's attention stable across seeds?
# Resumable: rerun it; the pretraining resumes from its checkpoint.
set -euo pipefail
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
SEED=${1:?usage: att-seed.sh SEED}
R=/work/runs/A$SEED
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/A$SEED.log; }
att() { python3 -c "import json;print(json.load(open('$R/checkpoint/trainer.json'))['att_step'])"; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  log "attention pretraining (1 500 steps), seed $SEED"
  $B train --method asor-ea --data /work/data/d1 --steps 0 --motor-steps 0 --seqs 2 --seed $SEED \
    --checkpoint-every 100 --att-warmup 200 --att-ramp 300 --mask-grad straight-through --cut-rec-att \
    --motor-batch 100 --motor-copies 8 --motor-target-noise 0.05 --att-pretrain 1500 --att-seqs 4 \
    --att-negatives --att-clutter-negatives --att-classify-local --out $R --att-local-sum
fi
if [ "$(att)" -lt 1500 ]; then log "resume"; $B train --resume --out $R; fi
log "diagnose"
$B diagnose --checkpoint $R --data /work/data/d1 --out /work/runs/diag-A$SEED
$B diagnose --checkpoint $R --data /work/data/d1 --out /work/runs/diag-A$SEED-bs --batch-stats
log done
