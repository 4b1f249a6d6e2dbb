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

// The same two, one invocation per pair of coarse z (coarse z extent 2 mod 4): the forward
// reads the pair as a vec2 and writes each fine row's 4 z as one vec4, the backward reads
// each fine row's 4 z as a vec4 and writes the pair as a vec2. lavapipe loads and stores
// lane by lane, a vec4 for little more than a float, and divides lane by lane: per coarse
// voxel half the stores and index divisions of the forward, and a quarter of the loads of
// the backward (+56-65 % both ways on [8, 16, 16^3], docs/benchmarks.md). Then per 4
// coarse z (`_quads`, coarse z extent a multiple of 4): a vec4 of coarse z, two vec4s per
// fine row (+19-70 % over the pairs). The rest is the kernels' above, written out again;
// change them together.
@group(0) @binding(1) var<storage, read> src2: array<vec2<f32>>;
@group(0) @binding(1) var<storage, read> src4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn upsample2_forward_pairs(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let hz = params.in_z / 2u;
    if (idx >= params.planes * params.in_x * params.in_y * hz) {
        return;
    }
    let zp = idx % hz;
    let y = (idx / hz) % params.in_y;
    let x = (idx / (hz * params.in_y)) % params.in_x;
    let plane = idx / (hz * params.in_y * params.in_x);
    let v = src2[idx];
    let fine = vec4<f32>(v.x, v.x, v.y, v.y);
    let fy = 2u * params.in_y;
    // vec4 units per fine z row (2 * in_z floats)
    let row4 = hz;
    for (var dx = 0u; dx < 2u; dx++) {
        for (var dy = 0u; dy < 2u; dy++) {
            dst4[((plane * 2u * params.in_x + 2u * x + dx) * fy + 2u * y + dy) * row4 + zp] = fine;
        }
    }
}

@compute @workgroup_size(WG)
fn upsample2_backward_pairs(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let hz = params.in_z / 2u;
    if (idx >= params.planes * params.in_x * params.in_y * hz) {
        return;
    }
    let zp = idx % hz;
    let y = (idx / hz) % params.in_y;
    let x = (idx / (hz * params.in_y)) % params.in_x;
    let plane = idx / (hz * params.in_y * params.in_x);
    let fy = 2u * params.in_y;
    var s = vec2<f32>(0.0);
    for (var dx = 0u; dx < 2u; dx++) {
        for (var dy = 0u; dy < 2u; dy++) {
            let f = src4[((plane * 2u * params.in_x + 2u * x + dx) * fy + 2u * y + dy) * hz + zp];
            s += vec2<f32>(f.x + f.y, f.z + f.w);
        }
    }
    dst2[idx] = s;
}

@compute @workgroup_size(WG)
fn upsample2_forward_quads(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let qz = params.in_z / 4u;
    if (idx >= params.planes * params.in_x * params.in_y * qz) {
        return;
    }
    let zq = idx % qz;
    let y = (idx / qz) % params.in_y;
    let x = (idx / (qz * params.in_y)) % params.in_x;
    let plane = idx / (qz * params.in_y * params.in_x);
    let v = src4[idx];
    let lo = vec4<f32>(v.x, v.x, v.y, v.y);
    let hi = vec4<f32>(v.z, v.z, v.w, v.w);
    let fy = 2u * params.in_y;
    let row4 = params.in_z / 2u;
    for (var dx = 0u; dx < 2u; dx++) {
        for (var dy = 0u; dy < 2u; dy++) {
            let at = ((plane * 2u * params.in_x + 2u * x + dx) * fy + 2u * y + dy) * row4 + 2u * zq;
            dst4[at] = lo;
            dst4[at + 1u] = hi;
        }
    }
}

@compute @workgroup_size(WG)
fn upsample2_backward_quads(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = flat_index(wid, nwg, lid);
    let qz = params.in_z / 4u;
    if (idx >= params.planes * params.in_x * params.in_y * qz) {
        return;
    }
    let zq = idx % qz;
    let y = (idx / qz) % params.in_y;
    let x = (idx / (qz * params.in_y)) % params.in_x;
    let plane = idx / (qz * params.in_y * params.in_x);
    let fy = 2u * params.in_y;
    let row4 = params.in_z / 2u;
    var s = vec4<f32>(0.0);
    for (var dx = 0u; dx < 2u; dx++) {
        for (var dy = 0u; dy < 2u; dy++) {
            let at = ((plane * 2u * params.in_x + 2u * x + dx) * fy + 2u * y + dy) * row4 + 2u * zq;
            let a = src4[at];
            let b = src4[at + 1u];
            s += vec4<f32>(a.x + a.y, a.z + a.w, b.x + b.y, b.z + b.w);
        }
    }
    dst4[idx] = s;
}
