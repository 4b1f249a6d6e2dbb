// The mesh view: a WebGPU render pipeline of its own (Lambert shading with a headlight,
// a depth buffer, 4x MSAA) and orbit controls (drag to turn, wheel or pinch to zoom).
const SHADER = /* wgsl */ `
struct View { mvp: mat4x4f, light: vec4f }
@group(0) @binding(0) var<uniform> view: View;
struct Out { @builtin(position) pos: vec4f, @location(0) normal: vec3f }
@vertex fn vs(@location(0) p: vec3f, @location(1) n: vec3f) -> Out {
  return Out(view.mvp * vec4f(p, 1.0), n);
}
@fragment fn fs(v: Out) -> @location(0) vec4f {
  let d = max(dot(normalize(v.normal), view.light.xyz), 0.0);
  let base = vec3f(0.85, 0.55, 0.25);
  return vec4f(base * (0.25 + 0.75 * d), 1.0);
}`;

function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2);
  // column-major; WebGPU clip z in [0, 1]
  return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, far / (near - far), -1, 0, 0, (near * far) / (near - far), 0];
}
function multiply(a, b) {
  const out = new Array(16).fill(0);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) out[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
  return out;
}
// The camera on a sphere around the origin: yaw about y, then pitch, at `distance`.
function orbit(yaw, pitch, distance) {
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  // rows of the rotation (world -> camera), then the translation back by `distance`
  const r = [[cy, 0, -sy], [sy * sp, cp, cy * sp], [sy * cp, -sp, cy * cp]];
  return [r[0][0], r[1][0], r[2][0], 0, r[0][1], r[1][1], r[2][1], 0, r[0][2], r[1][2], r[2][2], 0, 0, 0, -distance, 1];
}

export class Viewer {
  static async create(canvas) {
    const adapter = await navigator.gpu.requestAdapter();
    if (!adapter) throw new Error("WebGPU found no adapter for drawing");
    const device = await adapter.requestDevice();
    device.onuncapturederror = (e) => console.error(`the mesh view: ${e.error.message}`);
    return new Viewer(canvas, device);
  }

  constructor(canvas, device) {
    this.canvas = canvas;
    this.device = device;
    this.context = canvas.getContext("webgpu");
    this.format = navigator.gpu.getPreferredCanvasFormat();
    this.context.configure({ device, format: this.format, alphaMode: "opaque" });
    const module = device.createShaderModule({ code: SHADER });
    const attribute = (location) => ({ arrayStride: 12, attributes: [{ shaderLocation: location, offset: 0, format: "float32x3" }] });
    this.pipeline = device.createRenderPipeline({
      layout: "auto",
      vertex: { module, entryPoint: "vs", buffers: [attribute(0), attribute(1)] },
      fragment: { module, entryPoint: "fs", targets: [{ format: this.format }] },
      // counter-clockwise from outside: cull the back faces
      primitive: { topology: "triangle-list", frontFace: "ccw", cullMode: "back" },
      depthStencil: { format: "depth24plus", depthWriteEnabled: true, depthCompare: "less" },
      multisample: { count: 4 },
    });
    this.uniform = device.createBuffer({ size: 80, usage: GPUBufferUsage.UNIFORM | GPUBufferUsage.COPY_DST });
    this.bindGroup = device.createBindGroup({ layout: this.pipeline.getBindGroupLayout(0), entries: [{ binding: 0, resource: { buffer: this.uniform } }] });
    this.yaw = 0.7;
    this.pitch = -0.45; // from above (the camera sits at -pitch)
    this.distance = 2.6;
    this.mesh = null;
    this.frames = 0;
    this.controls();
    const loop = () => { this.draw(); requestAnimationFrame(loop); };
    requestAnimationFrame(loop);
  }

