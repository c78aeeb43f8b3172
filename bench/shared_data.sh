# Sourced by the bench scripts that build datasets from the shared data (cross_capture.sh,
# calibrate.sh): goes to the repository root and sets their defaults. Environment: PYTHON
# (default python), SERIES and DISTRACTORS (the shared data), OUT (default bench/results),
# OMP_NUM_THREADS / MKL_NUM_THREADS (default 2).
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PYTHON:-python}
SERIES=${SERIES:-../shared/data/cc0-series}
DISTRACTORS=${DISTRACTORS:-../shared/data/cc0-panoramas}
OUT=${OUT:-bench/results}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2} MKL_NUM_THREADS=${MKL_NUM_THREADS:-2}
