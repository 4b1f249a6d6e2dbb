// The PoNQ decoder heads' output parameterization (docs/model.md, "Output parameterisation"):
// raw network channels -> cell points, unit normals, PSD quadric blocks, and the backward
// of each. Tensors are [B, C, N, N, N] channels first, cell flat index (x N + y) N + z.
//
// Channels of point k: points and normals 3k + axis, quadrics 6k + j. With bk = b K + k,
// element (b, 3k + axis, cell) sits at (3 bk + axis) N³ + cell, so the kernels need only
// N³, not K or B: one invocation per element (points) or per (b, k, cell) group.

struct HeadParams {
    items: u32, // elements (cell_points) or (b, k, cell) groups (the others)
    n: u32,     // cells per axis
    cells: u32, // N³
    pad0: u32,
    h: f32,     // cell side 2 / N
    pad1: f32,
    pad2: f32,
    pad3: f32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: HeadParams;
// Forward: out = f(raw). Backward: out = d loss / d raw, in0 = raw, in1 = d loss / d f(raw).
@group(0) @binding(1) var<storage, read_write> out0: array<f32>;
@group(0) @binding(2) var<storage, read> in0: array<f32>;
@group(0) @binding(3) var<storage, read> in1: array<f32>;

fn item_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y) * WG + lid;
}

// The flat index of group g's first element (channel 3 bk or 6 bk at the group's cell);
// the group's other elements follow N³ apart.
fn group_base(g: u32, channels: u32) -> u32 {
    return (g / params.cells) * channels * params.cells + g % params.cells;
}

// ---- cell_points: v = cell centre + (h/2) tanh(raw)

// tanh saturates to ±1 in f32 beyond |x| = 9; the clamp keeps drivers whose tanh goes
// through exp(2x) from turning huge logits into inf / inf.
fn bounded_tanh(x: f32) -> f32 {
    return tanh(clamp(x, -15.0, 15.0));
}

fn centre_coord(i: u32) -> f32 {
    let cell = i % params.cells;
    let axis = (i / params.cells) % 3u;
    var c = cell % params.n; // z
    if (axis == 0u) {
        c = cell / (params.n * params.n);
    } else if (axis == 1u) {
        c = (cell / params.n) % params.n;
    }
    return -1.0 + (f32(c) + 0.5) * params.h;
}

@compute @workgroup_size(WG)
fn cell_points_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_index) lid: u32) {
    let i = item_index(wid, nwg, lid);
    if (i >= params.items) { return; }
    out0[i] = centre_coord(i) + 0.5 * params.h * bounded_tanh(in0[i]);
}

@compute @workgroup_size(WG)
fn cell_points_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                        @builtin(local_invocation_index) lid: u32) {
    let i = item_index(wid, nwg, lid);
    if (i >= params.items) { return; }
    let t = bounded_tanh(in0[i]);
    out0[i] = in1[i] * 0.5 * params.h * (1.0 - t * t);
}

// ---- unit_normals: n = r / sqrt(|r|² + 1e-12); dn/dr = (I - n nᵀ) / s

const NORMAL_EPS: f32 = 1e-12;

fn load3(base: u32) -> vec3<f32> {
    let s = params.cells;
    return vec3<f32>(in0[base], in0[base + s], in0[base + 2u * s]);
}

@compute @workgroup_size(WG)
fn unit_normals_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                        @builtin(local_invocation_index) lid: u32) {
    let g = item_index(wid, nwg, lid);
    if (g >= params.items) { return; }
    let base = group_base(g, 3u);
    let s = params.cells;
    let r = load3(base);
    let n = r * inverseSqrt(dot(r, r) + NORMAL_EPS);
    out0[base] = n.x;
    out0[base + s] = n.y;
    out0[base + 2u * s] = n.z;
}

@compute @workgroup_size(WG)
fn unit_normals_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_index) lid: u32) {
    let g = item_index(wid, nwg, lid);
    if (g >= params.items) { return; }
    let base = group_base(g, 3u);
    let s = params.cells;
    let r = load3(base);
    let up = vec3<f32>(in1[base], in1[base + s], in1[base + 2u * s]);
    let inv_s = inverseSqrt(dot(r, r) + NORMAL_EPS);
    let n = r * inv_s;
    let d = (up - n * dot(n, up)) * inv_s;
    out0[base] = d.x;
    out0[base + s] = d.y;
    out0[base + 2u * s] = d.z;
}

