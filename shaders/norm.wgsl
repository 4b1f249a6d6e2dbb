// GroupNorm over [N, C, spatial...] (contiguous): group g of sample n is the contiguous
// block of CPG = C / G channels × S spatial elements, so every reduction here is a
// reduction over contiguous rows.
//
// Row reductions (`row_reduce`) come in two shapes: one workgroup per row for long rows
// (neighbouring invocations read neighbouring elements: vector loads on lavapipe,
// coalesced on GPUs) and one invocation per row for short rows (many rows, e.g. [N, C]
// features of an MLP). The statistics are two-pass (mean, then the mean of squared
// deviations from it), so a large common offset costs no precision; the vec4 form of the
// long rows (the common case) gets the same from one pass of Welford updates.
//
// SILU fuses y = silu(GroupNorm(x)): the forward applies it as it writes, and the
// backward recomputes the pre-activation a = x̂·w + b from x and the statistics, so the
// chain factor silu'(a) costs no extra tensor and no extra pass.

struct NormParams {
    rows: u32,      // rows reduced by row_reduce
    row_len: u32,   // their length
    n: u32,         // elements of x (normalize, input_grad)
    batch: u32,     // N
    groups: u32,    // G
    eps: f32,
    inv_group: f32, // 1 / (CPG · S)
    pad0: u32,
}

override WG: u32 = 64u;
override ITEMS: u32 = 4u;
// row_reduce: MODE 0 = group statistics of x, MODE 1 = per-channel sums of g and g·x̂.
override MODE: u32 = 0u;
// row_reduce: one workgroup per row (true) or one invocation per row.
override COOPERATIVE: bool = true;
override AFFINE: bool = true;
// Shape as constants, so `/` and `%` compile to multiply-shifts.
override S: u32 = 1u;   // spatial size
override C: u32 = 1u;   // channels
override CPG: u32 = 1u; // channels per group
// param_grad: 0 = d weight (Σ g·x̂), 1 = d bias (Σ g).
override WHICH: u32 = 0u;
// Fused SiLU after the affine GroupNorm (group_norm_silu).
override SILU: bool = false;

@group(0) @binding(0) var<uniform> params: NormParams;

fn linear_wg(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
}

fn sigmoid(a: f32) -> f32 {
    // exp of a non-positive argument only: no overflow for large |a|.
    let e = exp(-abs(a));
    return select(e / (1.0 + e), 1.0 / (1.0 + e), a >= 0.0);
}

fn silu(a: f32) -> f32 {
    return a * sigmoid(a);
}

// d silu(a) / da
fn silu_grad(a: f32) -> f32 {
    let s = sigmoid(a);
    return s * (1.0 + a * (1.0 - s));
}

fn silu4(a: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(silu(a.x), silu(a.y), silu(a.z), silu(a.w));
}

fn silu_grad4(a: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(silu_grad(a.x), silu_grad(a.y), silu_grad(a.z), silu_grad(a.w));
}

// ---- row_reduce: MODE 0 -> out[row] = (mean, rstd) of x's row (row = n·G + g, length
// CPG·S); MODE 1 -> out[row] = (Σ g, Σ g·x̂) over row = n·C + c (length S).
@group(0) @binding(1) var<storage, read_write> rr_out: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> rr_x: array<f32>;
@group(0) @binding(3) var<storage, read> rr_g: array<f32>;
@group(0) @binding(4) var<storage, read> rr_stats: array<vec2<f32>>;
// SILU only: the affine weight and bias (any buffer when not AFFINE).
@group(0) @binding(5) var<storage, read> rr_w: array<f32>;
@group(0) @binding(6) var<storage, read> rr_b: array<f32>;

var<workgroup> partial: array<vec2<f32>, 256>;

