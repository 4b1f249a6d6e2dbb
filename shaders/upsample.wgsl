// Nearest x2 upsampling of [batch, channels, x, y, z] activations (z fastest) and its
// adjoint (each coarse cell receives the sum of its 8 children).

struct UpsampleParams {
    // batch * channels
    planes: u32,
    // coarse (input) extent; the fine extent is twice each.
    in_x: u32,
    in_y: u32,
    in_z: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: UpsampleParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

// The engine folds large linear dispatches into y and z (Workgroups::Linear).
fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
}

// one invocation per coarse voxel: its 8 children in dst [planes, 2x, 2y, 2z] as four
// vec2 stores (fine z pairs start at even indices). Per fine voxel this is an eighth of
// the index divisions, which lavapipe does lane by lane, and a quarter of the stores.
@group(0) @binding(2) var<storage, read_write> dst2: array<vec2<f32>>;

@compute @workgroup_size(WG)
fn upsample2_forward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    if (idx >= params.planes * params.in_x * params.in_y * params.in_z) {
        return;
    }
    let z = idx % params.in_z;
    let y = (idx / params.in_z) % params.in_y;
    let x = (idx / (params.in_z * params.in_y)) % params.in_x;
    let plane = idx / (params.in_z * params.in_y * params.in_x);
    let v = vec2<f32>(src[idx]);
    let fy = 2u * params.in_y;
    // vec2 units per fine z row
    let row2 = params.in_z;
    for (var dx = 0u; dx < 2u; dx++) {
        for (var dy = 0u; dy < 2u; dy++) {
            dst2[((plane * 2u * params.in_x + 2u * x + dx) * fy + 2u * y + dy) * row2 + z] = v;
        }
    }
}

// one invocation per coarse voxel: dst [planes, x, y, z] = sum of the 8 children in src
@compute @workgroup_size(WG)
fn upsample2_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    if (idx >= params.planes * params.in_x * params.in_y * params.in_z) {
        return;
    }
    let z = idx % params.in_z;
    let y = (idx / params.in_z) % params.in_y;
    let x = (idx / (params.in_z * params.in_y)) % params.in_x;
    let plane = idx / (params.in_z * params.in_y * params.in_x);
    let fy = 2u * params.in_y;
    let fz = 2u * params.in_z;
    var s = 0.0;
    for (var dx = 0u; dx < 2u; dx++) {
        for (var dy = 0u; dy < 2u; dy++) {
            let base = ((plane * 2u * params.in_x + 2u * x + dx) * fy + 2u * y + dy) * fz + 2u * z;
            s += src[base] + src[base + 1u];
        }
    }
    dst[idx] = s;
}