// ---- cholesky_quadric: raw (L00, L10, L11, L20, L21, L22), diagonal through softplus,
// A = L Lᵀ as (xx, xy, xz, yy, yz, zz).

// PyTorch's softplus (beta 1, threshold 20): log(1 + e^x), x itself above 20. Below -3 the
// series of log1p(y), y = e^x, replaces log(1 + y), which would lose y's low digits.
fn softplus(x: f32) -> f32 {
    if (x > 20.0) { return x; }
    let y = exp(x);
    if (x < -3.0) {
        return y * (1.0 - y * (0.5 - y * (1.0 / 3.0 - y * (0.25 - y * (0.2 - y / 6.0)))));
    }
    return log(1.0 + y);
}

// d softplus / dx = sigmoid(x) (1 above the threshold), written so that no exp overflows.
fn softplus_slope(x: f32) -> f32 {
    if (x > 20.0) { return 1.0; }
    if (x >= 0.0) { return 1.0 / (1.0 + exp(-x)); }
    let e = exp(x);
    return e / (1.0 + e);
}

// d loss / d A of one (b, k, cell) group, the six stored entries of the symmetric block
// (shared by both quadric parameterizations' backward).
struct Block {
    xx: f32,
    xy: f32,
    xz: f32,
    yy: f32,
    yz: f32,
    zz: f32,
}

fn load_block_gradient(base: u32) -> Block {
    let s = params.cells;
    return Block(in1[base], in1[base + s], in1[base + 2u * s], in1[base + 3u * s],
                 in1[base + 4u * s], in1[base + 5u * s]);
}

struct Factor {
    d: vec3<f32>, // softplus of the diagonal raws: L00, L11, L22
    l10: f32,
    l20: f32,
    l21: f32,
}

fn load_factor(base: u32) -> Factor {
    let s = params.cells;
    return Factor(
        vec3<f32>(softplus(in0[base]), softplus(in0[base + 2u * s]), softplus(in0[base + 5u * s])),
        in0[base + s],
        in0[base + 3u * s],
        in0[base + 4u * s],
    );
}

@compute @workgroup_size(WG)
fn cholesky_quadric_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                            @builtin(local_invocation_index) lid: u32) {
    let g = item_index(wid, nwg, lid);
    if (g >= params.items) { return; }
    let base = group_base(g, 6u);
    let s = params.cells;
    let f = load_factor(base);
    out0[base] = f.d.x * f.d.x;                               // xx
    out0[base + s] = f.d.x * f.l10;                           // xy
    out0[base + 2u * s] = f.d.x * f.l20;                      // xz
    out0[base + 3u * s] = f.l10 * f.l10 + f.d.y * f.d.y;      // yy
    out0[base + 4u * s] = f.l10 * f.l20 + f.d.y * f.l21;      // yz
    out0[base + 5u * s] = f.l20 * f.l20 + f.l21 * f.l21 + f.d.z * f.d.z; // zz
}

@compute @workgroup_size(WG)
fn cholesky_quadric_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                             @builtin(local_invocation_index) lid: u32) {
    let g = item_index(wid, nwg, lid);
    if (g >= params.items) { return; }
    let base = group_base(g, 6u);
    let s = params.cells;
    let f = load_factor(base);
    let ga = load_block_gradient(base);
    // d (Σ g_c A_c) / d L, then the softplus slope on the diagonal.
    let d00 = 2.0 * f.d.x * ga.xx + f.l10 * ga.xy + f.l20 * ga.xz;
    let d10 = f.d.x * ga.xy + 2.0 * f.l10 * ga.yy + f.l20 * ga.yz;
    let d11 = 2.0 * f.d.y * ga.yy + f.l21 * ga.yz;
    let d20 = f.d.x * ga.xz + f.l10 * ga.yz + 2.0 * f.l20 * ga.zz;
    let d21 = f.d.y * ga.yz + 2.0 * f.l21 * ga.zz;
    let d22 = 2.0 * f.d.z * ga.zz;
    out0[base] = d00 * softplus_slope(in0[base]);
    out0[base + s] = d10;
    out0[base + 2u * s] = d11 * softplus_slope(in0[base + 2u * s]);
    out0[base + 3u * s] = d20;
    out0[base + 4u * s] = d21;
    out0[base + 5u * s] = d22 * softplus_slope(in0[base + 5u * s]);
}

