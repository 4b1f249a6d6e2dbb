// Sum over the middle axis of a [outer, reduced, inner] view, in chunks:
// dst[o, c, i] = scale * sum_{r in chunk c} src[o, r, i]. The launcher repeats it until one
// chunk remains, so long reductions run in parallel. Four accumulators give the CPU (lavapipe)
// independent add chains and keep the rounding error of long sums small.

struct ReduceParams {
    outer: u32,
    reduced: u32,
    inner: u32,
    chunks: u32,
    chunk_len: u32,
    scale: f32,
    pad0: u32,
    pad1: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> params: ReduceParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;

@compute @workgroup_size(WG)
fn sum_mid(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let t = (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
    let total = params.outer * params.chunks * params.inner;
    if (t >= total) { return; }
    let i = t % params.inner;
    let c = (t / params.inner) % params.chunks;
    let o = t / (params.inner * params.chunks);
    let r0 = c * params.chunk_len;
    let r1 = min(params.reduced, r0 + params.chunk_len);
    let stride = params.inner;
    var idx = (o * params.reduced + r0) * stride + i;
    var acc = vec4<f32>(0.0);
    var r = r0;
    for (; r + 4u <= r1; r += 4u) {
        acc += vec4<f32>(src[idx], src[idx + stride], src[idx + 2u * stride], src[idx + 3u * stride]);
        idx += 4u * stride;
    }
    for (; r < r1; r++) {
        acc.x += src[idx];
        idx += stride;
    }
    dst[t] = params.scale * ((acc.x + acc.y) + (acc.z + acc.w));
}
