#!/usr/bin/env python3
"""Side-by-side runs of the kernels bench: two binaries (or one binary under two
environments) alternating for N rounds, then the median GFLOP/s (or GB/s) and GFLOP per
CPU-second of every case for each side. On a shared machine single runs swing 2x; the
medians of alternating runs are what docs/benchmarks.md reports.

    python3 benches/ab.py ROUNDS ONLY NAME:BINARY[;VAR=VALUE,...] NAME:BINARY[;...]

ONLY is passed as QEMESH_BENCH_ONLY; BINARY is a built kernels bench
(target/release/deps/kernels-*, copied aside before the change under test).
"""
import os, re, subprocess, sys, statistics as st
rounds=int(sys.argv[1]); only=sys.argv[2]; specs=sys.argv[3:]
res={}
for r in range(rounds):
    for spec in specs:
        name,rest=spec.split(':',1)
        binp,_,envs=rest.partition(';')
        env=dict(os.environ); env['QEMESH_BENCH_ONLY']=only; env.setdefault('QEMESH_BENCH_REPS','3')
        for kv in filter(None,envs.split(',')):
            k,v=kv.split('='); env[k]=v
        out=subprocess.run([binp,'--bench'],env=env,capture_output=True,text=True).stdout
        for line in out.splitlines():
            m=re.match(r'(.*?): ([\d.]+) (GFLOP/s|GB/s) .*\| ([\d.]+|n/a) G',line)
            if m and not line.startswith(('FMA','bandwidth')):
                case=m.group(1)
                res.setdefault(case,{}).setdefault(name,[]).append((float(m.group(2)), None if m.group(4)=='n/a' else float(m.group(4))))
for case,d in res.items():
    print(case)
    for name,v in d.items():
        a=[x for x,_ in v]; c=[y for _,y in v if y is not None]
        print(f"   {name}: median {st.median(a):.2f} (min {min(a):.2f} max {max(a):.2f}) | per CPU-s median {st.median(c) if c else float('nan'):.2f}  n={len(a)}")
