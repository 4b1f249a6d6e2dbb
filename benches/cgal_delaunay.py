#!/usr/bin/env python3
"""Side-by-side Delaunay throughput: CGAL (through its Python bindings) and this crate,
on the same points, in one run, so the ratio holds on a shared or slow machine.

    python3 -m venv /tmp/cgalvenv && /tmp/cgalvenv/bin/pip install cgal numpy
    /tmp/cgalvenv/bin/python benches/cgal_delaunay.py [--points 1000000] [--grid 100] [--qhull]

Uniform random points in [0,1)^3, rounded to float32 (the .npy this crate reads holds
float32, so both sides get bit-identical coordinates), and optionally an integer grid
(all cospherical). CGAL: Delaunay_triangulation_3 with the range insert (which sorts the
points along a Hilbert curve with BRIO rounds first, as this crate does). Times are the
process / thread CPU seconds of the triangulation alone. --qhull adds scipy's Qhull (what
the PoNQ reference implementation calls), which needs scipy and is ~10x slower.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from CGAL.CGAL_Kernel import Point_3
from CGAL.CGAL_Triangulation_3 import Delaunay_triangulation_3


def cgal(points):
    pts = [Point_3(float(x), float(y), float(z)) for x, y, z in points]
    t = time.process_time()
    tri = Delaunay_triangulation_3()
    tri.insert(pts)
    dt = time.process_time() - t
    return tri.number_of_finite_cells(), dt


def ours(path, root):
    out = subprocess.run(
        ["cargo", "bench", "-q", "--bench", "extract", "--", "--delaunay-points", path],
        cwd=root, capture_output=True, text=True, check=True,
    ).stdout
    line = [l for l in out.splitlines() if l.startswith("qemesh Delaunay")][-1]
    tets = int(line.split(": ")[1].split(" tets")[0])
    cpu = float(line.split("thread CPU ")[1].split(" s")[0])
    return tets, cpu


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--grid", type=int, default=0, help="also an N^3 integer grid")
    ap.add_argument("--qhull", action="store_true")
    args = ap.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cases = [("uniform", np.random.default_rng(1).random((args.points, 3)))]
    if args.grid:
        g = np.arange(args.grid, dtype=np.float64)
        cases.append(("grid", np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)))
    print("| points | CGAL tets | CGAL CPU s | CGAL M pts/s | qemesh tets | qemesh CPU s | qemesh M pts/s | qemesh / CGAL |")
    print("|---|---|---|---|---|---|---|---|")
    for name, p in cases:
        p = p.astype(np.float32).astype(np.float64)
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, f"{name}.npy")
            np.save(path, p.astype(np.float32))
            q_tets, q_cpu = ours(path, root)
        c_tets, c_cpu = cgal(p)
        n = len(p)
        print(f"| {name} {n} | {c_tets} | {c_cpu:.2f} | {n / c_cpu / 1e6:.3f} | {q_tets} | {q_cpu:.2f} "
              f"| {n / q_cpu / 1e6:.3f} | {c_cpu / q_cpu:.2f}x |")
        if name == "uniform" and c_tets != q_tets:
            # random points are in general position: the triangulation is unique
            print(f"tet counts differ ({c_tets} vs {q_tets})", file=sys.stderr)
            sys.exit(1)
        if args.qhull:
            from scipy.spatial import Delaunay
            t = time.process_time()
            s = Delaunay(p)
            dt = time.process_time() - t
            print(f"(scipy Qhull {name} {n}: {len(s.simplices)} tets, {dt:.2f} s CPU = {n / dt / 1e6:.3f} M points/s)")


if __name__ == "__main__":
    main()