fn tree_sum(lid: u32, v: vec2<f32>) -> vec2<f32> {
    partial[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (lid < s) {
            partial[lid] += partial[lid + s];
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier(); // partial is reused by the next tree_sum
    return total;
}

// Sums of this invocation's strided share of a row: stride = WG (cooperative) or 1.
fn row_sum(start: u32, first: u32, step: u32, len: u32) -> f32 {
    var a = vec4<f32>(0.0);
    var i = first;
    for (; i + 3u * step < len; i += 4u * step) {
        a += vec4<f32>(rr_x[start + i], rr_x[start + i + step], rr_x[start + i + 2u * step],
                       rr_x[start + i + 3u * step]);
    }
    for (; i < len; i += step) { a.x += rr_x[start + i]; }
    return (a.x + a.y) + (a.z + a.w);
}

fn row_sq_dev(start: u32, first: u32, step: u32, len: u32, mean: f32) -> f32 {
    var a = vec4<f32>(0.0);
    var i = first;
    for (; i + 3u * step < len; i += 4u * step) {
        let d = vec4<f32>(rr_x[start + i], rr_x[start + i + step], rr_x[start + i + 2u * step],
                          rr_x[start + i + 3u * step]) - mean;
        a += d * d;
    }
    for (; i < len; i += step) { let d = rr_x[start + i] - mean; a.x += d * d; }
    return (a.x + a.y) + (a.z + a.w);
}

// (Σ g, Σ g·(x − mean)) of the share; the caller scales the second by rstd. With SILU, g
// is first multiplied by silu'(a) of the pre-activation a = (x − mean)·rstd·w + b (st is
// (mean, rstd), wc / bc the channel's affine parameters).
fn row_grad_sums(start: u32, first: u32, step: u32, len: u32, st: vec2<f32>, wc: f32,
                 bc: f32) -> vec2<f32> {
    let mean = st.x;
    var sg = vec4<f32>(0.0);
    var sgx = vec4<f32>(0.0);
    var i = first;
    for (; i + 3u * step < len; i += 4u * step) {
        let j = start + i;
        var g = vec4<f32>(rr_g[j], rr_g[j + step], rr_g[j + 2u * step], rr_g[j + 3u * step]);
        let d = vec4<f32>(rr_x[j], rr_x[j + step], rr_x[j + 2u * step], rr_x[j + 3u * step]) - mean;
        if (SILU) { g *= silu_grad4(d * (st.y * wc) + bc); }
        sg += g;
        sgx += g * d;
    }
    for (; i < len; i += step) {
        var g = rr_g[start + i];
        let d = rr_x[start + i] - mean;
        if (SILU) { g *= silu_grad(d * (st.y * wc) + bc); }
        sg.x += g;
        sgx.x += g * d;
    }
    return vec2<f32>((sg.x + sg.y) + (sg.z + sg.w), (sgx.x + sgx.y) + (sgx.z + sgx.w));
}

// The affine parameters of channel row n·C + c for the SILU chain factor (1, 0 without).
fn channel_affine(row: u32) -> vec2<f32> {
    if (SILU && AFFINE) {
        let c = row % C;
        return vec2<f32>(rr_w[c], rr_b[c]);
    }
    return vec2<f32>(1.0, 0.0);
}

@compute @workgroup_size(WG)
fn row_reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let len = params.row_len;
    let inv_len = 1.0 / f32(len);
    if (COOPERATIVE) {
        let row = linear_wg(wid, nwg);
        if (row >= params.rows) { return; }
        let start = row * len;
        if (MODE == 0u) {
            let mean = tree_sum(lid, vec2<f32>(row_sum(start, lid, WG, len), 0.0)).x * inv_len;
            let variance = tree_sum(lid, vec2<f32>(row_sq_dev(start, lid, WG, len, mean), 0.0)).x * inv_len;
            if (lid == 0u) { rr_out[row] = vec2<f32>(mean, inverseSqrt(variance + params.eps)); }
        } else {
            let st = rr_stats[row / CPG];
            let wb = channel_affine(row);
            let s = tree_sum(lid, row_grad_sums(start, lid, WG, len, st, wb.x, wb.y));
            if (lid == 0u) { rr_out[row] = vec2<f32>(s.x, s.y * st.y); }
        }
    } else {
        let row = linear_wg(wid, nwg) * WG + lid;
        if (row >= params.rows) { return; }
        let start = row * len;
        if (MODE == 0u) {
            let mean = row_sum(start, 0u, 1u, len) * inv_len;
            let variance = row_sq_dev(start, 0u, 1u, len, mean) * inv_len;
            rr_out[row] = vec2<f32>(mean, inverseSqrt(variance + params.eps));
        } else {
            let st = rr_stats[row / CPG];
            let wb = channel_affine(row);
            let s = row_grad_sums(start, 0u, 1u, len, st, wb.x, wb.y);
            rr_out[row] = vec2<f32>(s.x, s.y * st.y);
        }
    }
}

// ---- row_reduce_vec4: row_reduce's cooperative form (a workgroup per row) for rows whose
// length and start are multiples of 4 (S % 4 == 0): vec4 loads, a quarter of the loads.
@group(0) @binding(2) var<storage, read> rv_x: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> rv_g: array<vec4<f32>>;

fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

var<workgroup> welford_partial: array<vec3<f32>, 256>;

// (count, mean, M2) of two disjoint sets merged (Chan et al.).
fn welford_merge(a: vec3<f32>, b: vec3<f32>) -> vec3<f32> {
    let n = a.x + b.x;
    if (n == 0.0) { return a; }
    let delta = b.y - a.y;
    let fb = b.x / n;
    return vec3<f32>(n, a.y + delta * fb, a.z + b.z + delta * delta * a.x * fb);
}

fn welford_tree(lid: u32, v: vec3<f32>) -> vec3<f32> {
    welford_partial[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (lid < s) {
            welford_partial[lid] = welford_merge(welford_partial[lid], welford_partial[lid + s]);
        }
        workgroupBarrier();
    }
    return welford_partial[0];
}

@compute @workgroup_size(WG)
fn row_reduce_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let row = linear_wg(wid, nwg);
    if (row >= params.rows) { return; }
    let len4 = params.row_len / 4u;
    let start = row * len4;
    let inv_len = 1.0 / f32(params.row_len);
    if (MODE == 0u) {
        // One pass (Welford per vec4 lane, merged with Chan's formula): x is read once,
        // not twice, and a large common offset still costs no precision.
        var mean = vec4<f32>(0.0);
        var m2 = vec4<f32>(0.0);
        var count = 0.0;
        for (var i = lid; i < len4; i += WG) {
            let v = rv_x[start + i];
            count += 1.0;
            let d = v - mean;
            mean += d * (1.0 / count);
            m2 += d * (v - mean);
        }
        // The four lanes share the count: their mean, and M2 plus the spread of the means.
        let lane_mean = hsum(mean) * 0.25;
        let spread = mean - lane_mean;
        let own = vec3<f32>(4.0 * count, lane_mean, hsum(m2) + count * dot(spread, spread));
        let total = welford_tree(lid, own);
        if (lid == 0u) {
            rr_out[row] = vec2<f32>(total.y, inverseSqrt(total.z * inv_len + params.eps));
        }
    } else {
        let st = rr_stats[row / CPG];
        let wb = channel_affine(row);
        var sg = vec4<f32>(0.0);
        var sgx = vec4<f32>(0.0);
        for (var i = lid; i < len4; i += WG) {
            var g = rv_g[start + i];
            let d = rv_x[start + i] - st.x;
            if (SILU) { g *= silu_grad4(d * (st.y * wb.x) + wb.y); }
            sg += g;
            sgx += g * d;
        }
        let s = tree_sum(lid, vec2<f32>(hsum(sg), hsum(sgx)));
        if (lid == 0u) { rr_out[row] = vec2<f32>(s.x, s.y * st.y); }
    }
}

