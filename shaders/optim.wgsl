// Optimizer kernels: the global gradient L2 norm (per-parameter partial sums of squares,
// then one workgroup that reduces them and writes the clip scale), the fused AdamW update
// that reads that scale from the buffer (no CPU round trip), and the EMA of the weights.
// Every sum runs in a fixed order, so a step gives the same bits on every run.
// Each kernel has a vec4 form for tensors whose length is a multiple of 4 (the host picks
// it): the same arithmetic per element, a quarter of the loads (lavapipe loads storage
// lane by lane with a bounds check each, so one vec4 costs about a third of four scalars).

struct OptimParams {
    n: u32,
    // sumsq_partial: elements per partial; clip_scale: 1 when clipping is on.
    chunk: u32,
    // sumsq_partial / zero_partials: first partial slot of this parameter.
    out_offset: u32,
    pad0: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    // 1 - lr * weight_decay (decoupled decay, applied before the Adam step).
    decay_factor: f32,
    // lr / (1 - beta1^t)
    step_size: f32,
    // sqrt(1 - beta2^t)
    bias_correction2_sqrt: f32,
    // clip_scale: max_norm; ema: decay.
    value: f32,
}

override WG: u32 = 256u;
override ITEMS: u32 = 4u;

@group(0) @binding(0) var<uniform> params: OptimParams;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
}

// First element of an elementwise kernel's invocation: it handles base + k·WG, k < ITEMS.
fn items_base(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG * ITEMS + lid;
}

// ---- global gradient norm -------------------------------------------------------------
@group(0) @binding(1) var<storage, read_write> partials: array<f32>;
@group(0) @binding(2) var<storage, read> grad_in: array<f32>;

// partials[out_offset + t] = sum of grad^2 over elements [t * chunk, (t + 1) * chunk).
@compute @workgroup_size(WG)
fn sumsq_partial(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let t = linear_id(wid, nwg, lid);
    let start = t * params.chunk;
    if (start >= params.n) { return; }
    let stop = min(params.n, start + params.chunk);
    var acc = vec4<f32>(0.0);
    var i = start;
    for (; i + 4u <= stop; i += 4u) {
        let g = vec4<f32>(grad_in[i], grad_in[i + 1u], grad_in[i + 2u], grad_in[i + 3u]);
        acc += g * g;
    }
    for (; i < stop; i++) {
        acc.x += grad_in[i] * grad_in[i];
    }
    partials[params.out_offset + t] = (acc.x + acc.y) + (acc.z + acc.w);
}

// sumsq_partial for n % 4 == 0 (chunk is a multiple of 4): the same sums, vec4 loads.
@group(0) @binding(2) var<storage, read> grad_in4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn sumsq_partial_vec4(@builtin(workgroup_id) wid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) lid: u32) {
    let t = linear_id(wid, nwg, lid);
    let start = t * params.chunk;
    if (start >= params.n) { return; }
    let stop = min(params.n, start + params.chunk) / 4u;
    var acc = vec4<f32>(0.0);
    for (var i = start / 4u; i < stop; i++) {
        let g = grad_in4[i];
        acc += g * g;
    }
    partials[params.out_offset + t] = (acc.x + acc.y) + (acc.z + acc.w);
}

// partials[out_offset .. out_offset + n] = 0 (a parameter without a gradient this step).
@compute @workgroup_size(WG)
fn zero_partials(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let t = linear_id(wid, nwg, lid);
    if (t >= params.n) { return; }
    partials[params.out_offset + t] = 0.0;
}

// One workgroup: norm_out[0] = sqrt(sum of the n partials), norm_out[1] = the scale that
// torch.nn.utils.clip_grad_norm_ applies: min(1, max_norm / (norm + 1e-6)), or 1 when off.
@group(0) @binding(1) var<storage, read_write> norm_out: array<f32>;
@group(0) @binding(2) var<storage, read> partials_in: array<f32>;

// A fixed size (a power of two): workgroup arrays cannot be sized by an override.
const REDUCE_WG: u32 = 256u;
var<workgroup> lane_sums: array<f32, REDUCE_WG>;

