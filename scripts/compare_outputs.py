#!/usr/bin/env python3
"""Compares two output directories of one study run at two revisions (what
scripts/check_same_outputs.sh makes), file by file:

    python3 scripts/compare_outputs.py OLD_OUT NEW_OUT [OLD_ROOT NEW_ROOT]

(OLD_ROOT, NEW_ROOT: the checkouts the study ran in, whose paths the outputs name.)

The archive's identity is random by design, and the cache directories are
named by it: both are mapped old -> new (as are the two worktrees' paths)
before comparing. Files that hold wall-clock times, random recording ids or
lock holders by design are left out (SKIP); per-run evaluation logs are
compared as their rows without their wall-clock `seconds`, in a fixed order
(the workers append them as they finish). Every other file must be
byte-identical; a JSON file that is not is reported as "the same JSON value"
when it is, else as differing. Exits 1 when a file differs or is missing.
"""

from __future__ import annotations

import json
import os
import re
import sys

SKIP = re.compile(
    r"(/timing\.json|\.rrd|/episodes\.jsonl|/\.study-stage|/\.study\.lock|\.lock)$"
    r"|/timing/(encode|items)/|/_uses/"
)
BINARY = (".parquet", ".safetensors", ".mcap", ".png")


def log_rows(data: bytes) -> list[str]:
    rows = []
    for line in data.decode().splitlines():
        row = json.loads(line)
        row.pop("seconds", None)
        rows.append(json.dumps(row, sort_keys=True))
    return sorted(rows)


def substitutions(old: str, new: str, roots: list[str]) -> list[tuple[str, str]]:
    """The old run's random names and paths, and the new run's in their place."""
    identity = lambda out: json.load(open(f"{out}/archive/_archive.json"))["id"]
    caches = lambda out: {name.rsplit("-", 1)[0]: name for name in os.listdir(f"{out}/cache")}
    old_caches, new_caches = caches(old), caches(new)
    pairs = [(old_caches[pvr], new_caches[pvr]) for pvr in old_caches if pvr in new_caches]
    paths = [(old, new)] + ([tuple(roots)] if len(roots) == 2 else [])
    return pairs + [(identity(old), identity(new))] + paths


def main() -> int:
    old, new = (os.path.realpath(path) for path in sys.argv[1:3])
    subs = substitutions(old, new, [os.path.realpath(path) for path in sys.argv[3:5]])
    counts = {"identical": 0, "same JSON value": 0, "same log rows": 0}
    problems = []
    for directory, _, files in os.walk(old):
        for name in sorted(files):
            rel = os.path.relpath(os.path.join(directory, name), old)
            if SKIP.search("/" + rel):
                continue
            mapped = rel
            for a, b in subs:
                mapped = mapped.replace(a, b)
            path = os.path.join(new, mapped)
            if not os.path.exists(path):
                problems.append(f"missing in {new}: {mapped}")
                continue
            before, after = open(os.path.join(old, rel), "rb").read(), open(path, "rb").read()
            if not rel.endswith(BINARY):
                text = before.decode("utf-8", "replace")
                for a, b in subs:
                    text = text.replace(a, b)
                before = text.encode()
            if before == after:
                counts["identical"] += 1
            elif rel.endswith(".jsonl") and log_rows(before) == log_rows(after):
                counts["same log rows"] += 1
            elif rel.endswith(".json") and json.loads(before) == json.loads(after):
                counts["same JSON value"] += 1
                print(f"same JSON value, other bytes (e.g. key order): {rel}")
            else:
                problems.append(f"differs: {rel}")
    for problem in problems:
        print(problem, file=sys.stderr)
    print(
        f"{counts['identical']} files byte-identical, {counts['same log rows']} evaluation logs "
        f"with the same rows, {counts['same JSON value']} JSON files with the same value; "
        f"{len(problems)} differ or are missing"
    )
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
