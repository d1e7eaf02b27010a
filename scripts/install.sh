#!/usr/bin/env bash
# The install steps of scripts/setup.sh (idempotent): apt packages, the Python venv (.venv) and
# the Rust builds. Its own process on purpose: `set -e` is ignored inside a subshell whose status
# a caller tests (`if ! ( ... )`), and a failed pip install then went on unnoticed.
# TES_SETUP=demo: only the onnxruntime wheel and the lean `tes`; default (full): everything.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
mode="${TES_SETUP:-full}"
step() { echo "== $(date +%H:%M:%S) $*"; }

# Free disk, in GB, on the filesystem holding the checkout.
free_gb() { df -Pk . | awk 'NR == 2 { printf "%d", $4 / 1048576 }'; }
# What a first full install takes: torch and its CUDA libraries (~6 GB in .venv) and target/
# (~3 GB); the demo's ~1 GB. Said up front, so that a full disk is not found as an odd failure.
need_gb=10; [ "$mode" = demo ] && need_gb=1
if [ ! -x .venv/bin/python ] && [ "$(free_gb)" -lt "$need_gb" ]; then
    echo "warning: $(free_gb) GB free here; a first ${mode} install takes about ${need_gb} GB" >&2
fi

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

if [ ! -x .venv/bin/python ]; then
    step "python venv (.venv)"
    python3 -m venv .venv
fi
# shellcheck disable=SC1091
. .venv/bin/activate
# --no-cache-dir: pip's wheel cache would hold a second copy of torch (~3 GB) that nothing reads
# again; disk, not bandwidth, is what CI machines run out of.
pip_install() { python -m pip install -q --no-cache-dir --disable-pip-version-check "$@"; }

# One pip command downloads every wheel before it installs any: torch's ~3 GB of wheels beside
# its ~6 GB installed. Installing the resolved set one wheel at a time keeps the peak at what is
# installed plus the largest wheel.
pip_install_one_by_one() {
    local report
    report="$(mktemp)"
    python -m pip install -q --no-cache-dir --disable-pip-version-check --dry-run \
        --report "$report" "$@" >/dev/null
    python - "$report" <<'PY' | while read -r requirement; do pip_install --no-deps "$requirement"; done
import json, sys
for item in json.load(open(sys.argv[1]))["install"]:
    if "dir_info" in item.get("download_info", {}):
        continue  # the local project itself: the final install
    meta = item["metadata"]
    print(f"{meta['name']}=={meta['version']}")
PY
    rm -f "$report"
}

if [ "$mode" = demo ]; then
    if ! python -c "import onnxruntime" 2>/dev/null; then
        step "pip install onnxruntime (the ONNX Runtime library tes loads; no torch)"
        pip_install "onnxruntime==1.31.1" "numpy==2.4.6"
    fi
    # Lean: ONNX Runtime only, no tract (its crates are 5 of the full build's 8 minutes).
    step "cargo build -p tes-cli --no-default-features --profile demo (target/demo/tes; about 3 minutes the first time)"
    cargo build -p tes-cli --no-default-features --profile demo
else
    if ! python -c "import tes_export, torch, onnxruntime, h5py, hdf5plugin, pytest" 2>/dev/null \
       || [ export/pyproject.toml -nt .venv/.tes-installed ]; then
        step "pip install -e export[test] (torch is a large download the first time; $(free_gb) GB free)"
        pip_install --upgrade pip
        pip_install_one_by_one -e "export[test]"
        pip_install -e "export[test]"
        python -c "import tes_export, torch, onnxruntime, h5py, hdf5plugin, pytest"
        touch .venv/.tes-installed
    fi
    step "cargo build --workspace --all-targets"
    cargo build --workspace --all-targets
    step "cargo build custom-ops/pylib (the custom ops for Python onnxruntime)"
    cargo build --manifest-path custom-ops/pylib/Cargo.toml
fi