@compute @workgroup_size(REDUCE_WG)
fn clip_scale(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var i = lid; i < params.n; i += REDUCE_WG) {
        acc += partials_in[i];
    }
    lane_sums[lid] = acc;
    workgroupBarrier();
    for (var width = REDUCE_WG / 2u; width > 0u; width /= 2u) {
        if (lid < width) {
            lane_sums[lid] += lane_sums[lid + width];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        let norm = sqrt(lane_sums[0]);
        norm_out[0] = norm;
        var scale = 1.0;
        if (params.chunk == 1u) {
            scale = min(1.0, params.value / (norm + 1e-6));
        }
        norm_out[1] = scale;
    }
}

// ---- AdamW ----------------------------------------------------------------------------
// PyTorch's torch.optim.AdamW (single-tensor path), with the gradient scaled by the clip
// factor first: g = grad * clip; p *= 1 - lr * wd; m = lerp(m, g, 1 - beta1);
// v = beta2 * v + (1 - beta2) * g^2; p -= step_size * m / (sqrt(v) / sqrt(bc2) + eps).
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read_write> exp_avg: array<f32>;
@group(0) @binding(3) var<storage, read_write> exp_avg_sq: array<f32>;
@group(0) @binding(4) var<storage, read> grad: array<f32>;
@group(0) @binding(5) var<storage, read> clip: array<f32>;

// The update of four elements (the scalar kernel runs it on splats and keeps lane x, so both
// kernels share one formula and give the same bits).
struct AdamWState {
    p: vec4<f32>,
    m: vec4<f32>,
    v: vec4<f32>,
}

fn adamw_step(p: vec4<f32>, m0: vec4<f32>, v0: vec4<f32>, grad_in: vec4<f32>, scale: f32) -> AdamWState {
    let g = grad_in * scale;
    var s: AdamWState;
    s.m = m0 + (1.0 - params.beta1) * (g - m0);
    s.v = params.beta2 * v0 + (1.0 - params.beta2) * g * g;
    let denom = sqrt(s.v) / params.bias_correction2_sqrt + params.eps;
    s.p = p * params.decay_factor - params.step_size * (s.m / denom);
    return s;
}

@compute @workgroup_size(WG)
fn adamw(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let base = items_base(wid, nwg, lid);
    let scale = clip[1];
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        let s = adamw_step(vec4<f32>(param[i]), vec4<f32>(exp_avg[i]), vec4<f32>(exp_avg_sq[i]),
                           vec4<f32>(grad[i]), scale);
        exp_avg[i] = s.m.x;
        exp_avg_sq[i] = s.v.x;
        param[i] = s.p.x;
    }
}

// adamw for n % 4 == 0; params.n counts vec4s here.
@group(0) @binding(1) var<storage, read_write> param4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> exp_avg4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> exp_avg_sq4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> grad4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn adamw_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let base = items_base(wid, nwg, lid);
    let scale = clip[1];
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        let s = adamw_step(param4[i], exp_avg4[i], exp_avg_sq4[i], grad4[i], scale);
        exp_avg4[i] = s.m;
        exp_avg_sq4[i] = s.v;
        param4[i] = s.p;
    }
}

// ---- EMA and copies -------------------------------------------------------------------
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;

// dst = lerp(dst, src, 1 - decay): the shadow weights follow the live ones.
@compute @workgroup_size(WG)
fn ema(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let base = items_base(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst[i] = dst[i] + (1.0 - params.value) * (src[i] - dst[i]);
    }
}

@compute @workgroup_size(WG)
fn copy(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let base = items_base(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst[i] = src[i];
    }
}

// ema and copy for n % 4 == 0; params.n counts vec4s here.
@group(0) @binding(1) var<storage, read_write> dst4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> src4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn ema_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let base = items_base(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        let d = dst4[i];
        dst4[i] = d + (1.0 - params.value) * (src4[i] - d);
    }
}

@compute @workgroup_size(WG)
fn copy_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let base = items_base(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst4[i] = src4[i];
    }
}