// ---- normalize: y = (x − mean) · rstd · w[c] + b[c], then silu(y) with SILU
@group(0) @binding(1) var<storage, read_write> nz_y: array<f32>;
@group(0) @binding(2) var<storage, read> nz_x: array<f32>;
@group(0) @binding(3) var<storage, read> nz_stats: array<vec2<f32>>;
@group(0) @binding(4) var<storage, read> nz_w: array<f32>;
@group(0) @binding(5) var<storage, read> nz_b: array<f32>;

@compute @workgroup_size(WG)
fn normalize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let base = linear_wg(wid, nwg) * WG * ITEMS + lid;
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        let nc = i / S;
        let st = nz_stats[nc / CPG];
        var y = (nz_x[i] - st.x) * st.y;
        if (AFFINE) {
            let c = nc % C;
            y = y * nz_w[c] + nz_b[c];
        }
        if (SILU) { y = silu(y); }
        nz_y[i] = y;
    }
}

// ---- normalize_rows: the same when S is a multiple of 4, one channel row (n·C + c) per
// workgroup row (wid.y), so the statistics and affine parameters are one scalar load per
// workgroup and x / y move as vec4 (lavapipe: per-lane loads are what costs).
@group(0) @binding(1) var<storage, read_write> nr_y: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> nr_x: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn normalize_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let nc = wid.y;
    let st = nz_stats[nc / CPG];
    // (x − mean) first, as in normalize: folding the mean into an offset would cancel
    // catastrophically for data far from zero.
    var scale = st.y;
    var shift = 0.0;
    if (AFFINE) {
        let c = nc % C;
        scale *= nz_w[c];
        shift = nz_b[c];
    }
    let row4 = S / 4u;
    let base = nc * row4;
    for (var k = 0u; k < ITEMS; k++) {
        let i = (wid.x * ITEMS + k) * WG + lid;
        if (i < row4) {
            var y = (nr_x[base + i] - st.x) * scale + shift;
            if (SILU) { y = silu4(y); }
            nr_y[base + i] = y;
        }
    }
}

