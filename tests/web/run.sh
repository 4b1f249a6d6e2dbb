#!/usr/bin/env bash
# The web build's checks (docs/web.md; .ci/run calls this): build web/dist, generate
# under Deno's WebGPU (tests/web/deno_generate.mjs), compare that sample with the native
# binary's of the same seed, and drive the page in Chromium under Xvfb
# (tests/web/browser.mjs). Installs what is missing: Deno and playwright-core from the npm
# registry into target/web-tools, Chromium and Xvfb from Debian. Outputs: target/web-test.
# QEMESH_WEB_STEPS: DDIM steps (default 6 for Deno, 4 in the browser: lavapipe is slow).
set -euo pipefail
cd "$(dirname "$0")/../.."
tools=target/web-tools
out=target/web-test
steps=${QEMESH_WEB_STEPS:-6}
mkdir -p "$tools" "$out"

apt_install() {
  export DEBIAN_FRONTEND=noninteractive
  apt-get -o Acquire::Retries=3 update -qq
  apt-get -o Acquire::Retries=3 install -y -qq "$@" >/dev/null
}
command -v npm >/dev/null || { echo "web: installing nodejs and npm"; apt_install nodejs npm; }
if [ ! -x "$tools/node_modules/.bin/deno" ] || [ ! -d "$tools/node_modules/playwright-core" ]; then
  echo "web: installing deno 2.9 and playwright-core from the npm registry into $tools"
  [ -f "$tools/package.json" ] || echo '{"private": true}' > "$tools/package.json"
  npm install --prefix "$tools" --no-audit --no-fund --fetch-retries=3 \
    deno@2.9 playwright-core@1 >/dev/null
fi
command -v chromium >/dev/null || { echo "web: installing chromium"; apt_install chromium; }
command -v xvfb-run >/dev/null || { echo "web: installing xvfb"; apt_install xvfb xauth; }
deno="$tools/node_modules/.bin/deno"

bash web/build.sh

echo "web: the wasm build under Deno's WebGPU ($("$deno" --version | head -1))"
QEMESH_WEB_STEPS=$steps "$deno" run --allow-read --allow-write --allow-env \
  tests/web/deno_generate.mjs "$out/deno"

# The same sample from the native binary, on the same machine and driver.
cargo build --release --bin qemesh
rm -rf "$out/native"
start=$(date +%s%N)
target/release/qemesh sample --seed 3 --count 1 --category chair --steps "$steps" \
  --format glb --no-contact-sheet --no-progress --out "$out/native" >/dev/null
native_ms=$(( ($(date +%s%N) - start) / 1000000 ))
# On a CPU adapter (lavapipe, as in CI) both builds run the same kernel plans, so their
# bytes must agree; on a GPU the native build may pick subgroup or tiled variants that the
# browser's WebGPU does not offer, and a difference is only reported (docs/web.md).
cpu_adapter=0
target/release/qemesh devices 2>/dev/null | sed -n 2p | grep -q "type: Cpu" && cpu_adapter=1
if cmp -s "$out/native/sample_s3_0000.glb" "$out/deno/sample.glb"; then
  same="equal byte for byte"
elif [ "$cpu_adapter" = 1 ]; then
  echo "web: FAIL: on a CPU adapter the wasm build's GLB must equal the native binary's" >&2
  exit 1
else
  same="DIFFERENT (a GPU adapter: see docs/web.md, kernel plans follow the adapter's features)"
fi
deno_ms=$(sed -n 's/.*"ms_first_mesh": \([0-9]*\).*/\1/p' "$out/deno/deno.json")
echo "web: chair seed 3, $steps steps: the wasm build's GLB and the native binary's are $same"
echo "web: time to the first mesh: Deno ${deno_ms} ms (wasm start, load, first generate), native ${native_ms} ms (process start to the file)"

echo "web: the page in Chromium under Xvfb"
QEMESH_WEB_STEPS=${QEMESH_WEB_STEPS:-4} xvfb-run -a -s "-screen 0 1280x1024x24" \
  node tests/web/browser.mjs "$tools" "$out/browser"
echo "web: screenshot $out/browser/page.png"
