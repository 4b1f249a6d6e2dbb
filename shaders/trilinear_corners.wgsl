// Shared by trilinear.wgsl and trilinear_scatter_f32.wgsl, which the Rust side
// prepends it to (src/ops/trilinear.rs): the parameters and the corner / weight code of
// a point. Two modules because a module that merely declares atomic<f32> is rejected on
// adapters without SHADER_FLOAT32_ATOMIC; one copy of the corner code so they agree.

struct TrilinearParams {
    points: u32,   // B · P
    per_batch: u32, // P
    channels: u32, // C
    pad0: u32,
    dims: vec4<u32>, // X, Y, Z, X·Y·Z
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: TrilinearParams;

struct Corners {
    base: u32,            // grid offset of channel 0 of this point's batch
    offsets: array<u32, 8>, // corner (a, b, c) at index 4a + 2b + c: X, Y, Z low/high
    t: vec3<f32>,         // fractional position along X, Y, Z
    inside: vec3<f32>,    // 1 where u was not clamped (du/dp = n/2), 0 where it was
}

fn axis(p: f32, n: u32, lo: ptr<function, u32>, hi: ptr<function, u32>, inside: ptr<function, f32>) -> f32 {
    let nf = f32(n);
    let u_raw = (p + 1.0) * 0.5 * nf - 0.5;
    let u = clamp(u_raw, 0.0, nf - 1.0);
    *inside = select(0.0, 1.0, u_raw > 0.0 && u_raw < nf - 1.0);
    let i0 = min(u32(floor(u)), n - 1u);
    *lo = i0;
    *hi = min(i0 + 1u, n - 1u);
    return u - f32(i0);
}

fn corners(point: u32, px: f32, py: f32, pz: f32) -> Corners {
    var c: Corners;
    let d = params.dims;
    var x0: u32; var x1: u32; var y0: u32; var y1: u32; var z0: u32; var z1: u32;
    var ix: f32; var iy: f32; var iz: f32;
    c.t = vec3<f32>(axis(px, d.x, &x0, &x1, &ix), axis(py, d.y, &y0, &y1, &iy),
                    axis(pz, d.z, &z0, &z1, &iz));
    c.inside = vec3<f32>(ix, iy, iz);
    let xs = array<u32, 2>(x0 * d.y * d.z, x1 * d.y * d.z);
    let ys = array<u32, 2>(y0 * d.z, y1 * d.z);
    let zs = array<u32, 2>(z0, z1);
    for (var k = 0u; k < 8u; k++) {
        c.offsets[k] = xs[k >> 2u] + ys[(k >> 1u) & 1u] + zs[k & 1u];
    }
    c.base = (point / params.per_batch) * params.channels * d.w;
    return c;
}

fn weights(t: vec3<f32>) -> array<f32, 8> {
    let wx = array<f32, 2>(1.0 - t.x, t.x);
    let wy = array<f32, 2>(1.0 - t.y, t.y);
    let wz = array<f32, 2>(1.0 - t.z, t.z);
    var w: array<f32, 8>;
    for (var k = 0u; k < 8u; k++) {
        w[k] = wx[k >> 2u] * wy[(k >> 1u) & 1u] * wz[k & 1u];
    }
    return w;
}

fn point_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
}
