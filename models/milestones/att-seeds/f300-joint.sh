#!/usr/bin/env bash
# J22: F300's attention pretraining (F's, P7's with `--att-area-floor 0.03`,
# resumed to 1 800 attention steps), then J11m600's joint stage and motor
# fine-tuning on top (the floor stays in the plan), then the validation
# scenes (seed 2, 20 a cell). `f300-joint.sh SEED` trains /work/runs/J22-s<SEED>.
# F300's state comes from /work/runs/F300-s<SEED>, else from the committed
# milestone models/milestones/F300-s<SEED>, else it is trained again
# (`att-more.sh F F300 SEED 1800`, deterministic). docs/experiments.md,
# "Thirteenth session". Resumable: rerun it.
set -euo pipefail
SEED=${1:?usage: f300-joint.sh SEED}
HERE="$(cd "$(dirname "$0")" && pwd)"
bash "$HERE/f300-state.sh" "$SEED"
exec bash "$HERE/att-joint.sh" F300 J22 "$SEED" /work/data/d1
