// The wasm32 build under Deno's WebGPU: load the shipped bundle, generate a mesh and check
// that it is a valid solid, that the same seed gives the same bytes and another seed
// another mesh, that cancel() and bad input reject with clear messages, and that the
// generator stays usable after them. Run by tests/web/run.sh (after web/build.sh):
//   deno run --allow-read --allow-write --allow-env tests/web/deno_generate.mjs [OUT_DIR]
// OUT_DIR gets sample.glb and deno.json (timings, adapter) for the comparison with the
// native build. QEMESH_WEB_STEPS sets the DDIM steps (default 6: lavapipe is slow).
const started = performance.now();
const root = new URL("../../", import.meta.url);
const { default: init, Qemesh } = await import(new URL("web/dist/pkg/qemesh.js", root));
await init({ module_or_path: await Deno.readFile(new URL("web/dist/pkg/qemesh_bg.wasm", root)) });

const outDir = Deno.args[0];
const steps = Number(Deno.env.get("QEMESH_WEB_STEPS") ?? 6);
const category = Deno.env.get("QEMESH_WEB_CATEGORY") ?? "chair";
const seed = Number(Deno.env.get("QEMESH_WEB_SEED") ?? 3);
let failures = 0;
function check(ok, what) {
  console.log(`${ok ? "ok  " : "FAIL"} ${what}`);
  if (!ok) failures++;
}
async function rejects(promise, pattern, what) {
  try {
    await promise;
    check(false, `${what}: resolved, expected a rejection matching ${pattern}`);
    return null;
  } catch (e) {
    check(e instanceof Error && pattern.test(e.message + " " + e.name), `${what}: rejected (${e.name}: ${e.message})`);
    return e;
  }
}
const same = (a, b) => a.length === b.length && a.every((v, i) => Object.is(v, b[i]));

await rejects(Qemesh.load(new Uint8Array([1, 2, 3, 4])), /safetensors|bundle|header|short|file/i, "load of a broken bundle");
const bundle = await Deno.readFile(new URL("weights/default.safetensors", root));
const q = await Qemesh.load(bundle);
const loaded = performance.now();
const adapter = JSON.parse(q.adapterInfo());
console.log("adapter:", JSON.stringify(adapter));
check(q.categories().includes(category), `categories ${q.categories().join(",")} include ${category}`);

const options = { category, seed, steps };
const seen = [];
const a = await q.generate(options, (p) => seen.push(p));
const firstMesh = performance.now();
check(a.valid && a.closed && a.manifold && !a.selfIntersecting, `seed ${seed}: a valid solid (${a.vertices} vertices, ${a.triangles} triangles)`);
check(a.triangles > 0 && a.indices.length === 3 * a.triangles && a.positions.length === 3 * a.vertices, "array lengths match the counts");
check(a.indices.every((i) => i < a.vertices), "every index in range");
let unit = true;
for (let i = 0; i < a.normals.length; i += 3) {
  const l = Math.hypot(a.normals[i], a.normals[i + 1], a.normals[i + 2]);
  if (Math.abs(l - 1) > 1e-5) unit = false;
}
check(unit, "unit normals");
check(a.positions.every((x) => Number.isFinite(x) && Math.abs(x) <= 1 + 1e-6), "positions in [-1, 1]");
const magic = new TextDecoder().decode(a.glb.subarray(0, 4));
const glbLength = new DataView(a.glb.buffer, a.glb.byteOffset).getUint32(8, true);
check(magic === "glTF" && glbLength === a.glb.length, `a GLB of ${a.glb.length} bytes`);
const denoising = seen.filter((p) => p.stage === "denoising").map((p) => p.step);
check(same(denoising, [...Array(steps + 1).keys()]), `progress after every step: ${denoising}`);
check(same(seen.slice(-3).map((p) => p.stage), ["decoding", "extracting", "done"]) && seen.at(-1).fraction === 1, "then decoding, extracting, done");

const warmStart = performance.now();
const b = await q.generate(options);
const warmMs = performance.now() - warmStart;
check(same(a.positions, b.positions) && same(a.indices, b.indices) && same(a.glb, b.glb), "the same seed: the same bytes");
const c = await q.generate({ ...options, seed: seed + 1 });
check(!same(a.positions, c.positions), `seed ${seed + 1}: another mesh (valid ${c.valid})`);

await rejects(q.generate({ ...options, category: "sofa" }), /sofa.*airplane/, "an unknown category");
await rejects(q.generate({ ...options, seed: -1 }), /seed/, "a negative seed");
await rejects(q.generate({ ...options, steps: 2.5 }), /steps/, "fractional steps");
await rejects(q.generate("chair"), /options must be an object/, "options that are not an object");
const running = q.generate(options);
await rejects(q.generate(options), /already running/, "a second generate while one runs");
await running;
const cancelled = q.generate(options, (p) => { if (p.stage === "denoising" && p.step === 2) q.cancel(); });
await rejects(cancelled, /CancelledError/, "cancel() at step 2");
await rejects(q.generate(options, () => { throw new Error("boom"); }), /onProgress.*boom/, "an onProgress that throws");
const d = await q.generate(options);
check(same(a.positions, d.positions), "after the cancel and the errors: the same mesh again");

// WebGPU's default limits and no optional feature: what every implementation offers
await rejects(Qemesh.load(bundle, { limits: "huge" }), /limits must be/, "load with unknown limits");
const plain = await Qemesh.load(bundle, { limits: "default" });
const plainInfo = JSON.parse(plain.adapterInfo());
const plainFirst = await plain.generate(options); // compiles its pipelines
const plainStart = performance.now();
const e = await plain.generate(options);
const plainMs = performance.now() - plainStart;
check(e.valid, `with WebGPU's default limits (${plainInfo.maxComputeWorkgroupStorageSize} B workgroup storage, ${plainInfo.maxStorageBufferBindingSize} B bindings): a valid solid, ${same(a.glb, e.glb) ? "the same bytes" : "other bytes"}`);

const report = {
  steps, category, seed,
  adapter,
  ms_load: loaded - started,
  ms_first_mesh: firstMesh - started,
  timings: a.timings,
  // the same generation again in this process: its pipelines are compiled
  ms_warm_generate: warmMs,
  warm_timings: b.timings,
  ms_extract_min: Math.min(a.timings.extractMs, b.timings.extractMs, d.timings.extractMs),
  // the same mesh's extraction, snap and check, five times (wasm's geometry speed)
  ms_extract_all: [a, b, d, e, plainFirst].map((m) => m.timings.extractMs),
  bytes_allocated: JSON.parse(q.adapterInfo()).bytesAllocated,
  webgpu_defaults: { ms_warm_generate: plainMs, same_bytes: same(a.glb, e.glb), adapter: plainInfo, timings: e.timings },
  vertices: a.vertices, triangles: a.triangles, valid: a.valid,
};
console.log("deno:", JSON.stringify(report));
if (outDir) {
  await Deno.mkdir(outDir, { recursive: true });
  await Deno.writeFile(`${outDir}/sample.glb`, a.glb);
  await Deno.writeTextFile(`${outDir}/deno.json`, JSON.stringify(report, null, 1));
}
if (failures) {
  console.log(`${failures} check(s) failed`);
  Deno.exit(1);
}
console.log("all checks passed");
