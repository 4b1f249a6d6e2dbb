// The page in a real browser: Chromium (under Xvfb, WebGPU on the Vulkan driver) loads
// web/dist/, Generate is clicked, and the test waits for the mesh, takes a screenshot and
// checks that the mesh covers part of the view in its colour, that the GLB download is a
// GLB, and that a browser without WebGPU gets the message instead.
//   node tests/web/browser.mjs TOOLS_DIR OUT_DIR      (TOOLS_DIR/node_modules: playwright-core)
// QEMESH_WEB_STEPS: the DDIM steps (default 4); CHROMIUM: the browser (/usr/bin/chromium).
import { createServer } from "node:http";
import { readFile, mkdir, writeFile } from "node:fs/promises";
import { createRequire } from "node:module";
import { join, extname, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import { decodePng } from "./png.mjs";

const [tools, outDir] = process.argv.slice(2);
if (!tools || !outDir) throw new Error("usage: node tests/web/browser.mjs TOOLS_DIR OUT_DIR");
const { chromium } = createRequire(resolve(tools, "package.json"))("playwright-core");
const dist = fileURLToPath(new URL("../../web/dist/", import.meta.url));
const steps = Number(process.env.QEMESH_WEB_STEPS ?? 4);
const types = { ".html": "text/html", ".js": "text/javascript", ".css": "text/css", ".wasm": "application/wasm" };

const server = createServer(async (req, res) => {
  const path = new URL(req.url, "http://x").pathname.replace(/\/$/, "/index.html");
  try {
    const body = await readFile(join(dist, path.replace(/\.\./g, "")));
    res.writeHead(200, { "content-type": types[extname(path)] ?? "application/octet-stream" });
    res.end(body);
  } catch {
    res.writeHead(404).end();
  }
});
await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
const url = `http://127.0.0.1:${server.address().port}/`;

const userDataDir = join(resolve(outDir), "chromium-profile");
const browser = await chromium.launchPersistentContext(userDataDir, {
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  headless: false, // under xvfb-run: the GPU process as in a desktop session
  viewport: { width: 900, height: 900 },
  // SkiaGraphite: the compositor on Dawn too. With Skia on GL (the default without a GPU)
  // the WebGPU canvas's shared image cannot be read ("Unable to initialize SkSurface")
  // and the canvas shows blank, although the page renders into it.
  args: ["--no-sandbox", "--enable-unsafe-webgpu", "--enable-features=Vulkan,SkiaGraphite", "--enable-skia-graphite", "--ignore-gpu-blocklist",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
    "--disable-background-timer-throttling", "--disable-renderer-backgrounding"],
  acceptDownloads: true,
});
let failures = 0;
const check = (ok, what) => { console.log(`${ok ? "ok  " : "FAIL"} ${what}`); if (!ok) failures++; };
const state = (page) => page.evaluate(() => document.body.dataset.state);
try {
  const page = browser.pages()[0] ?? (await browser.newPage());
  page.on("console", (m) => console.log(`page: ${m.text()}`));
  const t0 = Date.now();
  await page.goto(`${url}?category=chair&seed=3&steps=${steps}`);
  await page.waitForFunction(() => ["ready", "error", "no-webgpu"].includes(document.body.dataset.state), null, { timeout: 180e3 });
  check((await state(page)) === "ready", `the page loads the model: ${await page.textContent("#status")}`);
  await page.click("#generate");
  await page.waitForFunction(() => ["done", "error", "cancelled"].includes(document.body.dataset.state), null, { timeout: 900e3 });
  const status = await page.textContent("#status");
  check((await state(page)) === "done" && /valid solid/.test(status) && !/NOT/.test(status), `Generate: ${status}`);
  const firstMeshMs = Date.now() - t0;
  await page.waitForTimeout(500); // a few frames of the new mesh
  await mkdir(outDir, { recursive: true });
  const shot = await page.locator("#view").screenshot({ path: join(outDir, "page.png") });
  const img = decodePng(shot);
  let mesh = 0;
  for (let i = 0; i < img.pixels.length; i += img.channels) {
    const [r, g, b] = img.pixels.subarray(i, i + 3);
    if (r > b + 40 && r >= g && g > b) mesh++; // the mesh's orange, lit or in shadow
  }
  const share = mesh / (img.width * img.height);
  check(share > 0.01, `the screenshot shows the mesh: ${(100 * share).toFixed(1)} % of ${img.width}x${img.height} in its colour`);
  const [download] = await Promise.all([page.waitForEvent("download"), page.click("#download")]);
  const glbPath = join(outDir, "page.glb");
  await download.saveAs(glbPath);
  const glb = await readFile(glbPath);
  check(glb.toString("latin1", 0, 4) === "glTF" && glb.readUInt32LE(8) === glb.length, `Download GLB: ${download.suggestedFilename()}, ${glb.length} bytes`);
  const info = await page.evaluate(() => window.qemesh);
  await writeFile(join(outDir, "browser.json"), JSON.stringify({ firstMeshMs, ...info }, null, 1));
  console.log("browser:", JSON.stringify({ firstMeshMs, last: info.last, adapter: info.adapter.name, kernels: info.adapter.kernels }));

  const bare = await browser.newPage();
  await bare.addInitScript(() => { delete Navigator.prototype.gpu; });
  await bare.goto(url);
  await bare.waitForFunction(() => document.body.dataset.state === "no-webgpu", null, { timeout: 30e3 });
  check(await bare.isVisible("#no-webgpu"), `without WebGPU: ${(await bare.textContent("#no-webgpu")).replace(/\s+/g, " ").trim()}`);
} finally {
  await browser.close();
  server.close();
}
if (failures) { console.log(`${failures} check(s) failed`); process.exit(1); }
console.log("all browser checks passed");
