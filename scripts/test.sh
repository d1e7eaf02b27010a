#!/usr/bin/env bash
# Runs every test: Rust (cargo test) and Python (pytest: torch, onnxruntime, the Rust runtimes).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup.sh"
cd "$ROOT"
echo "== cargo test"
cargo test --workspace --quiet
cargo test --quiet --manifest-path custom-ops/pylib/Cargo.toml
echo "== pytest"
python -m pytest -q tests
