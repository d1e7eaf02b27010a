#!/usr/bin/env bash
# Installs what TES needs on a fresh Debian machine (idempotent; the steps are scripts/install.sh):
# apt packages, a Python venv (.venv) and the Rust builds. Run it, or source it
# (`. scripts/setup.sh`) to also get the environment (venv, ORT_DYLIB_PATH, TES_ROOT, TES_BIN) in
# your shell; a sourcing shell keeps its own options (the strict ones apply in install.sh only).
#
# TES_SETUP=demo: only what running a model needs, the onnxruntime wheel (tens of MB; no torch)
# and a lean `tes` binary (target/demo/tes: ONNX Runtime only, no tract). Default (full): the
# export package with torch and the test tools, and every Rust target (what scripts/test.sh needs).

_tes_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_tes_mode="${TES_SETUP:-full}"

if ! TES_SETUP="$_tes_mode" bash "$_tes_root/scripts/install.sh"; then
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
