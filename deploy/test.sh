#!/usr/bin/env bash
# skylane's test command: set up a fresh machine, build everything, run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh --system
# Every figure README's results summary and docs/findings.md quote is on the page or a
# BENCHMARK.md (cheap: before the long build).
bash deploy/check-figures.sh
# The layers first (cheap): no crate imports what ARCHITECTURE.md says it must never.
bash deploy/check-layers.sh
cargo build --workspace --all-targets --locked
# The backbone weights and ONNX Runtime into the model store, imported by the binary just built.
target="${CARGO_TARGET_DIR:-target}"
SKYLANE="$target/debug/skylane" bash models/setup-weights.sh
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-${SKYLANE_HOME:-$HOME/.skylane}/onnxruntime/libonnxruntime.so}"
cargo test --workspace --locked --no-fail-fast
