#!/bin/bash
# The edge box's whole session on a real kernel bus: in an aarch64 QEMU guest (2 vCPUs),
# `dynamind-sim firmware` and the cross-compiled `dynamind run` (demo int8 bundle) drive seeded
# demo episodes over vcan0 as two processes, candump capturing; then the fault cases (e-stop by
# cansend, heartbeat loss, link down). The verdict is runtime/tests/vcan_session.rs's, in the guest.
#
#   ci/vcan/session.sh [--seed S] [--family F] [--episodes N]     (default 1000 reach 10)
#
# 1. builds the aarch64 binaries and the session test in the dev profile (deps at opt-level 2:
#    the same artifacts ci/aarch64-tests.sh builds, so CI adds only links);
# 2. runs the in-process demo on the same seeds with the same aarch64 binary under
#    qemu-aarch64-static (QEMU_CPU=cortex-a72, the guest's CPU, so tract picks the same kernels)
#    → target/vcan-session/episodes/expected.json;
# 3. boots the guest with the binaries, the bundle and the expected results (/data/episodes).
# Results come back in target/vcan-qemu/aarch64/out/ (episodes.txt and the fault-case captures;
# VCAN_WORK=DIR uses another harness work dir).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
cd "$ROOT"
SEED=1000 FAMILY=reach N=10
while [ $# -gt 0 ]; do
  case $1 in
    --seed) SEED=$2; shift 2 ;;
    --family) FAMILY=$2; shift 2 ;;
    --episodes) N=$2; shift 2 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "session: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
T=aarch64-unknown-linux-gnu
BIN=target/$T/debug
T0=$(date +%s)
# The package selection of ci/aarch64-tests.sh (same features → no rebuild of tract; building
# the runtime's test targets builds its binary); the sim has no tract, so building it alone is cheap.
PKGS="-p dynamind-firmware-config -p dynamind-runtime"
# shellcheck disable=SC2086
nice -n 10 cargo test --no-run --target $T $PKGS
nice -n 10 cargo build --target $T -p dynamind-sim --bin dynamind-sim
D=target/vcan-session/episodes
rm -rf "$D"; mkdir -p "$D"
cp -r runtime/bundles/demo-int8 "$D/"
echo "$SEED $FAMILY $N" > "$D/demo-args"
T1=$(date +%s)
QEMU_CPU=cortex-a72 qemu-aarch64-static "$BIN/dynamind" demo --bundle "$D/demo-int8" \
  --seed "$SEED" --families "$FAMILY" --episodes "$N" --json "$D/expected.json" | tail -8
T2=$(date +%s)
W=${VCAN_WORK:-target/vcan-qemu/aarch64}
ci/vcan/run.sh --arch aarch64 --smp 2 --timeout 600 --work "$W" --guest ci/vcan/guest-session.sh --tests "$PKGS --test vcan_session" \
  --bin "$BIN/dynamind" --bin "$BIN/dynamind-sim" --data "$D"
T3=$(date +%s)
grep -a -h 'VCAN-EPISODES\|VCAN-FAULT' "$W/serial.log" | tr -d '\r' || true
echo "VCAN-SESSION PASS build_s=$((T1 - T0)) host_demo_s=$((T2 - T1)) guest_s=$((T3 - T2))"
