// prelude: trilinear_corners.wgsl
// Trilinear sampling of a grid [B, C, X, Y, Z] at points [B, P, 3] in [-1, 1]^3, out
// [B, P, C]. Convention (see src/ops/trilinear.rs): values sit at cell centres, so
// coordinate p maps to the continuous index u = (p + 1) / 2 · n − 0.5 (align_corners =
// False); point component 0 indexes X (the slowest spatial axis), 2 indexes Z (fastest);
// indices are clamped to the edge. One invocation per point: its 8 corners and weights
// are computed once and reused for every channel.
//
// This module holds the forward, the gradient wrt the points and the scatter of the
// gradient wrt the grid with a compare-exchange loop on u32 bit patterns (any adapter).
// The float-atomic scatter lives in trilinear_scatter_f32.wgsl, because a module that
// merely declares atomic<f32> is rejected on adapters without SHADER_FLOAT32_ATOMIC.

// ---- forward
@group(0) @binding(1) var<storage, read_write> fw_out: array<f32>;
@group(0) @binding(2) var<storage, read> fw_grid: array<f32>;
@group(0) @binding(3) var<storage, read> fw_points: array<f32>;

@compute @workgroup_size(WG)
fn sample(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let p = point_index(wid, nwg, lid);
    if (p >= params.points) { return; }
    let cs = corners(p, fw_points[3u * p], fw_points[3u * p + 1u], fw_points[3u * p + 2u]);
    let w = weights(cs.t);
    for (var ch = 0u; ch < params.channels; ch++) {
        let g = cs.base + ch * params.dims.w;
        var acc = 0.0;
        for (var k = 0u; k < 8u; k++) {
            acc += w[k] * fw_grid[g + cs.offsets[k]];
        }
        fw_out[p * params.channels + ch] = acc;
    }
}

// ---- gradient wrt the points: Σ_c g_c · ∂f_c/∂t · ∂t/∂p, ∂t/∂p = n/2 where unclamped
@group(0) @binding(1) var<storage, read_write> pg_out: array<f32>;
@group(0) @binding(2) var<storage, read> pg_grid: array<f32>;
@group(0) @binding(3) var<storage, read> pg_points: array<f32>;
@group(0) @binding(4) var<storage, read> pg_upstream: array<f32>;

@compute @workgroup_size(WG)
fn point_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let p = point_index(wid, nwg, lid);
    if (p >= params.points) { return; }
    let cs = corners(p, pg_points[3u * p], pg_points[3u * p + 1u], pg_points[3u * p + 2u]);
    let t = cs.t;
    // ∂w_k/∂t for corner k = 4a + 2b + c: the factor of the differentiated axis becomes ±1.
    var dwx: array<f32, 8>;
    var dwy: array<f32, 8>;
    var dwz: array<f32, 8>;
    for (var k = 0u; k < 8u; k++) {
        let a = f32(k >> 2u);
        let b = f32((k >> 1u) & 1u);
        let c = f32(k & 1u);
        let fx = mix(1.0 - t.x, t.x, a);
        let fy = mix(1.0 - t.y, t.y, b);
        let fz = mix(1.0 - t.z, t.z, c);
        dwx[k] = (2.0 * a - 1.0) * fy * fz;
        dwy[k] = fx * (2.0 * b - 1.0) * fz;
        dwz[k] = fx * fy * (2.0 * c - 1.0);
    }
    var dt = vec3<f32>(0.0);
    for (var ch = 0u; ch < params.channels; ch++) {
        let g = cs.base + ch * params.dims.w;
        let up = pg_upstream[p * params.channels + ch];
        var acc = vec3<f32>(0.0);
        for (var k = 0u; k < 8u; k++) {
            let v = pg_grid[g + cs.offsets[k]];
            acc += v * vec3<f32>(dwx[k], dwy[k], dwz[k]);
        }
        dt += up * acc;
    }
    let scale = 0.5 * vec3<f32>(f32(params.dims.x), f32(params.dims.y), f32(params.dims.z));
    let dp = dt * scale * cs.inside;
    pg_out[3u * p] = dp.x;
    pg_out[3u * p + 1u] = dp.y;
    pg_out[3u * p + 2u] = dp.z;
}

// ---- gradient wrt the grid by scatter-add, compare-exchange variant
@group(0) @binding(1) var<storage, read_write> sc_grid_bits: array<atomic<u32>>;
@group(0) @binding(2) var<storage, read> sc_points: array<f32>;
@group(0) @binding(3) var<storage, read> sc_upstream: array<f32>;

fn add_bits(i: u32, v: f32) {
    var old = atomicLoad(&sc_grid_bits[i]);
    loop {
        let r = atomicCompareExchangeWeak(&sc_grid_bits[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if (r.exchanged) { break; }
        old = r.old_value;
    }
}

@compute @workgroup_size(WG)
fn scatter_cas(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let p = point_index(wid, nwg, lid);
    if (p >= params.points) { return; }
    let cs = corners(p, sc_points[3u * p], sc_points[3u * p + 1u], sc_points[3u * p + 2u]);
    let w = weights(cs.t);
    for (var ch = 0u; ch < params.channels; ch++) {
        let g = cs.base + ch * params.dims.w;
        let up = sc_upstream[p * params.channels + ch];
        for (var k = 0u; k < 8u; k++) {
            add_bits(g + cs.offsets[k], w[k] * up);
        }
    }
}
