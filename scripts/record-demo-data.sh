#!/usr/bin/env bash
# Record the demo model's data set unless DATA_DIR already holds one: 3200 expert episodes of the
# four single-stage families, seed 5 (~110 k frames, 1.3 GB; not committed, and the same seed
# gives the same bytes). The one definition of that data set, for make-demo-model.sh (training)
# and make-demo-bundle.sh (int8 calibration).
#
#   scripts/record-demo-data.sh [DATA_DIR]      (default data/big3200)
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/big3200}
if [ ! -f "$DATA/index.json" ]; then
  cargo build --release -p dynamind-sim --bin dynamind-sim
  target/release/dynamind-sim record --tasks reach,pick_place_bin,pick_place_zone,push \
    --episodes 3200 --seed 5 --out "$DATA"
fi
