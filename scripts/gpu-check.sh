#!/usr/bin/env bash
# The whole GPU check from a prebuilt release binary, for GPU machines without cargo:
#   1. every parity fixture (tests/fixtures/public and extra) on the GPU adapter, with the
#      register-blocked and with the shared-memory ("tiled") kernels;
#   2. `bench --backend gpu` on the real 512 DPT architecture (per-stage GFLOP/s), both styles;
#   3. `bench --render` (3D view frame time at 400k points).
# Usage: scripts/gpu-check.sh [D2VIZ_BINARY]   (default: $D2VIZ, else target/release/d2viz)
# Build the binary elsewhere with `cargo build --release` and bring it with the checkout.
# ARCH and PAIRS change the benchmark (default dust3r-512-dpt, 3 timed pairs).
# Exit status: non-zero when a parity check fails or a step cannot run. Each step says which
# adapter it ran on; with EXPECT_HARDWARE=1 a software adapter (lavapipe) is a failure.
set -uo pipefail
cd "$(dirname "$0")/.."

BIN=${1:-${D2VIZ:-target/release/d2viz}}
if [ ! -x "$BIN" ]; then
    echo "gpu-check: no d2viz binary at $BIN (pass its path, or set D2VIZ)" >&2
    exit 2
fi
# Mesa complains on every adapter probe without a runtime dir.
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
    XDG_RUNTIME_DIR=$(mktemp -d)
    export XDG_RUNTIME_DIR
fi

status=0
LOG=$(mktemp)
step() {
    echo "== $*"
    "$@" 2>&1 | tee -a "$LOG"
    local rc=${PIPESTATUS[0]}
    if [ "$rc" -ne 0 ]; then
        echo "gpu-check: FAILED ($rc): $*"
        status=1
    fi
}

"$BIN" --version
for kernels in register tiled; do
    step "$BIN" parity --fixtures tests/fixtures/public tests/fixtures/extra --backend gpu --kernels "$kernels"
done
for kernels in register tiled; do
    step env D2VIZ_GPU_KERNELS="$kernels" "$BIN" bench --arch "${ARCH:-dust3r-512-dpt}" --backend gpu --pairs "${PAIRS:-3}"
done
step "$BIN" bench --render

if grep -q "(Vulkan, Cpu)\|llvmpipe\|lavapipe" "$LOG"; then
    echo "gpu-check: note: ran on a software adapter (lavapipe), not a GPU"
    if [ "${EXPECT_HARDWARE:-0}" = 1 ]; then
        status=1
    fi
fi
rm -f "$LOG"
if [ "$status" -eq 0 ]; then echo "gpu-check: all steps passed"; else echo "gpu-check: some steps FAILED"; fi
exit "$status"
