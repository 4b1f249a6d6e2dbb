// FMA ceiling microkernel: 8 independent FMA chains per invocation and no memory
// traffic except one final store, so it measures the adapter's arithmetic peak as the
// compiler sees WGSL. FLOPs per invocation = 2 * 8 * 4 (vec4) * params.iterations.

struct FmaParams {
    iterations: u32,
    invocations: u32,
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: FmaParams;
@group(0) @binding(1) var<storage, read_write> sink: array<f32>;

@compute @workgroup_size(WG)
fn fma_ceiling(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // The engine folds large linear dispatches into y and z (Workgroups::Linear).
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    if (idx >= params.invocations) {
        return;
    }
    // Seeds depend on the invocation so the compiler cannot fold the chains.
    let s = f32(idx) * 1e-7;
    var a0 = vec4<f32>(s, s + 0.1, s + 0.2, s + 0.3);
    var a1 = a0 + 0.01;
    var a2 = a0 + 0.02;
    var a3 = a0 + 0.03;
    var a4 = a0 + 0.04;
    var a5 = a0 + 0.05;
    var a6 = a0 + 0.06;
    var a7 = a0 + 0.07;
    let m = vec4<f32>(0.999999);
    let c = vec4<f32>(1e-6);
    for (var i = 0u; i < params.iterations; i++) {
        a0 = fma(a0, m, c);
        a1 = fma(a1, m, c);
        a2 = fma(a2, m, c);
        a3 = fma(a3, m, c);
        a4 = fma(a4, m, c);
        a5 = fma(a5, m, c);
        a6 = fma(a6, m, c);
        a7 = fma(a7, m, c);
    }
    let t = (a0 + a1) + (a2 + a3) + (a4 + a5) + (a6 + a7);
    sink[idx] = t.x + t.y + t.z + t.w;
}

// The same with 8 scalar chains: FLOPs per invocation = 2 * 8 * params.iterations. On a
// CPU adapter the compiler may pack neighbouring invocations' scalars into SIMD lanes,
// so this and the vec4 variant can differ; the bench reports both and takes the larger
// as the ceiling.
@compute @workgroup_size(WG)
fn fma_ceiling_scalar(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = ((wid.z * nwg.y + wid.y) * nwg.x + wid.x) * WG + lid;
    if (idx >= params.invocations) {
        return;
    }
    let s = f32(idx) * 1e-7;
    var a0 = s;
    var a1 = s + 0.01;
    var a2 = s + 0.02;
    var a3 = s + 0.03;
    var a4 = s + 0.04;
    var a5 = s + 0.05;
    var a6 = s + 0.06;
    var a7 = s + 0.07;
    let m = 0.999999;
    let c = 1e-6;
    for (var i = 0u; i < params.iterations; i++) {
        a0 = fma(a0, m, c);
        a1 = fma(a1, m, c);
        a2 = fma(a2, m, c);
        a3 = fma(a3, m, c);
        a4 = fma(a4, m, c);
        a5 = fma(a5, m, c);
        a6 = fma(a6, m, c);
        a7 = fma(a7, m, c);
    }
    sink[idx] = (a0 + a1) + (a2 + a3) + (a4 + a5) + (a6 + a7);
}
