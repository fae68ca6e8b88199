#!/usr/bin/env bash
# The layering check: every crate's "must never import" column of ARCHITECTURE.md's crate
# table against the dependency graph `cargo metadata` resolves (normal and build
# dependencies, direct or through another crate; dev-dependencies are the tests' own).
# Exits 1 naming each forbidden import and the path it comes through.
set -euo pipefail
cd "$(dirname "$0")/.."
meta="$(mktemp)"
trap 'rm -f "$meta"' EXIT
cargo metadata --format-version 1 --locked >"$meta"
python3 - "$meta" ARCHITECTURE.md <<'PY'
import json, re, sys

meta = json.load(open(sys.argv[1]))
members = set(meta["workspace_members"])
name_of = {p["id"]: p["name"] for p in meta["packages"] if p["id"] in members}

# The crate table: | `crate` ... | job | may import | must never import |
rules, table = {}, False
for line in open(sys.argv[2], encoding="utf-8"):
    if line.startswith("| crate | job | may import | must never import |"):
        table = True
        continue
    if table and not line.startswith("|"):
        break
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if not table or len(cells) != 4 or set(cells[0]) <= set("-"):
        continue
    crate = re.match(r"`([^`]+)`", cells[0])
    if crate:
        rules[crate.group(1)] = re.findall(r"`([^`]+)`", cells[3])
if not rules:
    sys.exit("check-layers: no crate table found in ARCHITECTURE.md")

known = set(name_of.values())
problems = [f"ARCHITECTURE.md names {c}, no crate of the workspace" for c in rules if c not in known]
problems += [f"{c} is in the workspace but not in ARCHITECTURE.md's crate table" for c in sorted(known - set(rules))]

# Direct workspace dependencies (normal or build) of every workspace crate.
direct = {n: set() for n in known}
for node in meta["resolve"]["nodes"]:
    if node["id"] not in name_of:
        continue
    for d in node["deps"]:
        if d["pkg"] in name_of and any(k["kind"] in (None, "build") for k in d["dep_kinds"]):
            direct[name_of[node["id"]]].add(name_of[d["pkg"]])

def paths(start):
    """Every crate reachable from `start`, with the first path that reaches it."""
    seen, todo = {start: [start]}, [start]
    while todo:
        c = todo.pop()
        for d in sorted(direct[c]):
            if d not in seen:
                seen[d] = seen[c] + [d]
                todo.append(d)
    return seen

for crate, never in sorted(rules.items()):
    if crate not in known:
        continue
    reach = paths(crate)
    for bad in never:
        if bad in reach and bad != crate:
            problems.append(f"{crate} must never import {bad}, but does: {' -> '.join(reach[bad])}")

if problems:
    print("check-layers: FAILED", file=sys.stderr)
    for p in problems:
        print(f"  {p}", file=sys.stderr)
    sys.exit(1)
print(f"check-layers: {len(rules)} crates, no forbidden import")
PY
