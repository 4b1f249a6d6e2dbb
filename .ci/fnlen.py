#!/usr/bin/env python3
"""Check that no Rust function outside tests is longer than MAX_LINES lines (issue 29: a
long function is split into functions whose names say what each part does).

    python3 .ci/fnlen.py            # from the repository root (or give the root)

Reads every `.rs` file of src/, benches/ and examples/. A function runs from its `fn` line
to the first `}` at the `fn` line's indentation; everything after a `#[cfg(test)]` line of
a file counts as tests and is skipped (the crate keeps its unit tests at the end of a
file). Prints `LINES FILE FUNCTION` for each function over the limit, longest first, and
exits 1 when there is one.
"""
import os
import re
import sys

MAX_LINES = 150
FOLDERS = ("src", "benches", "examples")
FN = re.compile(r"^(\s*)(pub(\([^)]*\))?\s+)?(async\s+)?(const\s+)?(unsafe\s+)?fn\s+(\w+)")


def long_functions(path):
    lines = open(path, encoding="utf-8").read().split("\n")
    found = []
    in_tests = False
    for i, line in enumerate(lines):
        if re.match(r"\s*#\[cfg\(test\)\]", line):
            in_tests = True
        m = FN.match(line)
        if not m or in_tests:
            continue
        indent = len(m.group(1))
        # the line that opens the body (a declaration without one ends in `;`)
        j = i
        while j < len(lines) and "{" not in lines[j] and not lines[j].rstrip().endswith(";"):
            j += 1
        if j < len(lines) and lines[j].rstrip().endswith(";"):
            continue
        k = j + 1
        close = re.compile(r"^\s{%d}\}" % indent)
        while k < len(lines) and not close.match(lines[k]):
            k += 1
        n = k - i + 1
        if n > MAX_LINES:
            found.append((n, path, m.group(7)))
    return found


def main():
    root = sys.argv[1] if len(sys.argv) > 1 else "."
    found = []
    for folder in FOLDERS:
        for dirpath, _, files in os.walk(os.path.join(root, folder)):
            for f in sorted(files):
                if f.endswith(".rs"):
                    found.extend(long_functions(os.path.join(dirpath, f)))
    for n, path, name in sorted(found, reverse=True):
        print(n, os.path.relpath(path, root), name)
    print(f"fnlen: {len(found)} functions over {MAX_LINES} lines")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
