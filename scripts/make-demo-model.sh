#!/usr/bin/env bash
# Reproduce runs/demo: record the demonstration data set with the sim, train the default recipe
# (`TrainConfig::recipe`: FiLM keypoint encoder, 1800 encoder pre-training steps at lr 0.004 with
# the frame read-outs, the destination one included, then the encoder frozen and 20 000 policy
# steps at a peak lr of 0.002 on 64-frame segments, the action history dropped on a fifth of the
# trained ticks) on it, and evaluate it closed loop. Same seeds → the same data set bytes and the same training
# run (burn flex backend, seeded init and sampling): compare RUN_DIR's model.safetensors with
# runs/demo's (sha256sum). (Checked 2026-12-18 on the previous runs/demo, e49, through
# pre-training step 700, whose loss log matched to every printed digit; the whole run was not
# repeated. The runs/demo of sessions 14 (e53) and 15 (the frozen-encoder recipe) loaded their
# pre-training from an earlier run of the same pre-training configuration and seed (`fit
# --pretrained-from`); pre-training draws from its own seeded stream. Checked 2026-12-21 with a
# fresh build on a fresh machine: the inline pre-training of seed 0 matches runs/demo's
# pretrain.csv to 6 digits for 15 steps, then drifts in the 7th digit and ends at a mean read-out
# loss (last 50 steps) of 0.115 against 0.118, so a rerun is the same recipe but not the same bytes.)
#
#   scripts/make-demo-model.sh [DATA_DIR] [RUN_DIR] [STEPS]      (default RUN_DIR runs/demo-repro;
#                                                                 runs/demo is committed)
#
# The data set (scripts/record-demo-data.sh: 3200 expert episodes, 1.3 GB) is not committed;
# it is recreated byte for byte in a few seconds. Training takes about 45 min on a 2-core
# machine (release build; measured in parts: pre-training 880 s alone, the frozen encoder's
# embedding table 117-168 s, 20 000 policy steps 2031-2655 s beside another training, at about
# 3000 frames/s alone ≈ 1700 s; with 64-frame segments since session 27 a step costs the same:
# 2075 s beside another training, 3214 s beside release builds). runs/demo (since session 30,
# 2026-12-24) is such a run (trainer run ad02-s0, `runs/compare-drop02/dynamind-s0`: 2467 s beside
# another training) whose pre-training was loaded from runs/lab/plr4-s0, the same configuration
# and seed pre-trained in session 20 (`fit --pretrained-from`; its key matched); sessions 27-29's
# runs/demo was the same recipe with action dropout 0.5 (`runs/compare-seg64/dynamind-s0`). Since
# session 40 (2026-12-25) runs/demo is this script's run as it stands, the recipe with action
# chunks of 8 (trainer run k8-s0, `runs/compare-chunk8/dynamind-s0`, pre-trained inline beside
# two other trainings and a test build: pre-training 1634 s, the frame table 115 s, 20 000 policy
# steps in 2393 s at 1761 episode frames/s; 69 min from start to end).
# Session 41 ran the same command alone on the 2 cores: 2388 s (40 min; pre-training 836 s, the
# frame table 59 s, 20 000 policy steps 1490 s at 2828 episode frames/s).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/big3200}
RUN=${2:-runs/demo-repro}
STEPS=${3:-20000}

scripts/record-demo-data.sh "$DATA"
cargo build --release -p dynamind-trainer --bin dynamind-train
BIN=target/release

# Training shares the machine; nice keeps interactive work responsive.
nice -n 10 "$BIN/dynamind-train" fit --data "$DATA" --out "$RUN" --steps "$STEPS" --seed 0
# Every family (the four single-stage ones and composite), training and held-out phrasings.
nice -n 10 "$BIN/dynamind-train" eval --run "$RUN" --episodes 100 --seed 1000
nice -n 10 "$BIN/dynamind-train" eval --run "$RUN" --episodes 100 --seed 1000 --held-out \
  --name eval-held-out
