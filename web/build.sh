#!/usr/bin/env bash
# Build the web page into web/dist/: the library for wasm32 (release, WebGPU backend),
# wasm-bindgen's JS glue (--target web: an ES module a page or Deno imports), the page's
# files and the shipped bundle. Serve the folder with any static server, e.g.
#   python3 -m http.server -d web/dist 8080      # then open http://localhost:8080
# Needs the wasm32-unknown-unknown target (rustup) and wasm-bindgen-cli at exactly the
# wasm-bindgen version of Cargo.lock (installed here with cargo install when missing).
set -euo pipefail
cd "$(dirname "$0")/.."

want=$(awk '/^name = "wasm-bindgen"$/ { getline; gsub(/[^0-9.]/, ""); print; exit }' Cargo.lock)
have=$(wasm-bindgen --version 2>/dev/null | awk '{print $2}' || true)
if [ "$have" != "$want" ]; then
  echo "web: installing wasm-bindgen-cli $want (Cargo.lock's wasm-bindgen; found: ${have:-none})"
  cargo install wasm-bindgen-cli --version "$want"
fi
if command -v rustup >/dev/null && ! rustup target list --installed | grep -qx wasm32-unknown-unknown; then
  rustup target add wasm32-unknown-unknown
fi

# The library as a cdylib for this build only (the native crate stays an rlib), without
# the CLI and without the built-in weights: the page downloads the bundle itself.
cargo rustc --lib --release --target wasm32-unknown-unknown --no-default-features \
  --crate-type cdylib
out=web/dist
rm -rf "$out"
mkdir -p "$out"
wasm-bindgen --target web --no-typescript --out-dir "$out/pkg" \
  target/wasm32-unknown-unknown/release/qemesh.wasm
cp web/index.html web/app.js web/viewer.js web/style.css "$out/"
cp weights/default.safetensors "$out/"

size() { stat -c %s "$1"; }
gz() { gzip -9 -c "$1" | wc -c; }
echo "web: built $out (bytes, and gzip -9):"
for f in "$out/pkg/qemesh_bg.wasm" "$out/pkg/qemesh.js" "$out/default.safetensors" \
  "$out/index.html" "$out/app.js" "$out/viewer.js" "$out/style.css"; do
  printf '  %-32s %9d  %9d\n' "${f#$out/}" "$(size "$f")" "$(gz "$f")"
done
