#!/usr/bin/env bash
# Installs what TES needs on a fresh Debian machine (idempotent): apt packages, a Python venv
# (.venv) and the Rust builds. Run it, or source it (`. scripts/setup.sh`) to also get the
# environment (venv, ORT_DYLIB_PATH, TES_ROOT, TES_BIN) in your shell; a sourcing shell keeps its
# own options (the strict ones apply inside the install steps only).
#
# TES_SETUP=demo: only what running a model needs, the onnxruntime wheel (tens of MB; no torch)
# and a lean `tes` binary (target/demo/tes: ONNX Runtime only, no tract). Default (full): the export package with torch and the test tools, and
# every Rust target (what scripts/test.sh needs).

_tes_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_tes_mode="${TES_SETUP:-full}"

if ! (
    set -euo pipefail
    cd "$_tes_root"
    step() { echo "== $(date +%H:%M:%S) $*"; }

    need_apt=()
    for pkg in libhdf5-dev pkg-config; do
        dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
    done
    if [ ${#need_apt[@]} -gt 0 ]; then
        step "apt: ${need_apt[*]}"
        SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
    fi

    # --no-cache-dir: pip's wheel cache would hold a second copy of torch (~3 GB) that nothing
    # reads again; disk, not bandwidth, is what CI machines run out of.
    if [ ! -x .venv/bin/python ]; then
        step "python venv (.venv)"
        python3 -m venv .venv
    fi
    # shellcheck disable=SC1091
    . .venv/bin/activate
    if [ "$_tes_mode" = demo ]; then
        if ! python -c "import onnxruntime" 2>/dev/null; then
            step "pip install onnxruntime (the ONNX Runtime library tes loads; no torch)"
            python -m pip install -q --no-cache-dir --disable-pip-version-check "onnxruntime==1.31.1" "numpy==2.4.6"
        fi
        # Lean: ONNX Runtime only, no tract (its crates are 5 of the full build's 8 minutes).
        step "cargo build -p tes-cli --no-default-features --profile demo (target/demo/tes; about 3 minutes the first time)"
        cargo build -p tes-cli --no-default-features --profile demo
    else
        if ! python -c "import tes_export, torch, onnxruntime, h5py, hdf5plugin, pytest" 2>/dev/null \
           || [ export/pyproject.toml -nt .venv/.tes-installed ]; then
            step "pip install -e export[test] (torch is a large download the first time)"
            python -m pip install -q --no-cache-dir --upgrade pip
            python -m pip install -q --no-cache-dir -e "export[test]"
            touch .venv/.tes-installed
        fi
        step "cargo build --workspace --all-targets"
        cargo build --workspace --all-targets
        step "cargo build custom-ops/pylib (the custom ops for Python onnxruntime)"
        cargo build --manifest-path custom-ops/pylib/Cargo.toml
    fi
); then
    echo "scripts/setup.sh failed" >&2
    unset _tes_root _tes_mode
    # `return` when sourced (the shell stays open), `exit` when run.
    return 1 2>/dev/null || exit 1
fi

# shellcheck disable=SC1091
. "$_tes_root/.venv/bin/activate"
ORT_DYLIB_PATH="$(python -c 'import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), "capi"))')/libonnxruntime.so.1.31.1"
export ORT_DYLIB_PATH
export TES_ROOT="$_tes_root"
if [ "$_tes_mode" = demo ]; then
    export TES_BIN="$_tes_root/target/demo/tes"
else
    export TES_BIN="$_tes_root/target/debug/tes"
fi
if [ "$_tes_mode" != demo ]; then
    export TES_OPS_LIBRARY="$_tes_root/custom-ops/pylib/target/debug/libtes_ops_pylib.so"
fi
unset _tes_root _tes_mode
