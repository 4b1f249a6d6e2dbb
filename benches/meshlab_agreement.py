#!/usr/bin/env python3
"""Are the meshes `qemesh remesh` writes valid solids as float tools read them?

    pip install pymeshlab trimesh        # (a venv is fine)
    cargo build --release
    python3 benches/meshlab_agreement.py [MESH.obj ...] [--res 32,64] [--limit N] [--files-only DIR]
    (QEMESH=PATH picks the binary; default target/release/qemesh)

For each input (default: every mesh of ../shared/data/meshes) and resolution it runs
`qemesh remesh` and reads the written file three ways:
- `qemesh check --json` (exact arithmetic, judged on the float64 and the float32 reading);
- PyMeshLab: the faces "Select Self Intersecting Faces" flags
  (compute_selection_by_self_intersections_per_face) and its topological measures
  (boundary edges, non-two-manifold edges and vertices);
- trimesh's default load (process=True, which welds vertices closer than ~1e-8):
  is_watertight, is_winding_consistent and is_volume.
`--files-only DIR` skips the remeshing and reads every .obj/.ply in DIR instead (to
compare files written by another binary). Prints a markdown table and the totals; exit
status 1 when any file is flagged by any reader.
"""
import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import time

import pymeshlab
import trimesh

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QEMESH = os.environ.get("QEMESH", os.path.join(ROOT, "target", "release", "qemesh"))


def qemesh_check(path):
    out = subprocess.run([QEMESH, "check", path, "--json"], capture_output=True, text=True)
    if out.returncode == 1:
        sys.exit(f"qemesh check failed on {path}: {out.stderr}")
    return json.loads(out.stdout)


def meshlab(path):
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(path)
    topo = ms.get_topological_measures()
    ms.compute_selection_by_self_intersections_per_face()
    flagged = ms.current_mesh().selected_face_number()
    ok = (flagged == 0 and topo["boundary_edges"] == 0
          and topo["non_two_manifold_edges"] == 0 and topo["non_two_manifold_vertices"] == 0)
    return flagged, topo, ok


def judge(path):
    q = qemesh_check(path)
    flagged, topo, ml_ok = meshlab(path)
    t = trimesh.load(path, process=True, force="mesh")
    tm_ok = bool(t.is_watertight and t.is_winding_consistent and t.is_volume)
    return q, flagged, topo, ml_ok, tm_ok, len(t.faces)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("meshes", nargs="*")
    ap.add_argument("--res", default="32,64")
    ap.add_argument("--limit", type=int, default=0, help="first N default meshes only")
    ap.add_argument("--files-only", help="judge the files of this folder, no remeshing")
    args = ap.parse_args()
    jobs = []
    if args.files_only:
        for f in sorted(glob.glob(os.path.join(args.files_only, "*.obj"))
                        + glob.glob(os.path.join(args.files_only, "*.ply"))):
            jobs.append((f, None, f))
    else:
        shared = os.path.join(ROOT, "..", "shared", "data", "meshes")
        meshes = args.meshes or sorted(glob.glob(os.path.join(shared, "*.obj")))
        if args.limit:
            meshes = meshes[: args.limit]
        for m in meshes:
            for res in args.res.split(","):
                jobs.append((m, res, None))
    print("| input | res | faces | qemesh valid (f64 & f32) | MeshLab self-intersecting faces | MeshLab boundary / non-manifold edges / vertices | trimesh watertight, consistent, volume (faces after its weld) |")
    print("|---|---|---|---|---|---|---|")
    totals = {"files": 0, "qemesh": 0, "meshlab": 0, "trimesh": 0, "flagged_faces": 0}
    t0 = time.time()
    with tempfile.TemporaryDirectory() as d:
        for m, res, path in jobs:
            if path is None:
                path = os.path.join(d, "out.obj")
                cmd = [QEMESH, "remesh", "--input", m, "--resolution", res, "--output", path]
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    print(f"| {os.path.basename(m)} | {res} | remesh failed: {r.stderr.strip()} | | | | |")
                    totals["files"] += 1
                    continue
            q, flagged, topo, ml_ok, tm_ok, tfaces = judge(path)
            totals["files"] += 1
            totals["qemesh"] += bool(q["valid_solid"])
            totals["meshlab"] += ml_ok
            totals["trimesh"] += tm_ok
            totals["flagged_faces"] += flagged
            print(f"| {os.path.basename(m)} | {res or '-'} | {q['faces']} | {q['valid_solid']} | {flagged} "
                  f"| {topo['boundary_edges']} / {topo['non_two_manifold_edges']} / {topo['non_two_manifold_vertices']} "
                  f"| {tm_ok} ({tfaces}) |", flush=True)
    n = totals["files"]
    print(f"\n{n} files in {time.time() - t0:.0f} s: valid by qemesh check {totals['qemesh']}/{n}, "
          f"clean by MeshLab {totals['meshlab']}/{n} ({totals['flagged_faces']} self-intersecting faces flagged in all), "
          f"valid by trimesh {totals['trimesh']}/{n}")
    bad = n - min(totals["qemesh"], totals["meshlab"], totals["trimesh"])
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
