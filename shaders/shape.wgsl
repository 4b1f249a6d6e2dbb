// Data movement: `gather` reads a strided view of the input into a contiguous output
// (permute, expand/broadcast, narrow); `scatter` writes a contiguous input into a strided
// region of the output (concat, narrow backward). Each invocation moves ITEMS elements
// spaced WG apart.

struct ShapeParams {
    n: u32,        // elements to move
    rank: u32,
    offset: u32,   // element offset of the strided side
    pad: u32,
    strides: array<vec4<u32>, 2>, // strides of the strided side per dim, innermost first
}

override WG: u32 = 256u;
override ITEMS: u32 = 4u;

@group(0) @binding(0) var<uniform> params: ShapeParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;

fn dim(a: array<vec4<u32>, 2>, d: u32) -> u32 {
    return a[d / 4u][d % 4u];
}

// Dims are override constants, innermost first (E0 is the last axis), so the compiler turns
// every `/` and `%` into a multiply-shift: integer division is what dominates this kernel on
// CPU adapters otherwise. Unused dims stay 1 and fold away. `params.strides` is innermost
// first too.
override RANK: u32 = 0u;
override E0: u32 = 1u;
override E1: u32 = 1u;
override E2: u32 = 1u;
override E3: u32 = 1u;
override E4: u32 = 1u;
override E5: u32 = 1u;
override E6: u32 = 1u;
override E7: u32 = 1u;

fn strided_index(i: u32) -> u32 {
    var rest = i;
    var idx = params.offset;
    if (RANK > 0u) { idx += (rest % E0) * dim(params.strides, 0u); rest = rest / E0; }
    if (RANK > 1u) { idx += (rest % E1) * dim(params.strides, 1u); rest = rest / E1; }
    if (RANK > 2u) { idx += (rest % E2) * dim(params.strides, 2u); rest = rest / E2; }
    if (RANK > 3u) { idx += (rest % E3) * dim(params.strides, 3u); rest = rest / E3; }
    if (RANK > 4u) { idx += (rest % E4) * dim(params.strides, 4u); rest = rest / E4; }
    if (RANK > 5u) { idx += (rest % E5) * dim(params.strides, 5u); rest = rest / E5; }
    if (RANK > 6u) { idx += (rest % E6) * dim(params.strides, 6u); rest = rest / E6; }
    if (RANK > 7u) { idx += (rest % E7) * dim(params.strides, 7u); }
    return idx;
}

fn first_item(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    let wg = wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
    return wg * WG * ITEMS + lid;
}

@compute @workgroup_size(WG)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst[i] = src[strided_index(i)];
    }
}

@compute @workgroup_size(WG)
fn scatter(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst[strided_index(i)] = src[i];
    }
}

// The same two on vec4s, where the innermost dim is contiguous on both sides and every
// stride and the offset are whole vec4s (the host passes the innermost extent, the strides
// and the offset in vec4 units). lavapipe loads and stores lane by lane, a vec4 for little
// more than a float, and each vec4 shares one index decomposition. The bodies are the ones
// above, written out again; change them together.
@group(0) @binding(1) var<storage, read_write> dst4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> src4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn gather_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst4[i] = src4[strided_index(i)];
    }
}

@compute @workgroup_size(WG)
fn scatter_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let base = first_item(wid, nwg, lid);
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        dst4[strided_index(i)] = src4[i];
    }
}