// ---- input_grad_rows: input_grad's formula for S a multiple of 4, laid out as
// normalize_rows (row-uniform statistics, coefficients and affine parameters; vec4 data).
@group(0) @binding(1) var<storage, read_write> igr_dx: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> igr_x: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> igr_g: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn input_grad_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let nc = wid.y;
    let row = nc / CPG;
    let st = ig_stats[row];
    let co = ig_coeffs[row];
    var wc = 1.0;
    var bc = 0.0;
    if (AFFINE) {
        wc = ig_w[nc % C];
        bc = ig_b[nc % C];
    }
    let row4 = S / 4u;
    let base = nc * row4;
    for (var k = 0u; k < ITEMS; k++) {
        let i = (wid.x * ITEMS + k) * WG + lid;
        if (i < row4) {
            let xhat = (igr_x[base + i] - st.x) * st.y;
            var g = igr_g[base + i];
            if (SILU) { g *= silu_grad4(xhat * wc + bc); }
            igr_dx[base + i] = st.y * (g * wc - co.x - xhat * co.y);
        }
    }
}

// ---- param_grad: out[c] = Σ_n sums[n·C + c] (component WHICH of the channel sums)
@group(0) @binding(1) var<storage, read_write> pg_out: array<f32>;
@group(0) @binding(2) var<storage, read> pg_sums: array<vec2<f32>>;

@compute @workgroup_size(WG)
fn param_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let c = linear_wg(wid, nwg) * WG + lid;
    if (c >= C) { return; }
    var acc = 0.0;
    for (var n = 0u; n < params.batch; n++) {
        let s = pg_sums[n * C + c];
        acc += select(s.y, s.x, WHICH == 1u);
    }
    pg_out[c] = acc;
}

// ---- group_coeffs: per (n, g): (mean over the group of w·g, mean of w·g·x̂)
@group(0) @binding(1) var<storage, read_write> gc_out: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> gc_sums: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> gc_w: array<f32>;

@compute @workgroup_size(WG)
fn group_coeffs(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let row = linear_wg(wid, nwg) * WG + lid;
    if (row >= params.batch * params.groups) { return; }
    var acc = vec2<f32>(0.0);
    for (var j = 0u; j < CPG; j++) {
        let nc = row * CPG + j;
        var w = 1.0;
        if (AFFINE) { w = gc_w[nc % C]; }
        acc += w * gc_sums[nc];
    }
    gc_out[row] = acc * params.inv_group;
}

// ---- input_grad: dx = rstd · (w·g − mean(w·g) − x̂ · mean(w·g·x̂)); with SILU, g is
// first multiplied by silu'(x̂·w + b)
@group(0) @binding(1) var<storage, read_write> ig_dx: array<f32>;
@group(0) @binding(2) var<storage, read> ig_x: array<f32>;
@group(0) @binding(3) var<storage, read> ig_g: array<f32>;
@group(0) @binding(4) var<storage, read> ig_stats: array<vec2<f32>>;
@group(0) @binding(5) var<storage, read> ig_w: array<f32>;
@group(0) @binding(6) var<storage, read> ig_coeffs: array<vec2<f32>>;
@group(0) @binding(7) var<storage, read> ig_b: array<f32>;

@compute @workgroup_size(WG)
fn input_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let base = linear_wg(wid, nwg) * WG * ITEMS + lid;
    for (var k = 0u; k < ITEMS; k++) {
        let i = base + k * WG;
        if (i >= params.n) { return; }
        let nc = i / S;
        let row = nc / CPG;
        let st = ig_stats[row];
        let co = ig_coeffs[row];
        let xhat = (ig_x[i] - st.x) * st.y;
        var wg = ig_g[i];
        var wc = 1.0;
        var bc = 0.0;
        if (AFFINE) {
            wc = ig_w[nc % C];
            bc = ig_b[nc % C];
        }
        if (SILU) { wg *= silu_grad(xhat * wc + bc); }
        wg *= wc;
        ig_dx[i] = st.y * (wg - co.x - xhat * co.y);
    }
}