// ---- square_quadric: raw (s_xx, s_xy, s_xz, s_yy, s_yz, s_zz) of a symmetric S, with
// 1/sqrt(3) added to its diagonal, A = S S as (xx, xy, xz, yy, yz, zz). Unlike a Cholesky
// factor, the square root of a PSD matrix is continuous in it: the Cholesky factor of n nᵀ
// flips the sign of a column where n_x changes sign (axis-aligned faces, cylinders), which
// a smooth network cannot follow. The offset makes a zero raw A = I / 3, the best constant.

const SQUARE_OFFSET: f32 = 0.57735027;

struct Sym {
    d: vec3<f32>, // s_xx, s_yy, s_zz (offset included)
    xy: f32,
    xz: f32,
    yz: f32,
}

fn load_sym(base: u32) -> Sym {
    let s = params.cells;
    return Sym(
        vec3<f32>(in0[base], in0[base + 3u * s], in0[base + 5u * s]) + vec3<f32>(SQUARE_OFFSET),
        in0[base + s],
        in0[base + 2u * s],
        in0[base + 4u * s],
    );
}

@compute @workgroup_size(WG)
fn square_quadric_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                          @builtin(local_invocation_index) lid: u32) {
    let g = item_index(wid, nwg, lid);
    if (g >= params.items) { return; }
    let base = group_base(g, 6u);
    let s = params.cells;
    let m = load_sym(base);
    out0[base] = m.d.x * m.d.x + m.xy * m.xy + m.xz * m.xz;                 // xx
    out0[base + s] = m.d.x * m.xy + m.xy * m.d.y + m.xz * m.yz;             // xy
    out0[base + 2u * s] = m.d.x * m.xz + m.xy * m.yz + m.xz * m.d.z;        // xz
    out0[base + 3u * s] = m.xy * m.xy + m.d.y * m.d.y + m.yz * m.yz;        // yy
    out0[base + 4u * s] = m.xy * m.xz + m.d.y * m.yz + m.yz * m.d.z;        // yz
    out0[base + 5u * s] = m.xz * m.xz + m.yz * m.yz + m.d.z * m.d.z;        // zz
}

@compute @workgroup_size(WG)
fn square_quadric_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                           @builtin(local_invocation_index) lid: u32) {
    let g = item_index(wid, nwg, lid);
    if (g >= params.items) { return; }
    let base = group_base(g, 6u);
    let s = params.cells;
    let m = load_sym(base);
    let ga = load_block_gradient(base);
    // d (Σ_c g_c A_c) / d s for each of S's six entries.
    out0[base] = 2.0 * m.d.x * ga.xx + m.xy * ga.xy + m.xz * ga.xz;
    out0[base + s] = 2.0 * m.xy * ga.xx + (m.d.x + m.d.y) * ga.xy + m.yz * ga.xz + 2.0 * m.xy * ga.yy
        + m.xz * ga.yz;
    out0[base + 2u * s] = 2.0 * m.xz * ga.xx + m.yz * ga.xy + (m.d.x + m.d.z) * ga.xz + m.xy * ga.yz
        + 2.0 * m.xz * ga.zz;
    out0[base + 3u * s] = m.xy * ga.xy + 2.0 * m.d.y * ga.yy + m.yz * ga.yz;
    out0[base + 4u * s] = m.xz * ga.xy + m.xy * ga.xz + 2.0 * m.yz * ga.yy + (m.d.y + m.d.z) * ga.yz
        + 2.0 * m.yz * ga.zz;
    out0[base + 5u * s] = m.xz * ga.xz + m.yz * ga.yz + 2.0 * m.d.z * ga.zz;
}
