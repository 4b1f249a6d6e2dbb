#!/usr/bin/env python3
"""Wall time of `qemesh remesh --input M --resolution N` for two binaries side by side:
runs alternate (A, B, A, B, ...) on each mesh, RUNS each, and the table gives the median
wall time and the median of each stage of remesh's `time ms:` line, with the load average
before and after (the machine is shared: compare the two columns, not absolute figures).

  python3 benches/remesh_wall.py --a qemesh-before --b target/release/qemesh \
      [--runs 3] [--resolution 64] [MESH ...]

Without meshes: the four largest outputs of the shared meshes (duck_vhacd, teddy_vhacd,
torus, random_037 in /work/shared/data/meshes).
"""
import argparse, os, re, statistics, subprocess, sys, tempfile, time

DEFAULT = ["duck_vhacd", "teddy_vhacd", "torus", "random_037"]
STAGES = ["sample", "outer-surface filter", "fit", "extraction", "float32 snap + check + save"]


def run(binary, mesh, res, out):
    t = time.perf_counter()
    p = subprocess.run([binary, "remesh", "--input", mesh, "--resolution", str(res),
                        "--output", out], capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        sys.exit(f"{binary} on {mesh}: {p.stderr.strip()}")
    faces = int(re.search(r"(\d+) faces", p.stdout).group(1))
    line = next(l for l in p.stdout.splitlines() if l.startswith("time ms:"))
    stages = {s: float(re.search(re.escape(s) + r" (\d+)", line).group(1)) for s in STAGES}
    return wall, faces, stages, "valid" if "self-intersecting false" in p.stdout and "closed true" in p.stdout else "INVALID"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--a", required=True)
    ap.add_argument("--b", required=True)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("meshes", nargs="*")
    args = ap.parse_args()
    meshes = args.meshes or [f"/work/shared/data/meshes/{m}.obj" for m in DEFAULT]
    print(f"load average before: {os.getloadavg()}")
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for mesh in meshes:
            res = {args.a: [], args.b: []}
            outs = {}
            for _ in range(args.runs):
                for b in (args.a, args.b):
                    out = os.path.join(d, f"{len(outs)}.obj")
                    r = run(b, mesh, args.resolution, out)
                    res[b].append(r)
                    outs[b] = open(out, "rb").read()
            same = outs[args.a] == outs[args.b]
            rows.append((os.path.basename(mesh), res, same))
    print(f"load average after: {os.getloadavg()}")
    print(f"\n| mesh | output faces | A median wall s | B median wall s | A/B | same output | valid |"
          + "".join(f" B {s} ms (A) |" for s in STAGES))
    print("|---" * (7 + len(STAGES)) + "|")
    for name, res, same in rows:
        a, b = res[args.a], res[args.b]
        wa = statistics.median(r[0] for r in a)
        wb = statistics.median(r[0] for r in b)
        stage = "".join(
            f" {statistics.median(r[2][s] for r in b):.0f} ({statistics.median(r[2][s] for r in a):.0f}) |"
            for s in STAGES)
        valid = "/".join(sorted({r[3] for r in a + b}))
        print(f"| {name} | {b[0][1]} | {wa:.2f} | {wb:.2f} | {wa / wb:.2f} | {same} | {valid} |{stage}")
    print(f"\nA = {args.a}, B = {args.b}, {args.runs} runs each, alternating")


if __name__ == "__main__":
    main()
