#!/usr/bin/env python3
"""Check the one-way rule of docs/architecture.md: a layer of src/ imports only the layers
it may import (the "may import" list there). Prints every import that breaks it and exits 1
when one is not among the known exceptions below; exits 0 otherwise.

    python3 .ci/layers.py            # from the repository root

It reads `crate::<module>` paths and `use crate::{...}` groups outside comments. Cycles
between files of one layer are not checked.
"""
import os
import re
import sys

# Layer -> the layers it may import directly (closed under "and what those may import").
MAY = {
    "cli": {"generator", "train"},
    "web": {"generator"},
    "generator": {"model", "render"},
    "train": {"model", "render"},
    "model": {"nn", "data"},
    "nn": {"ops"},
    "ops": {"tensor"},
    "tensor": {"gpu"},
    "gpu": set(),
    "eval": {"data", "gpu"},
    "render": {"geometry", "gpu"},
    "data": {"ponq"},
    "ponq": {"geometry"},
    "geometry": set(),
}
# Usable from every layer: the error type, the progress line, the clock, the tests' helpers.
ANYWHERE = {"error", "bar", "time", "testing"}
# Crate-root re-exports and the module they come from.
ROOT_ITEMS = {"Error": "error", "GpuError": "error", "Result": "error", "wgpu": None}
# Known breaks of the rule (docs/architecture.md lists them); remove an entry once fixed.
KNOWN: set = set()


def closure():
    full = {}
    for layer in MAY:
        seen, todo = set(), list(MAY[layer])
        while todo:
            l = todo.pop()
            if l not in seen:
                seen.add(l)
                todo.extend(MAY.get(l, ()))
        full[layer] = seen | ({l for l in MAY} if layer == "cli" else set())
    return full


def layer_of(path):
    rel = os.path.relpath(path, "src")
    head = rel.split(os.sep)[0]
    name = head[:-3] if head.endswith(".rs") else head
    return name if name in MAY else None


def imports(text):
    code = re.sub(r"//[^\n]*", "", text)
    mods = set(re.findall(r"\bcrate::([a-z_][a-z0-9_]*)", code))
    for group in re.findall(r"\bcrate::\{([^}]*)\}", code):
        for item in re.findall(r"(?:^|,)\s*([A-Za-z_][A-Za-z0-9_]*)", group):
            if item[0].islower():
                mods.add(item)
            elif ROOT_ITEMS.get(item, "generator"):
                mods.add(ROOT_ITEMS.get(item, "generator"))
    return mods


def main():
    allowed = closure()
    bad = known = 0
    for root, _, files in os.walk("src"):
        for f in sorted(files):
            if not f.endswith(".rs"):
                continue
            path = os.path.join(root, f)
            layer = layer_of(path)
            if layer is None:
                continue
            for m in sorted(imports(open(path, encoding="utf-8").read())):
                if m == layer or m in ANYWHERE or m in allowed[layer] or m not in MAY:
                    continue
                tag = "known" if (layer, m) in KNOWN else "NEW"
                print(f"{tag}: {path}: {layer} imports {m}")
                if tag == "NEW":
                    bad += 1
                else:
                    known += 1
    print(f"layers: {bad} new upward or sideways imports, {known} known ones")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
