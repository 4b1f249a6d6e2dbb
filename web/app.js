// The page: load the wasm build and the bundle, then Generate / Cancel with a progress
// bar, draw the mesh (viewer.js) and offer it as GLB. `document.body.dataset.state`
// (loading, ready, generating, done, cancelled, error, no-webgpu) is what the browser test
// waits on; the query string may preset ?category=&seed=&steps=.
import init, { Qemesh } from "./pkg/qemesh.js";
import { Viewer } from "./viewer.js";

const $ = (id) => document.getElementById(id);
const ui = {
  category: $("category"), seed: $("seed"), steps: $("steps"), generate: $("generate"),
  cancel: $("cancel"), download: $("download"), progress: $("progress"), status: $("status"),
};
const setState = (state, text) => {
  document.body.dataset.state = state;
  if (text !== undefined) ui.status.textContent = text;
};

function noWebGpu(detail) {
  $("no-webgpu").hidden = false;
  $("no-webgpu-detail").textContent = detail;
  setState("no-webgpu", "WebGPU is not available, so nothing can be generated here.");
}

async function fetchBytes(url, what) {
  const response = await fetch(url);
  if (!response.ok) throw new Error(`downloading ${what} (${url}): HTTP ${response.status}`);
  return new Uint8Array(await response.arrayBuffer());
}

async function main() {
  if (!("gpu" in navigator)) return noWebGpu("(navigator.gpu is missing.)");
  if (!(await navigator.gpu.requestAdapter())) return noWebGpu("(navigator.gpu gave no adapter.)");
  const params = new URLSearchParams(location.search);
  for (const key of ["seed", "steps"]) if (params.has(key)) ui[key].value = params.get(key);
  const t0 = performance.now();
  setState("loading", "Loading the model…");
  const [, bundle, viewer] = await Promise.all([
    init({ module_or_path: "./pkg/qemesh_bg.wasm" }),
    fetchBytes("./default.safetensors", "the weights"),
    Viewer.create($("view")),
  ]);
  const qemesh = await Qemesh.load(bundle);
  for (const c of qemesh.categories()) ui.category.add(new Option(c, c));
  if (params.has("category")) ui.category.value = params.get("category");
  ui.category.disabled = false;
  ui.generate.disabled = false;
  window.qemesh = { qemesh, viewer, adapter: JSON.parse(qemesh.adapterInfo()), loadMs: performance.now() - t0 };
  setState("ready", `Ready (${window.qemesh.adapter.name}). Pick a category and a seed, then Generate.`);

  let glbUrl = null;
  ui.cancel.onclick = () => qemesh.cancel();
  ui.generate.onclick = async () => {
    ui.generate.disabled = true;
    ui.cancel.disabled = false;
    ui.progress.value = 0;
    setState("generating", "Generating…");
    const started = performance.now();
    try {
      const mesh = await qemesh.generate(
        { category: ui.category.value, seed: Number(ui.seed.value), steps: Number(ui.steps.value) },
        (p) => {
          ui.progress.value = p.fraction;
          ui.status.textContent = p.stage === "denoising" ? `Denoising: step ${p.step} of ${p.steps}` : `${p.stage[0].toUpperCase()}${p.stage.slice(1)}…`;
        },
      );
      viewer.setMesh(mesh.positions, mesh.normals, mesh.indices);
      if (glbUrl) URL.revokeObjectURL(glbUrl);
      glbUrl = URL.createObjectURL(new Blob([mesh.glb], { type: "model/gltf-binary" }));
      ui.download.href = glbUrl;
      ui.download.download = `qemesh-${mesh.category ?? "shape"}-${mesh.seed}.glb`;
      ui.download.hidden = false;
      const seconds = ((performance.now() - started) / 1000).toFixed(1);
      const check = mesh.valid ? "a valid solid (closed, manifold, no self-intersections)" : "NOT a valid solid";
      window.qemesh.last = { vertices: mesh.vertices, triangles: mesh.triangles, valid: mesh.valid, seconds: Number(seconds), timings: mesh.timings };
      setState("done", `${mesh.triangles} triangles in ${seconds} s: ${check}. Drag to orbit, scroll to zoom.`);
    } catch (e) {
      if (e.name === "CancelledError") setState("cancelled", "Cancelled.");
      else setState("error", `Error: ${e.message}`);
    } finally {
      ui.generate.disabled = false;
      ui.cancel.disabled = true;
    }
  };
}

main().catch((e) => setState("error", `Error: ${e.message}`));
