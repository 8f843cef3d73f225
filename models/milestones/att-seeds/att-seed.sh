#!/usr/bin/env bash
# The attention pretraining of J11m600's recipe alone (P7's command: 1 500
# attention-only steps) on d1, with training seed SEED, into /work/runs/A<SEED>,
# then `asor diagnose` on it (held-out seed 9001). The step in
# docs/experiments.md "Eleventh session": is the pretraining's attention stable
# across seeds? Resumable: rerun it.
set -euo pipefail
SEED=${1:?usage: att-seed.sh SEED}
RUN=A$SEED exec "$(dirname "$0")/att-recipe.sh" A "$SEED" /work/data/d1
