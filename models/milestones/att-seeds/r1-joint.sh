#!/usr/bin/env bash
# J18: R1's attention pretraining (att-recipe.sh R1 SEED /work/data/d2), then
# J11m600's joint stage and motor fine-tuning on top, then the validation
# scenes (seed 2, 20 a cell). `r1-joint.sh SEED` trains /work/runs/J18-s<SEED>.
# docs/experiments.md, "Eleventh session". Resumable: rerun it.
set -euo pipefail
SEED=${1:?usage: r1-joint.sh SEED}
exec bash "$(dirname "$0")/att-joint.sh" R1 J18 "$SEED" /work/data/d2
