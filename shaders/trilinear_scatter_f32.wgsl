// prelude: trilinear_corners.wgsl
// Gradient of trilinear sampling wrt the grid by scatter-add with atomicAdd on
// atomic<f32> (needs SHADER_FLOAT32_ATOMIC), its own module so that trilinear.wgsl stays
// free of atomic<f32>. Convention: see src/ops/trilinear.rs.

// ---- gradient wrt the grid by scatter-add, float-atomic variant
@group(0) @binding(1) var<storage, read_write> sc_grid: array<atomic<f32>>;
@group(0) @binding(2) var<storage, read> sc_points: array<f32>;
@group(0) @binding(3) var<storage, read> sc_upstream: array<f32>;

@compute @workgroup_size(WG)
fn scatter_f32(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let p = point_index(wid, nwg, lid);
    if (p >= params.points) { return; }
    let cs = corners(p, sc_points[3u * p], sc_points[3u * p + 1u], sc_points[3u * p + 2u]);
    let w = weights(cs.t);
    for (var ch = 0u; ch < params.channels; ch++) {
        let g = cs.base + ch * params.dims.w;
        let up = sc_upstream[p * params.channels + ch];
        for (var k = 0u; k < 8u; k++) {
            atomicAdd(&sc_grid[g + cs.offsets[k]], w[k] * up);
        }
    }
}
