// Softmax over the last axis of a [rows, n] view, forward and backward, one invocation per
// row (the attention logits on CPU adapters: 32768 rows of 512 per unet_tiny call, enough
// rows to fill the device, each streamed by one lane).
// Forward: one pass keeps the running max m and the sum l of exp(x - m) (one exp per
// element: the factor of whichever of m and x is smaller), a second writes
// exp(x - m) / l. Backward: dx = p (g - sum_j g_j p_j), a dot pass and a write pass.
// The `_vec4` entries do the same on rows of n a multiple of 4, read and written as vec4s
// (lavapipe loads lane by lane, so a vec4 costs about what a float does).

struct SoftmaxParams {
    rows: u32,
    n: u32,
    pad0: u32,
    pad1: u32,
}

override WG: u32 = 64u;
// Finite stand-in for -inf: exp(LOWEST - x) is 0 without inf - inf = NaN on the first element.
const LOWEST: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> params: SoftmaxParams;

fn row_of(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
}

// (m, l) after one more element x.
fn online(ml: vec2<f32>, x: f32) -> vec2<f32> {
    let d = x - ml.x;
    let e = exp(-abs(d));
    // x above the max: the old sum scales by e and x adds 1; else x adds e.
    return select(vec2<f32>(ml.x, ml.y + e), vec2<f32>(x, ml.y * e + 1.0), d > 0.0);
}

// ---- forward: sf_y = softmax(sf_x) per row
@group(0) @binding(1) var<storage, read_write> sf_y: array<f32>;
@group(0) @binding(2) var<storage, read> sf_x: array<f32>;

@compute @workgroup_size(WG)
fn softmax_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let row = row_of(wid, nwg, lid);
    if (row >= params.rows) { return; }
    let base = row * params.n;
    var ml = vec2<f32>(LOWEST, 0.0);
    for (var j = 0u; j < params.n; j++) {
        ml = online(ml, sf_x[base + j]);
    }
    let inv_l = 1.0 / ml.y;
    for (var j = 0u; j < params.n; j++) {
        sf_y[base + j] = exp(sf_x[base + j] - ml.x) * inv_l;
    }
}

@group(0) @binding(1) var<storage, read_write> sf_y4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> sf_x4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn softmax_forward_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                        @builtin(local_invocation_index) lid: u32) {
    let row = row_of(wid, nwg, lid);
    if (row >= params.rows) { return; }
    let n4 = params.n / 4u;
    let base = row * n4;
    var ml = vec2<f32>(LOWEST, 0.0);
    for (var j = 0u; j < n4; j++) {
        let x = sf_x4[base + j];
        ml = online(online(online(online(ml, x.x), x.y), x.z), x.w);
    }
    let inv_l = 1.0 / ml.y;
    for (var j = 0u; j < n4; j++) {
        sf_y4[base + j] = exp(sf_x4[base + j] - vec4<f32>(ml.x)) * inv_l;
    }
}

// ---- backward: sb_dx = sb_y (sb_g - sum_j sb_g_j sb_y_j) per row
@group(0) @binding(1) var<storage, read_write> sb_dx: array<f32>;
@group(0) @binding(2) var<storage, read> sb_y: array<f32>;
@group(0) @binding(3) var<storage, read> sb_g: array<f32>;

@compute @workgroup_size(WG)
fn softmax_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32) {
    let row = row_of(wid, nwg, lid);
    if (row >= params.rows) { return; }
    let base = row * params.n;
    var dot = 0.0;
    for (var j = 0u; j < params.n; j++) {
        dot = fma(sb_g[base + j], sb_y[base + j], dot);
    }
    for (var j = 0u; j < params.n; j++) {
        sb_dx[base + j] = sb_y[base + j] * (sb_g[base + j] - dot);
    }
}

@group(0) @binding(1) var<storage, read_write> sb_dx4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> sb_y4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> sb_g4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn softmax_backward_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_index) lid: u32) {
    let row = row_of(wid, nwg, lid);
    if (row >= params.rows) { return; }
    let n4 = params.n / 4u;
    let base = row * n4;
    // four partial dots, summed at the end (independent add chains)
    var dot4 = vec4<f32>(0.0);
    for (var j = 0u; j < n4; j++) {
        dot4 = fma(sb_g4[base + j], sb_y4[base + j], dot4);
    }
    let dot = (dot4.x + dot4.y) + (dot4.z + dot4.w);
    for (var j = 0u; j < n4; j++) {
        sb_dx4[base + j] = sb_y4[base + j] * (sb_g4[base + j] - vec4<f32>(dot));
    }
}