  controls() {
    const pointers = new Map();
    let pinch = 0;
    this.canvas.addEventListener("pointerdown", (e) => { this.canvas.setPointerCapture(e.pointerId); pointers.set(e.pointerId, [e.clientX, e.clientY]); });
    const up = (e) => { pointers.delete(e.pointerId); pinch = 0; };
    this.canvas.addEventListener("pointerup", up);
    this.canvas.addEventListener("pointercancel", up);
    this.canvas.addEventListener("pointermove", (e) => {
      const last = pointers.get(e.pointerId);
      if (!last) return;
      pointers.set(e.pointerId, [e.clientX, e.clientY]);
      if (pointers.size === 2) {
        const [a, b] = [...pointers.values()];
        const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
        if (pinch) this.zoom(pinch / d);
        pinch = d;
        return;
      }
      this.yaw += (e.clientX - last[0]) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + (e.clientY - last[1]) * 0.01));
    });
    this.canvas.addEventListener("wheel", (e) => { e.preventDefault(); this.zoom(Math.exp(e.deltaY * 0.001)); }, { passive: false });
  }

  zoom(factor) {
    this.distance = Math.max(1.2, Math.min(12, this.distance * factor));
  }

  // positions, normals: Float32Array (xyz per vertex); indices: Uint32Array.
  setMesh(positions, normals, indices) {
    const buffer = (data, usage) => {
      const b = this.device.createBuffer({ size: data.byteLength, usage: usage | GPUBufferUsage.COPY_DST });
      this.device.queue.writeBuffer(b, 0, data);
      return b;
    };
    if (this.mesh) for (const b of [this.mesh.position, this.mesh.normal, this.mesh.index]) b.destroy();
    // orbit about the centre of the bounding box
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < positions.length; i++) {
      lo[i % 3] = Math.min(lo[i % 3], positions[i]);
      hi[i % 3] = Math.max(hi[i % 3], positions[i]);
    }
    this.centre = lo.map((l, k) => (l + hi[k]) / 2);
    this.mesh = {
      position: buffer(positions, GPUBufferUsage.VERTEX),
      normal: buffer(normals, GPUBufferUsage.VERTEX),
      index: buffer(indices, GPUBufferUsage.INDEX),
      count: indices.length,
    };
  }

  targets() {
    const w = Math.max(1, Math.round(this.canvas.clientWidth * devicePixelRatio));
    const h = Math.max(1, Math.round(this.canvas.clientHeight * devicePixelRatio));
    if (this.canvas.width !== w || this.canvas.height !== h || !this.depth) {
      this.canvas.width = w;
      this.canvas.height = h;
      this.depth?.destroy();
      this.color?.destroy();
      const size = [w, h];
      this.depth = this.device.createTexture({ size, format: "depth24plus", sampleCount: 4, usage: GPUTextureUsage.RENDER_ATTACHMENT });
      this.color = this.device.createTexture({ size, format: this.format, sampleCount: 4, usage: GPUTextureUsage.RENDER_ATTACHMENT });
    }
  }

  draw() {
    this.targets();
    const aspect = this.canvas.width / this.canvas.height;
    const [cx, cy, cz] = this.centre ?? [0, 0, 0];
    const recentre = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, -cx, -cy, -cz, 1];
    const view = multiply(orbit(this.yaw, this.pitch, this.distance), recentre);
    const mvp = multiply(perspective(0.8, aspect, 0.1, 50), view);
    // a headlight: the direction to the camera is the third row of the orbit's rotation
    const cp = Math.cos(this.pitch);
    const toCamera = [Math.sin(this.yaw) * cp, -Math.sin(this.pitch), Math.cos(this.yaw) * cp];
    this.device.queue.writeBuffer(this.uniform, 0, new Float32Array([...mvp, ...toCamera, 0]));
    const encoder = this.device.createCommandEncoder();
    const pass = encoder.beginRenderPass({
      colorAttachments: [{ view: this.color.createView(), resolveTarget: this.context.getCurrentTexture().createView(), clearValue: [0.93, 0.945, 0.96, 1], loadOp: "clear", storeOp: "discard" }],
      depthStencilAttachment: { view: this.depth.createView(), depthClearValue: 1, depthLoadOp: "clear", depthStoreOp: "discard" },
    });
    if (this.mesh) {
      pass.setPipeline(this.pipeline);
      pass.setBindGroup(0, this.bindGroup);
      pass.setVertexBuffer(0, this.mesh.position);
      pass.setVertexBuffer(1, this.mesh.normal);
      pass.setIndexBuffer(this.mesh.index, "uint32");
      pass.drawIndexed(this.mesh.count);
    }
    pass.end();
    this.device.queue.submit([encoder.finish()]);
    this.frames++;
  }
}
