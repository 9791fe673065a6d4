#!/usr/bin/env bash
# Installs ONNX Runtime's shared library for the `ort-peer` feature of dynamind-runtime.
#
# The `ort` crate is built with `load-dynamic` (its default features download a binary at build
# time, which fails without network access to that host), so the library is loaded at run time.
# It comes from the `onnxruntime` wheel on PyPI, installed into a private virtualenv so the
# system Python is untouched. Prints the library path; export it as ORT_DYLIB_PATH.
#
# Usage: scripts/install-onnxruntime.sh [VENV_DIR]   (default: target/onnxruntime-venv)
# Env:   ORT_VERSION (default 1.32.0, the version the peer was measured with)
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$root/target/onnxruntime-venv}"
version="${ORT_VERSION:-1.32.0}"

if [[ ! -x "$venv/bin/python" ]]; then
    python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "onnxruntime==$version"

lib="$("$venv/bin/python" - <<'PY'
import glob, os, onnxruntime
capi = os.path.join(os.path.dirname(onnxruntime.__file__), "capi")
libs = sorted(glob.glob(os.path.join(capi, "libonnxruntime.so*")))
if not libs:
    raise SystemExit(f"no libonnxruntime.so* in {capi}")
print(libs[-1])
PY
)"
# A stable name next to the venv, so scripts and docs need not know the wheel's version suffix.
ln -sf "$lib" "$venv/libonnxruntime.so"
echo "$venv/libonnxruntime.so"
