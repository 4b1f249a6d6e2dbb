// Data movement: `gather` reads a strided view of the input into a contiguous output
// (permute, expand/broadcast, narrow); `scatter` writes a contiguous input into a strided
// region of the output (concat, narrow backward). Each invocation moves ITEMS elements
// spaced WG apart.

struct ShapeParams {
    n: u32,        // elements to move
    rank: u32,
    offset: u32,   // element offset of the strided side
    pad: u32,
    shape: array<vec4<u32>, 2>,   // shape of the contiguous side
    strides: array<vec4<u32>, 2>, // strides of the strided side, per contiguous-side dim
}

override WG: u32 = 256u;
override ITEMS: u32 = 4u;

@group(0) @binding(0) var<uniform> params: ShapeParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;

fn dim(a: array<vec4<u32>, 2>, d: u32) -> u32 {
    return a[d / 4u][d % 4u];
}

fn strided_index(i: u32) -> u32 {
    var rest = i;
    var idx = params.offset;
    for (var d = i32(params.rank) - 1; d >= 0; d--) {
        let size = dim(params.shape, u32(d));
        idx += (rest % size) * dim(params.strides, u32(d));
        rest = rest / size;
    }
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
