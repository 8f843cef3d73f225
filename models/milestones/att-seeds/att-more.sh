#!/usr/bin/env bash
# More attention-only steps on top of a finished pretraining, with EXTRA
# flags set at the resume: `att-more.sh FROM NAME SEED STEPS [EXTRA...]`
# copies /work/runs/FROM-s<SEED> (running `att-recipe.sh` first for F, the
# only FROM it knows how to make) to /work/runs/NAME-s<SEED>, resumes it to
# STEPS attention steps with EXTRA (e.g. `--att-area-ceiling 0.15`), then
# runs `asor diagnose` (held-out seed 9001). docs/experiments.md,
# "Thirteenth session" (H and F300). Resumable: rerun it.
set -euo pipefail
B=${B:-/work/runs/bin/asor}
export RAYON_NUM_THREADS=1 ASOR_KERNEL_THREADS=1
USAGE="usage: att-more.sh FROM NAME SEED STEPS [EXTRA...]"
FROM=${1:?$USAGE}
NAME=${2:?$USAGE}
SEED=${3:?$USAGE}
STEPS=${4:?$USAGE}
shift 4
P=/work/runs/$FROM-s$SEED
R=/work/runs/$NAME-s$SEED
log() { echo "$(date -u +%FT%TZ) $*" >> /work/runs/$NAME-s$SEED.log; }
att() { python3 -c "import json;print(json.load(open('$1/checkpoint/trainer.json'))['att_step'])"; }
if [ ! -f $R/checkpoint/trainer.json ]; then
  if [ ! -f $P/checkpoint/trainer.json ] || [ "$(att $P)" -lt 1500 ]; then
    [ "$FROM" = F ] || { echo "no finished $P" >&2; exit 1; }
    B=$B bash "$(dirname "$0")/att-recipe.sh" F "$SEED" /work/data/d1 --att-area-floor 0.03
  fi
  mkdir -p $R && cp -r $P/checkpoint $P/metrics-att.csv $R/
  log "copied $FROM-s$SEED's pretraining ($(att $R) attention steps)"
fi
if [ "$(att $R)" -lt "$STEPS" ]; then
  log "resume to $STEPS attention steps, extra: $*"
  $B train --resume --out $R --att-pretrain "$STEPS" "$@"
fi
log "diagnose"
$B diagnose --checkpoint $R --data /work/data/d1 --out /work/runs/diag-$NAME-s$SEED
$B diagnose --checkpoint $R --data /work/data/d1 --out /work/runs/diag-$NAME-s$SEED-bs --batch-stats
log done
