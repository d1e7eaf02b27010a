#!/usr/bin/env bash
# The demo: installs what running a model needs (the onnxruntime wheel, no torch) and builds a
# lean `tes` binary (ONNX Runtime only; about 3 minutes on 2 cores the first time, progress
# shown), then runs the shipped model on the built-in synthetic stereo event sequence
# (models/demo-sequence) and writes colour disparity PNGs beside the ground truth. Afterwards
# `target/demo/tes` runs on your own data (README).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export TES_SETUP=demo
# shellcheck disable=SC1091
. "$ROOT/scripts/setup.sh" >&2
cd "$ROOT"
# The default output is the demo's own scratch folder: a rerun replaces it.
if [ -z "${1:-}" ]; then rm -rf out/demo; fi
echo "== $(date +%H:%M:%S) tes demo" >&2
exec "$TES_BIN" demo --out "${1:-out/demo}"
