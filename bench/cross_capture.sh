#!/usr/bin/env bash
# The CROSS-CAPTURE benchmark (issue 10, docs/eval-cross-capture.md): builds the dataset at
# both query sizes (640 px wide: a phone photo downscaled; 250 px: the paper's small crops)
# and runs the whole `panoloc eval run` table on each, one after the other.
#
#   bench/cross_capture.sh                         # every row, both sizes
#   bench/cross_capture.sh --methods default views8 --max-queries 20   # a quick look
#
# Extra arguments go to `eval run`. Environment: PYTHON (default python), SERIES,
# DISTRACTORS (the shared data), OUT (default bench/results), WIDTHS (default "640 250").
set -euo pipefail
source "$(dirname "$0")/shared_data.sh"  # cd to the repository root; PY, SERIES, DISTRACTORS, OUT
for width in ${WIDTHS:-640 250}; do
  "$PY" -m app.cli eval make-cross-capture --series "$SERIES" --distractors "$DISTRACTORS" \
    --out "$OUT/cc0-cross-capture-$width" --width-px "$width" --n-per-member 6 --seed 0 \
    --no-progress
  "$PY" -m app.cli eval run "$OUT/cc0-cross-capture-$width" --out "$OUT/cross-capture-$width" "$@"
done
