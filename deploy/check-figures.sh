#!/usr/bin/env bash
# Every decimal figure quoted in README.md's "## Results" section and in docs/findings.md
# must appear on the generated results page (docs/results.md) or in a BENCHMARK.md, where
# each figure names the command that printed it. A figure found nowhere is printed with its
# file and line, and the check fails. Run by deploy/test.sh before the long tests.
#
#   bash deploy/check-figures.sh [FILE...]   # default: README.md's results section, docs/findings.md
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"

sources=(docs/results.md)
while IFS= read -r f; do sources+=("$f"); done < <(git ls-files '*BENCHMARK.md' 2>/dev/null || find . -name BENCHMARK.md -not -path './target/*')
known="$(mktemp)"
trap 'rm -f "$known"' EXIT
grep -ohE '[0-9]+\.[0-9]+' "${sources[@]}" | sort -u > "$known"

# The text to check, as "file:line:text": README's Results section, then whole files.
quoted() {
  if [ "$#" -gt 0 ]; then
    for f in "$@"; do awk -v f="$f" '{ print f ":" NR ":" $0 }' "$f"; done
    return
  fi
  awk '/^## /{ on = ($0 == "## Results") } on { print "README.md:" NR ":" $0 }' README.md
  awk '{ print "docs/findings.md:" NR ":" $0 }' docs/findings.md
}

missing=0
checked=0
while IFS= read -r line; do
  where="${line%%:*}"; rest="${line#*:}"; ln="${rest%%:*}"; text="${rest#*:}"
  # Leave out what is not a quoted figure: versions (1.10.2), commits, file names, URLs.
  clean="$(printf '%s' "$text" | sed -E 's#https?://[^ )]*##g; s/`[^`]*`//g; s/[0-9]+\.[0-9]+\.[0-9]+//g; s/\b(v|sha256 |commit )[0-9a-f.]+//g')"
  for fig in $(printf '%s' "$clean" | grep -oE '(^|[^0-9A-Za-z_.])[0-9]+\.[0-9]+' | grep -oE '[0-9]+\.[0-9]+' || true); do
    checked=$((checked + 1))
    if ! grep -qxF "$fig" "$known"; then
      echo "$where:$ln: $fig is on neither docs/results.md nor a BENCHMARK.md: $text" >&2
      missing=$((missing + 1))
    fi
  done
done < <(quoted "$@")

if [ "$missing" -gt 0 ]; then
  echo "check-figures: $missing of $checked figures have no source (give each its page or benchmark entry, or remove it)" >&2
  exit 1
fi
echo "check-figures: all $checked figures found on docs/results.md or a BENCHMARK.md"
