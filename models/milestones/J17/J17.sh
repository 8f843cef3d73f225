#!/usr/bin/env bash
# J17: J11m600's recipe with training seed 1 (docs/experiments.md, tenth session).
exec "$(dirname "$0")/../j11-recipe.sh" J17 1
