#!/usr/bin/env bash
# Installs everything TES needs on a fresh Debian machine (idempotent): apt packages, a Python
# venv with the pinned export package, and the Rust builds. Source it to get the environment.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

need_apt=()
for pkg in libhdf5-dev pkg-config; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "== apt: ${need_apt[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
    echo "== python venv"
    python3 -m venv .venv
fi
# shellcheck disable=SC1091
. .venv/bin/activate
if ! python -c "import tes_export, torch, onnxruntime, h5py, hdf5plugin, pytest" 2>/dev/null \
   || [ export/pyproject.toml -nt .venv/.tes-installed ]; then
    echo "== pip install -e export[test] (torch is a large download the first time)"
    python -m pip install -q --upgrade pip
    python -m pip install -q -e "export[test]"
    touch .venv/.tes-installed
fi

ORT_LIB="$(python -c 'import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), "capi"))')/libonnxruntime.so.1.31.1"
export ORT_DYLIB_PATH="$ORT_LIB"
export TES_ROOT="$ROOT"

echo "== cargo build"
cargo build --workspace --all-targets --quiet
cargo build --quiet --manifest-path custom-ops/pylib/Cargo.toml
export TES_BIN="$ROOT/target/debug/tes"
export TES_OPS_LIBRARY="$ROOT/custom-ops/pylib/target/debug/libtes_ops_pylib.so"
