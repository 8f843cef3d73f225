#!/usr/bin/env bash
# J20: F's attention pretraining (P7's with `--att-area-floor 0.03`, on d1),
# then J11m600's joint stage and motor fine-tuning on top (the floor stays in
# the plan), then the validation scenes (seed 2, 20 a cell).
# `floor-joint.sh SEED` trains /work/runs/J20-s<SEED>. docs/experiments.md,
# "Twelfth session". Resumable: rerun it.
set -euo pipefail
SEED=${1:?usage: floor-joint.sh SEED}
exec bash "$(dirname "$0")/att-joint.sh" F J20 "$SEED" /work/data/d1 --att-area-floor 0.03
