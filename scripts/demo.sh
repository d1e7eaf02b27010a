#!/usr/bin/env bash
# The demo: builds everything (first run: a few minutes), then runs the shipped model on a built-in
# synthetic stereo event sequence and writes colour disparity PNGs beside the ground truth.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup.sh" >&2
cd "$ROOT"
# The default output is the demo's own scratch folder: a rerun replaces it.
if [ -z "${1:-}" ]; then rm -rf out/demo; fi
exec "$TES_BIN" demo --out "${1:-out/demo}"
