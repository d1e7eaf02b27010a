#!/usr/bin/env bash
# Runs every test: Rust (cargo test) and Python (pytest: torch, onnxruntime, the Rust runtimes).
# Every suite runs even when an earlier one fails; the summary names each failed suite and the
# exit status is non-zero if any failed.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup.sh"
set -euo pipefail
cd "$ROOT"
echo "== setup: $SECONDS s"

failed=()
suite() {
    local name="$1"
    shift
    echo "== $name"
    local start=$SECONDS
    if ! "$@"; then
        failed+=("$name")
    fi
    # Each suite's time, so that a CI run slower than the last says which part grew.
    echo "== $name: $((SECONDS - start)) s"
}
# --no-fail-fast: every test binary runs, and cargo lists each one that failed.
suite "cargo test (workspace)" cargo test --workspace --quiet --no-fail-fast
# The demo's lean build (no tract): it compiles, and what differs in it works.
suite "cargo test (lean build, no tract)" bash -c "cargo check -p tes-cli --no-default-features --quiet &&
    cargo test -p tes-runtime --no-default-features --quiet --no-fail-fast --test lean --test shapes"
# The README's first command as a user runs it (the lean build into target/demo/, then the demo),
# and the lean binary's other conversions by running (inspect of a graph; convert refuses an
# existing folder before it runs the graph).
suite "demo (scripts/demo.sh)" bash -c 'out="$(mktemp -d)/demo" && bash scripts/demo.sh "$out" &&
    n=$(find "$out" -name "*.png" | wc -l) && echo "demo wrote $n frames" && [ "$n" -eq 40 ] &&
    target/demo/tes inspect models/mvsec-synthetic/model.onnx | grep -q "subgraph_04" &&
    { target/demo/tes convert models/mvsec-synthetic/model.onnx --out "$out" 2>&1 | grep -q "already exists"; }'
suite "cargo test (custom-ops/pylib)" cargo test --quiet --no-fail-fast --manifest-path custom-ops/pylib/Cargo.toml
suite "pytest" python -m pytest -q --durations=15 tests

if [ ${#failed[@]} -gt 0 ]; then
    echo "== FAILED: ${#failed[@]} suite(s):"
    printf '   %s\n' "${failed[@]}"
    exit 1
fi
echo "== all suites passed"
