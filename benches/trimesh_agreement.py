#!/usr/bin/env python3
"""Does `qemesh check` agree with trimesh's definitions on meshes remeshed here?

    python3 -m venv /tmp/tmvenv && /tmp/tmvenv/bin/pip install trimesh
    cargo build --release
    /tmp/tmvenv/bin/python benches/trimesh_agreement.py [MESH.obj ...] [--res 32,64,128]

For each input (default: six of ../shared/data/meshes) and resolution it runs
`qemesh remesh` (and once with --no-manifold-repair, whose output may be non-manifold),
then compares `qemesh check --json` (closed, edge-manifold, outward volume) with
trimesh's is_watertight, is_winding_consistent and is_volume. Exit status 1 on any
disagreement.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import trimesh

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QEMESH = os.path.join(ROOT, "target", "release", "qemesh")


def check(path):
    out = subprocess.run([QEMESH, "check", path, "--json"], capture_output=True, text=True)
    if out.returncode == 1:
        sys.exit(f"qemesh check failed on {path}: {out.stderr}")
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("meshes", nargs="*")
    ap.add_argument("--res", default="32,64,128")
    args = ap.parse_args()
    shared = os.path.join(ROOT, "..", "shared", "data", "meshes")
    meshes = args.meshes or [os.path.join(shared, m + ".obj") for m in
                             ["duck_vhacd", "teddy_vhacd", "torus", "table", "random_008", "random_037"]]
    bad = 0
    print("| input | res | repair | qemesh closed | qemesh edge-manifold | qemesh valid solid | trimesh watertight | winding consistent | is_volume | agree |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        for m in meshes:
            for res in args.res.split(","):
                for repair in (True, False) if res == "32" else (True,):
                    out = os.path.join(d, "out.obj")
                    cmd = [QEMESH, "remesh", "--input", m, "--resolution", res, "--output", out]
                    if not repair:
                        cmd.append("--no-manifold-repair")
                    subprocess.run(cmd, capture_output=True, check=True)
                    q = check(out)
                    t = trimesh.load(out, process=True)
                    closed = q["closed"]
                    valid = (closed and q["edge_manifold"] and q["vertex_manifold"]
                             and not q["self_intersecting"] and q["degenerate_faces"] == 0
                             and q["outward"])
                    tw, tc, tv = t.is_watertight, t.is_winding_consistent, t.is_volume
                    # trimesh's watertight = every edge in exactly two faces
                    agree = (closed and q["edge_manifold"]) == tw
                    if valid:
                        agree = agree and tw and tc and tv
                    bad += not agree
                    print(f"| {os.path.basename(m)} | {res} | {'yes' if repair else 'no'} | {closed} "
                          f"| {q['edge_manifold']} | {valid} | {tw} | {tc} | {tv} | {agree} |")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
