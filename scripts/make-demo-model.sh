#!/usr/bin/env bash
# Reproduce runs/demo: record the demonstration data set with the sim, train the default DynaMind
# spec on it, and evaluate it closed loop. Same seeds → the same data set bytes and the same
# training run (burn flex backend, seeded init and sampling).
#
#   scripts/make-demo-model.sh [DATA_DIR] [RUN_DIR] [STEPS]
#
# The data set (400 expert episodes of the four single-stage families, ~14 k frames, ~165 MB) is
# not committed; this command recreates it byte for byte in a few seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/demo}
RUN=${2:-runs/demo}
STEPS=${3:-800}

cargo build -p dynamind-sim -p dynamind-trainer --bins
BIN=target/debug

if [ ! -f "$DATA/index.json" ]; then
  "$BIN/dynamind-sim" record --tasks reach,pick_place_bin,pick_place_zone,push \
    --episodes 400 --seed 1 --out "$DATA"
fi

# Training shares the machine; nice keeps interactive work responsive.
nice -n 10 "$BIN/dynamind-train" fit --data "$DATA" --out "$RUN" --steps "$STEPS" --seed 0
nice -n 10 "$BIN/dynamind-train" eval --run "$RUN" --episodes 100 --seed 1000 \
  --families reach,pick_place_bin,pick_place_zone,push
