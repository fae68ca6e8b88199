#!/usr/bin/env bash
# skylane's test command: set up a fresh machine, build everything, run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
# shellcheck disable=SC1091
[ -f "${SKYLANE_HOME:-$HOME/.skylane}/env.sh" ] && . "${SKYLANE_HOME:-$HOME/.skylane}/env.sh"
cargo build --workspace --all-targets --locked
cargo test --workspace --locked --no-fail-fast
