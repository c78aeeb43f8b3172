#!/usr/bin/env bash
# Refit `confidence` (app/vision/ranking/confidence.py) on the cross-capture and sanity benchmarks
# (issue 10): builds eight datasets from the shared data, runs the default pipeline of
# `panoloc eval run` on each and fits the logistic on all of their results.
#
#   bench/calibrate.sh            # build, evaluate, print the reliability tables
#   bench/calibrate.sh --write    # ... and write the coefficients (and background) into the module
#
# The datasets, at both query sizes (640 px wide and 250 px):
# - the benchmarks of docs/eval-cross-capture.md and docs/eval-sanity.md (seed 0: 108
#   cross-capture queries, 98 sanity queries per size);
# - CALIBRATION sets of the same protocols with other queries (seed 1: 24 per series member =
#   432 cross-capture queries, 6 per panorama = 294 sanity queries per size). On the 412
#   benchmark queries alone a 10-point bin holds 20-60 queries, too few to tell a
#   miscalibration from sampling noise; with the calibration sets 2,056 queries.
# - the ABSENT-PLACE variant of each cross-capture set (`--leave-out series`: every member of
#   the query's series left out, a place the database does not hold): the background
#   (`--absent`), and rows, all wrong, in the fit;
# - images of no place (bench/blank_queries.py: noise, blank frames, patterns; `--blank`)
#   against the 640 px cross-capture database: rows, all wrong, in the fit.
# Extra arguments go to bench/calibrate_confidence.py. Environment: PYTHON (default python),
# OUT (default bench/results), SERIES and DISTRACTORS (the shared data).
set -euo pipefail
source "$(dirname "$0")/shared_data.sh"  # cd to the repository root; PY, SERIES, DISTRACTORS, OUT
results=()
absent=()
evaluate() {  # dataset folder [array name] -> results.json of its default pipeline
  local name=$1
  local -n into=${2:-results}
  "$PY" -m app.cli eval run "$OUT/$name" --out "$OUT/calibration/$name" --methods default \
    --no-progress >/dev/null
  into+=("$OUT/calibration/$name/results.json")
}
for width in 640 250; do
  for seed in 0 1; do
    if [ "$seed" = 0 ]; then per_member=6; per_pano=2; tag=""; else per_member=24; per_pano=6; tag="-cal"; fi
    "$PY" -m app.cli eval make-cross-capture --series "$SERIES" --distractors "$DISTRACTORS" \
      --out "$OUT/cc0-cross-capture-$width$tag" --width-px "$width" \
      --n-per-member "$per_member" --seed "$seed" --no-progress >/dev/null
    evaluate "cc0-cross-capture-$width$tag"
    "$PY" -m app.cli eval make-cross-capture --series "$SERIES" --distractors "$DISTRACTORS" \
      --out "$OUT/cc0-absent-$width$tag" --width-px "$width" --leave-out series \
      --n-per-member "$per_member" --seed "$seed" --no-progress >/dev/null
    evaluate "cc0-absent-$width$tag" absent
    "$PY" -m app.cli eval make-queries --panoramas "$DISTRACTORS" --sanity \
      --out "$OUT/cc0-sanity-$width$tag" --width-px "$width" \
      --n-per-pano "$per_pano" --seed "$seed" --no-progress >/dev/null
    evaluate "cc0-sanity-$width$tag"
  done
done
blank=()
"$PY" bench/blank_queries.py "$OUT/cc0-cross-capture-640" "$OUT/cc0-blank" --seed 1 >/dev/null
evaluate cc0-blank blank
"$PY" bench/calibrate_confidence.py "${results[@]}" --absent "${absent[@]}" --blank "${blank[@]}" "$@"
