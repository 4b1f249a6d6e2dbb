#!/usr/bin/env bash
# The fixed evaluation set of the model card's U-Net curve (weights/README.md, "The fixed
# evaluation set"): 16 samples per category (ids 0-15 of seed 0, DDIM 25 steps) against the
# first 40 test shapes of the category in name order, sampled on their outer surface, CD
# metrics and the mesh checks. Prints one row per category, MMD-CD x10^3 / COV-CD % /
# 1-NNA-CD %, and the valid-solid rate. About 2-5 min for the five categories on 2 cores.
#
#   weights/fixed_eval.sh BUNDLE OUT [extra `qemesh sample` flags, e.g. --guidance 2]
#
# SAMPLES (default 16) and REFERENCES (default 40, or `all`: the category's whole test split)
# size the sets: SAMPLES=100 REFERENCES=40 is the issue-27 protocol of the card's top
# section (100 samples per category against the first 40 test shapes: against the whole
# 190-209-shape split, 100 samples could cover at most about half, so COV >= 50 % would be
# out of reach by construction).
#
# DATA names the folder that holds `shapes/` (the `qemesh data synth` sources) and
# `synth5k32/` (what `qemesh prepare` made of them); QEMESH the binary. A bundle of GT PoNQ
# meshes instead of samples: set GENERATED_ROOT to a folder of <category>/ mesh folders and
# pass `-` as BUNDLE.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 BUNDLE OUT [sample flags...]" >&2
  exit 2
fi
bundle=$1
out=$2
shift 2
data=${DATA:-$HOME/data}
qemesh=${QEMESH:-qemesh}
cats=${CATEGORIES:-airplane car chair rifle table}
samples=${SAMPLES:-16}
references=${REFERENCES:-40}
case $references in all) keep=0 ;; *[!0-9]* | '') echo "$0: REFERENCES must be a count or all" >&2; exit 2 ;; *) keep=$references ;; esac
split=$data/synth5k32/test.txt
[ -f "$split" ] || { echo "$0: no test split at $split (set DATA)" >&2; exit 1; }
mkdir -p "$out"
for c in $cats; do
  ref=$out/ref$references/$c
  if [ ! -d "$ref" ]; then
    mkdir -p "$ref"
    # awk, not head: head exits after the lines it keeps, and under pipefail the SIGPIPE
    # that sort may then get ends the script without a word
    names=$({ grep "^$c/" "$split" || true; } | sort | awk -v k="$keep" 'k == 0 || NR <= k')
    [ -n "$names" ] || { echo "$0: no $c shapes in $split" >&2; exit 1; }
    for n in $names; do
      [ -f "$data/shapes/$n.obj" ] || { echo "$0: missing source $data/shapes/$n.obj" >&2; exit 1; }
      ln -sf "$data/shapes/$n.obj" "$ref/"
    done
  fi
  if [ "$bundle" = - ]; then
    gen=${GENERATED_ROOT:?set GENERATED_ROOT when BUNDLE is -}/$c
  else
    gen=$out/samples/$c
    "$qemesh" sample --weights "$bundle" --count "$samples" --seed 0 --category "$c" --steps 25 \
      --batch 8 --out "$gen" --no-contact-sheet "$@" >"$out/sample_$c.log" 2>&1
  fi
  "$qemesh" eval --generated "$gen" --reference "$ref" --metrics cd,mesh \
    --reference-surface outer --json "$out/eval_$c.json" >"$out/eval_$c.log" 2>&1
done
python3 - "$out" $cats <<'PY'
import json, sys
out, cats = sys.argv[1], sys.argv[2:]
print("category  MMD-CDx1e3  COV-CD%  1-NNA-CD%  watertight%  self-intersecting%")
for c in cats:
    r = json.load(open(f"{out}/eval_{c}.json"))
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"
    print(f"{c:9} {1e3 * r['mmd_cd']:10.2f} {pct(r['cov_cd']):>8} {pct(r['nna_cd']):>10}"
          f" {pct(r['watertight']):>12} {pct(r['self_intersecting']):>19}")
PY
