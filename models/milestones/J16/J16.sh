#!/usr/bin/env bash
# J16: J11m600's recipe with training seed 2 (docs/experiments.md, tenth session).
exec "$(dirname "$0")/../j11-recipe.sh" J16 2
