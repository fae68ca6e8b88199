#!/usr/bin/env bash
# Runs the operator's guide as written: every ```sh block of docs/operating.md (or the file
# given), in order, as one bash script with `set -euo pipefail`, in a fresh home folder, so
# that the guide's throw-away fleet touches nothing of the caller's. A block preceded by a
# `<!-- not run: why -->` line is skipped. `skylane` must be on PATH (the e2e test
# tests/operating_guide.rs puts the freshly built one there).
#
#   bash deploy/run-guide.sh [GUIDE.md]      # prints each block's heading line, then its output
#   SKYLANE_GUIDE_KEEP=1 bash deploy/run-guide.sh   # keep the work folder afterwards (removed on success otherwise)
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
guide="${1:-$repo/docs/operating.md}"
[ -f "$guide" ] || { echo "run-guide: no such guide: $guide" >&2; exit 2; }
command -v skylane >/dev/null || { echo "run-guide: skylane is not on PATH (cargo install --path services/cli, or PATH=target/debug:\$PATH)" >&2; exit 2; }

work="$(mktemp -d "${TMPDIR:-/tmp}/skylane-guide.XXXXXX")"
script="$work/guide.sh"
# The model store (backbone weights, ONNX Runtime) stays the caller's: only HOME is fresh.
export SKYLANE_HOME="${SKYLANE_HOME:-$HOME/.skylane}"
export HOME="$work/home"
mkdir -p "$HOME"

{
  echo 'set -euo pipefail'
  echo 'trap '"'"'jobs -p | xargs -r kill 2>/dev/null || true'"'"' EXIT'
  awk -v guide="$guide" '
    /^<!-- not run/ { skip = 1; next }
    /^```sh[[:space:]]*$/ && !inblock {
      inblock = 1; n++
      if (skip) { keep = 0; skip = 0; next }
      keep = 1
      printf "echo %c### block %d (%s:%d)%c\n", 39, n, guide, NR, 39
      next
    }
    /^```[[:space:]]*$/ && inblock { inblock = 0; keep = 0; next }
    inblock && keep { print; next }
    !inblock && NF { skip = skip && /^[[:space:]]*$/ }
  ' "$guide"
} > "$script"

blocks=$(grep -c '^echo .### block' "$script" || true)
[ "$blocks" -gt 0 ] || { echo "run-guide: no \`\`\`sh block in $guide" >&2; exit 2; }
echo "run-guide: $blocks blocks of $guide in $work (HOME=$HOME)"
start=$SECONDS
cd "$repo"
if bash "$script"; then
  echo "run-guide: every block ran ($((SECONDS - start)) s)"
  if [ -n "${SKYLANE_GUIDE_KEEP:-}" ]; then echo "run-guide: work folder kept: $work"; else rm -rf "$work"; fi
else
  rc=$?
  echo "run-guide: FAILED (exit $rc) in the last block printed above; work folder $work" >&2
  exit "$rc"
fi
