#!/bin/bash
# Cross-build the given packages' test suites for aarch64 and run them under qemu-aarch64-static.
#
#   ci/aarch64-tests.sh [PACKAGE ...]      (default: dynamind-firmware-config dynamind-runtime)
#
# Needs (Debian): gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user-static, and
# `rustup target add aarch64-unknown-linux-gnu` (rust-toolchain.toml lists it already).
# The linker, +crt-static and the qemu runner come from .cargo/config.toml, so `cargo test
# --target aarch64-unknown-linux-gnu` runs every test binary through qemu-aarch64-static.
# Emulated timings mean nothing; this checks that the code is correct on the edge box's ISA
# (alignment, endianness-free parsing, NEON kernel selection in tract).
set -euo pipefail
cd "$(dirname "$0")/.."
T=aarch64-unknown-linux-gnu
PKGS=("$@")
[ ${#PKGS[@]} -gt 0 ] || PKGS=(dynamind-firmware-config dynamind-runtime)

for tool in aarch64-linux-gnu-gcc qemu-aarch64-static; do
  command -v "$tool" >/dev/null || {
    echo "aarch64-tests: $tool not found; apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user-static" >&2
    exit 2
  }
done
rustup target list --installed 2>/dev/null | grep -qx "$T" || rustup target add "$T"

T0=$(date +%s)
ARGS=()
for p in "${PKGS[@]}"; do ARGS+=(-p "$p"); done
# Build first (timed apart from the run, since the build dominates and is cached between runs).
nice -n 10 cargo test --target "$T" "${ARGS[@]}" --no-run
T1=$(date +%s)
# One test thread: qemu-user emulation of several threads on a 2-core machine only adds noise.
# Tests that spawn the target's own binaries need the emulator named (no binfmt_misc here).
DYNAMIND_TEST_RUNNER=qemu-aarch64-static cargo test --target "$T" "${ARGS[@]}" -- --test-threads=1
T2=$(date +%s)
echo "AARCH64-TESTS PASS packages=${PKGS[*]} build_s=$((T1 - T0)) run_s=$((T2 - T1))"
