// Seeded random numbers: Philox4x32-10 (Salmon et al., SC'11), a counter-based generator.
// Element i of a fill uses the block with counter (i / 4, offset_lo, offset_hi, 0) and key
// (seed_lo, seed_hi), word i % 4 of it. Each value depends only on (seed, offset, i), never
// on the workgroup size or the dispatch shape, so every run and every adapter gives the
// same 32-bit words. The CPU twin is `ops::random::philox4x32_10`.

struct RandomParams {
    n: u32,
    key_lo: u32,
    key_hi: u32,
    offset_lo: u32,
    offset_hi: u32,
    // uniform: lo + (hi - lo) * u; normal: a = mean, b = std.
    a: f32,
    b: f32,
    pad: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: RandomParams;
@group(0) @binding(1) var<storage, read_write> out0: array<f32>;

const M0: u32 = 0xD2511F53u;
const M1: u32 = 0xCD9E8D57u;
const W0: u32 = 0x9E3779B9u;
const W1: u32 = 0xBB67AE85u;

// The 64-bit product a * b as (hi, lo): WGSL has no 64-bit integers, so the high word is
// assembled from 16-bit halves (every partial sum below fits in 32 bits).
fn mul_hi_lo(a: u32, b: u32) -> vec2<u32> {
    let a0 = a & 0xFFFFu;
    let a1 = a >> 16u;
    let b0 = b & 0xFFFFu;
    let b1 = b >> 16u;
    let p00 = a0 * b0;
    let p01 = a0 * b1;
    let p10 = a1 * b0;
    let p11 = a1 * b1;
    let mid = (p00 >> 16u) + (p01 & 0xFFFFu) + (p10 & 0xFFFFu);
    let hi = p11 + (p01 >> 16u) + (p10 >> 16u) + (mid >> 16u);
    return vec2<u32>(hi, a * b);
}

fn philox(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var round = 0u; round < 10u; round++) {
        let p0 = mul_hi_lo(M0, c.x);
        let p1 = mul_hi_lo(M1, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
        k = k + vec2<u32>(W0, W1);
    }
    return c;
}

fn block_of(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
}

fn bits(block: u32) -> vec4<u32> {
    return philox(vec4<u32>(block, params.offset_lo, params.offset_hi, 0u),
                  vec2<u32>(params.key_lo, params.key_hi));
}

// [0, 1): the top 24 bits, exactly representable in f32.
fn to_unit(x: u32) -> f32 {
    return f32(x >> 8u) * 5.9604645e-8; // 2^-24
}

// (0, 1]: never 0, so log() below is finite.
fn to_unit_open0(x: u32) -> f32 {
    return f32((x >> 8u) + 1u) * 5.9604645e-8;
}

@compute @workgroup_size(WG)
fn uniform_fill(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let block = block_of(wid, nwg, lid);
    let first = block * 4u;
    if (first >= params.n) { return; }
    let r = bits(block);
    let scale = params.b - params.a;
    for (var j = 0u; j < 4u; j++) {
        if (first + j < params.n) {
            out0[first + j] = params.a + scale * to_unit(r[j]);
        }
    }
}

// ln(u) for 0 < u <= 1 from adds, multiplies and one divide (no builtin log, whose last
// bits vary by adapter): u = 2^e m with m in [sqrt(1/2), sqrt(2)), ln m = 2 atanh(s),
// s = (m - 1) / (m + 1), |s| < 0.172, series to s^13; e ln 2 in two parts (Cody–Waite).
// About 1 ulp; `ops::random::ln_unit` is its CPU twin, operation for operation.
fn ln_unit(u: f32) -> f32 {
    let bits = bitcast<u32>(u);
    var e = i32(bits >> 23u) - 127;
    var m = bitcast<f32>((bits & 0x007FFFFFu) | 0x3F800000u);
    if (m > 1.4142135) {
        m = m * 0.5;
        e = e + 1;
    }
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    let p = 0.6666667 + s2 * (0.4 + s2 * (0.2857143 + s2 * (0.22222222 + s2 * (0.18181819
        + s2 * 0.15384616))));
    let ln_m = 2.0 * s + (s * s2) * p;
    let ef = f32(e);
    return ef * 0.69314575 + (ef * 1.4286068e-6 + ln_m);
}

// (sin(pi t), cos(pi t)) for |t| <= 1: t = q/2 + r exactly (|r| <= 1/4), Taylor series of
// sin(pi r) to r^11 and cos(pi r) to r^12, then the quadrant's rotation. Twin: `sincos_pi`.
fn sincos_pi(t: f32) -> vec2<f32> {
    let q = round(2.0 * t);
    let r = t - 0.5 * q;
    let r2 = r * r;
    let s = r * (3.1415927 + r2 * (-5.1677127 + r2 * (2.550164 + r2 * (-0.5992645
        + r2 * (0.082145885 + r2 * -0.007370431)))));
    let c = 1.0 + r2 * (-4.934802 + r2 * (4.058712 + r2 * (-1.3352628 + r2 * (0.23533063
        + r2 * (-0.02580689 + r2 * 0.0019295743)))));
    switch (i32(q) & 3) {
        case 0: { return vec2<f32>(s, c); }
        case 1: { return vec2<f32>(c, -s); }
        case 2: { return vec2<f32>(-s, -c); }
        default: { return vec2<f32>(-c, s); }
    }
}

// Box–Muller on word pairs (0, 1) and (2, 3): z = sqrt(-2 ln u1) (cos, sin)(pi (2 u2 - 1)).
@compute @workgroup_size(WG)
fn normal_fill(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let block = block_of(wid, nwg, lid);
    let first = block * 4u;
    if (first >= params.n) { return; }
    let r = bits(block);
    var z: array<f32, 4>;
    for (var pair = 0u; pair < 2u; pair++) {
        let radius = sqrt(-2.0 * ln_unit(to_unit_open0(r[2u * pair])));
        let sc = sincos_pi(2.0 * to_unit(r[2u * pair + 1u]) - 1.0);
        z[2u * pair] = radius * sc.y;
        z[2u * pair + 1u] = radius * sc.x;
    }
    for (var j = 0u; j < 4u; j++) {
        if (first + j < params.n) {
            out0[first + j] = params.a + params.b * z[j];
        }
    }
}
