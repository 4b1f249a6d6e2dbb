// Memory-bandwidth ceiling microkernel: axpy on vec4 arrays (y = a·x + y, 12 bytes per
// float moved), each invocation one vec4 at a contiguous index, so it measures what the
// adapter streams through storage buffers with the simplest access there is. The bench
// compares the engine's memory-bound kernels against it.

struct AxpyParams {
    n4: u32,     // vec4 elements
    a: f32,
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> params: AxpyParams;
@group(0) @binding(1) var<storage, read_write> y: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> x: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn axpy_vec4(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    if (i >= params.n4) {
        return;
    }
    y[i] = fma(vec4<f32>(params.a), x[i], y[i]);
}
