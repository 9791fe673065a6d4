#!/usr/bin/env bash
# Reproduce the demo bundles the runtime commits: runtime/bundles/demo-int8 (what `dynamind demo`
# runs) and runtime/bundles/demo-fp32, from the project's own pipeline:
#   sim record → train (scripts/make-demo-model.sh, unless RUN already holds a trained model)
#   → export (dynamind-export: int8 calibrated on the data set's frames, and fp32),
# each export checked against the run's golden file before anything is written.
#
#   scripts/make-demo-bundle.sh [DATA_DIR] [RUN_DIR]
#
# Then: cargo run --release -p dynamind-runtime --bin dynamind -- demo
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/big3200}
RUN=${2:-runs/demo}

if [ ! -f "$RUN/model.safetensors" ]; then
  scripts/make-demo-model.sh "$DATA" "$RUN"
fi
# The data set is not committed; record it again (same seed, same bytes) for int8 calibration.
scripts/record-demo-data.sh "$DATA"

cargo build -p dynamind-exporter --bin dynamind-export
nice -n 10 target/debug/dynamind-export --run "$RUN" --out runtime/bundles/demo-int8 \
  --precision int8 --calibration "$DATA"
nice -n 10 target/debug/dynamind-export --run "$RUN" --out runtime/bundles/demo-fp32 \
  --precision fp32
# The trainer's golden for exactly this model travels with the bundles, so the runtime's parity
# test (runtime/tests/demo_bundle.rs) never compares a bundle with a newer run's golden.
cp "$RUN/golden.safetensors" runtime/bundles/golden.safetensors
(cd "$RUN" && sha256sum model.safetensors golden.safetensors spec.json) > runtime/bundles/SOURCE
echo "run: $RUN" >> runtime/bundles/SOURCE
du -sh runtime/bundles/demo-int8 runtime/bundles/demo-fp32 runtime/bundles/golden.safetensors
