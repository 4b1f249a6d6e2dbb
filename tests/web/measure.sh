#!/usr/bin/env bash
# The figures of docs/web.md, on this machine: ROUNDS (default 3) alternating rounds of
# the native binary (subgroup kernels on and off) and the wasm build under Deno, for the
# same sample (chair, seed 3, STEPS DDIM steps, default 6). Run tests/web/run.sh first
# (it builds web/dist and installs Deno). Prints one JSON line per run.
set -euo pipefail
cd "$(dirname "$0")/../.."
rounds=${ROUNDS:-3}
steps=${STEPS:-6}
out=target/web-measure
deno=target/web-tools/node_modules/.bin/deno
mkdir -p "$out"
native() { # label, env...
  local label=$1; shift
  rm -rf "$out/n"
  local start; start=$(date +%s%N)
  env "$@" target/release/qemesh sample --seed 3 --count 1 --category chair --steps "$steps" \
    --format glb --no-contact-sheet --no-progress --out "$out/n" >/dev/null
  local ms=$(( ($(date +%s%N) - start) / 1000000 ))
  python3 -c 'import json,sys; s=json.load(open(sys.argv[1]))
s=s["samples"][0] if isinstance(s,dict) else s[0]
print(json.dumps({"run": sys.argv[2], "ms_first_mesh": int(sys.argv[3]), "denoise": s["ms_denoise"], "decode": s["ms_decode"], "extract": s["ms_extract"]}))' \
    "$out/n/samples.json" "$label" "$ms"
  cmp -s "$out/n/sample_s3_0000.glb" "$out/deno/sample.glb" 2>/dev/null && echo "  (GLB equal to Deno's)" || true
}
for r in $(seq "$rounds"); do
  QEMESH_WEB_STEPS=$steps "$deno" run --allow-read --allow-write --allow-env \
    tests/web/deno_generate.mjs "$out/deno" | sed -n 's/^deno: /deno /p'
  native native QEMESH_SUBGROUPS=on
  native native-no-subgroups QEMESH_SUBGROUPS=off
done
