#!/usr/bin/env python3
"""A plain numpy approxmatch EMD (Fan et al.'s algorithm as src/eval/distance.rs states it:
levels -4^7 ... -4^-1 then 0, float32), the twin `cargo bench --bench eval -- --emd --twin`
runs on the same clouds right after qemesh's own timing and compares against. On its own:

    python3 benches/emd_twin.py A0.npy B0.npy [A1.npy B1.npy ...] [--reps 2] [--threads 1]

Each pair (Ai, Bi) is an N×3 float32 cloud pair of equal size. "Plain" means what one writes
in numpy: the n×m squared distances and distances once per pair, then per level the full
n×m weight matrix through np.exp and matrix-vector products, no compaction of used-up points.
--threads sets the BLAS/OpenMP thread count before numpy loads (default 1: qemesh's figure
is per pair on one core).

Last line: `twin: {json}` with ms_per_pair and cpu_ms_per_pair (process CPU time; means over
the pairs of the best of --reps), emd
(one value per pair, matching cost / n), numpy, threads.
"""
import argparse
import json
import os
import sys
import time


def parse():
    p = argparse.ArgumentParser()
    p.add_argument("clouds", nargs="+", help="A0.npy B0.npy [A1.npy B1.npy ...]")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    return p.parse_args()


ARGS = parse()
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = str(ARGS.threads)

import numpy as np  # noqa: E402  (after the thread variables)

LEVELS = [-(4.0**j) for j in range(7, -2, -1)] + [0.0]


def approxmatch(a, b):
    n, m = len(a), len(b)
    if n != m:
        raise SystemExit(f"approxmatch needs clouds of equal size, got {n} and {m}")
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1, dtype=np.float32)
    dist = np.sqrt(d2)
    remain_l = np.ones(n, np.float32)
    remain_r = np.ones(m, np.float32)
    cost = 0.0
    for level in LEVELS:
        e = np.exp(np.float32(level) * d2)
        ratio_l = remain_l / (np.float32(1e-9) + e @ remain_r)
        consumed = remain_r * (ratio_l @ e)
        ratio_r = np.minimum(remain_r / (consumed + np.float32(1e-9)), np.float32(1)) * remain_r
        remain_r = np.maximum(remain_r - consumed, np.float32(0))
        w = e * ratio_l[:, None] * ratio_r[None, :]
        remain_l = np.maximum(remain_l - w.sum(1), np.float32(0))
        cost += float((w * dist).sum(dtype=np.float64))
    return cost / n


def main():
    paths = ARGS.clouds
    if len(paths) % 2:
        sys.exit("give the clouds in pairs: A0.npy B0.npy [A1.npy B1.npy ...]")
    pairs = [
        (np.load(paths[k]).astype(np.float32), np.load(paths[k + 1]).astype(np.float32))
        for k in range(0, len(paths), 2)
    ]
    emd, best, best_cpu = [], [], []
    for a, b in pairs:
        times, cpu = [], []
        for _ in range(ARGS.reps):
            t, c = time.perf_counter(), time.process_time()
            value = approxmatch(a, b)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        emd.append(value)
        best.append(min(times))
        best_cpu.append(min(cpu))
        print(f"pair {len(emd) - 1}: {len(a)} points, EMD {value:.7f}, {min(times) * 1e3:.0f} ms")
    report = {
        "ms_per_pair": 1e3 * sum(best) / len(best),
        "cpu_ms_per_pair": 1e3 * sum(best_cpu) / len(best_cpu),
        "emd": emd,
        "numpy": np.__version__,
        "threads": ARGS.threads,
    }
    print("twin: " + json.dumps(report))


if __name__ == "__main__":
    main()
