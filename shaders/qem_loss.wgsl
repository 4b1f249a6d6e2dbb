// The QEM losses of a predicted PoNQ against the surface samples of a batch (docs/representation.md,
// "Losses for a predicted PoNQ"), forward and backward. One invocation per active cell:
// it loads the cell's K points, normals and quadric blocks once, streams the cell's samples
// once, assigns each to its nearest point (strict <, so ties go to the lowest k) and
// accumulates the terms. Nothing crosses cells, so the backward writes each cell's gradient
// directly (no atomics), and no barrier sits inside a loop over samples.
//
// Grid tensors are [B, C, N, N, N]; element (b, 3k + axis, cell) of points and normals sits
// at (3 (b K + k) + axis) N³ + cell, element (b, 6k + j, cell) of quadrics at
// (6 (b K + k) + j) N³ + cell. Quadric blocks are (xx, xy, xz, yy, yz, zz).
//
// `batch_data` holds the cell table and then the samples, in one buffer so that the backward
// stays within 8 storage bindings (WebGPU's default per-stage limit):
//   row c < cells:            (b, flat cell index, first sample, sample count)
//   rows cells + 2j, + 2j + 1: sample j's point (xyz, 0) and normal (xyz, 0), as f32 bits.

struct QemParams {
    cells: u32,        // active cells
    grid_cells: u32,   // N³
    partials: u32,     // workgroups of qem_partials
    pad0: u32,
    inv_samples: f32,  // 1 / S
    inv_points: f32,   // 1 / P = 1 / (K · cells)
    pad1: f32,
    pad2: f32,
}

// Points per cell (at most MAX_K).
override K: u32 = 2u;
const MAX_K: u32 = 8u;
const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> params: QemParams;

// One cell's predicted PoNQ. Quadric blocks split into their diagonal (xx, yy, zz) and
// off-diagonal (xy, xz, yz) halves.
struct CellPonq {
    v: array<vec3<f32>, MAX_K>,
    n: array<vec3<f32>, MAX_K>,
    diag: array<vec3<f32>, MAX_K>,
    off: array<vec3<f32>, MAX_K>,
}

fn linear_wg(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y;
}

fn off_diagonal(n: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(n.x * n.y, n.x * n.z, n.y * n.z);
}

// ---- forward: per-workgroup partial sums, then one workgroup finishes
@group(0) @binding(1) var<storage, read_write> partial_out: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> fw_points: array<f32>;
@group(0) @binding(3) var<storage, read> fw_normals: array<f32>;
@group(0) @binding(4) var<storage, read> fw_quadrics: array<f32>;
@group(0) @binding(5) var<storage, read> fw_data: array<vec4<u32>>;

fn fw_load(cell: vec4<u32>) -> CellPonq {
    var p: CellPonq;
    let s = params.grid_cells;
    for (var k = 0u; k < K; k++) {
        let b3 = (cell.x * K + k) * 3u * s + cell.y;
        p.v[k] = vec3<f32>(fw_points[b3], fw_points[b3 + s], fw_points[b3 + 2u * s]);
        p.n[k] = vec3<f32>(fw_normals[b3], fw_normals[b3 + s], fw_normals[b3 + 2u * s]);
        let b6 = (cell.x * K + k) * 6u * s + cell.y;
        p.diag[k] = vec3<f32>(fw_quadrics[b6], fw_quadrics[b6 + 3u * s], fw_quadrics[b6 + 5u * s]);
        p.off[k] = vec3<f32>(fw_quadrics[b6 + s], fw_quadrics[b6 + 2u * s], fw_quadrics[b6 + 4u * s]);
    }
    return p;
}

// (Σ point-plane², Σ normal², Σ quadric², Σ nearest²) and Σ_k min_j |v_k - s_j|² per
// workgroup; the tree runs once, after every invocation's sample loop.
var<workgroup> wg_terms: array<vec4<f32>, WG>;
var<workgroup> wg_spread: array<f32, WG>;

@compute @workgroup_size(WG)
fn qem_partials(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let wg = linear_wg(wid, nwg);
    if (wg >= params.partials) { return; }
    let c = wg * WG + lid;
    var terms = vec4<f32>(0.0);
    var spread = 0.0;
    if (c < params.cells) {
        let cell = fw_data[c];
        let p = fw_load(cell);
        let inf = bitcast<f32>(0x7f800000u);
        var nearest: array<f32, MAX_K>;
        for (var k = 0u; k < K; k++) { nearest[k] = inf; }
        let first = params.cells + 2u * cell.z;
        let end = first + 2u * cell.w;
        for (var r = first; r < end; r += 2u) {
            let s = bitcast<vec4<f32>>(fw_data[r]).xyz;
            let ns = bitcast<vec4<f32>>(fw_data[r + 1u]).xyz;
            // The assigned point's values are carried through selects so that they stay in
            // registers once the K loop is unrolled.
            var best = inf;
            var v = p.v[0];
            var n = p.n[0];
            var diag = p.diag[0];
            var off = p.off[0];
            for (var k = 0u; k < K; k++) {
                let d = p.v[k] - s;
                let dd = dot(d, d);
                nearest[k] = min(nearest[k], dd);
                let closer = dd < best;
                best = select(best, dd, closer);
                v = select(v, p.v[k], closer);
                n = select(n, p.n[k], closer);
                diag = select(diag, p.diag[k], closer);
                off = select(off, p.off[k], closer);
            }
            let e = dot(ns, v - s);
            let dn = n - ns;
            let qd = diag - ns * ns;
            let qo = off - off_diagonal(ns);
            terms += vec4<f32>(e * e, dot(dn, dn), dot(qd, qd) + 2.0 * dot(qo, qo), best);
        }
        for (var k = 0u; k < K; k++) { spread += nearest[k]; }
    }
    wg_terms[lid] = terms;
    wg_spread[lid] = spread;
    workgroupBarrier();
    for (var h = WG / 2u; h > 0u; h = h / 2u) {
        if (lid < h) {
            wg_terms[lid] += wg_terms[lid + h];
            wg_spread[lid] += wg_spread[lid + h];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        partial_out[2u * wg] = wg_terms[0];
        partial_out[2u * wg + 1u] = vec4<f32>(wg_spread[0], 0.0, 0.0, 0.0);
    }
}

// result = (L_v, L_n, L_Q, L_cd)
@group(0) @binding(1) var<storage, read_write> result: array<f32>;
@group(0) @binding(2) var<storage, read> partial_in: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn qem_finish(@builtin(local_invocation_index) lid: u32) {
    var terms = vec4<f32>(0.0);
    var spread = 0.0;
    for (var i = lid; i < params.partials; i += WG) {
        terms += partial_in[2u * i];
        spread += partial_in[2u * i + 1u].x;
    }
    wg_terms[lid] = terms;
    wg_spread[lid] = spread;
    workgroupBarrier();
    for (var h = WG / 2u; h > 0u; h = h / 2u) {
        if (lid < h) {
            wg_terms[lid] += wg_terms[lid + h];
            wg_spread[lid] += wg_spread[lid + h];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        let t = wg_terms[0] * params.inv_samples;
        result[0] = t.x;
        result[1] = t.y;
        result[2] = t.z;
        result[3] = t.w + wg_spread[0] * params.inv_points;
    }
}

// ---- backward: each cell writes the gradient of its own K points, normals and quadrics
// into zero-filled dense tensors, scaled by the upstream gradient of each term.
@group(0) @binding(1) var<storage, read_write> bw_grad_points: array<f32>;
@group(0) @binding(2) var<storage, read_write> bw_grad_normals: array<f32>;
@group(0) @binding(3) var<storage, read_write> bw_grad_quadrics: array<f32>;
@group(0) @binding(4) var<storage, read> bw_points: array<f32>;
@group(0) @binding(5) var<storage, read> bw_normals: array<f32>;
@group(0) @binding(6) var<storage, read> bw_quadrics: array<f32>;
@group(0) @binding(7) var<storage, read> bw_data: array<vec4<u32>>;
// d loss / d (L_v, L_n, L_Q, L_cd)
@group(0) @binding(8) var<storage, read> bw_upstream: array<f32>;

fn bw_load(cell: vec4<u32>) -> CellPonq {
    var p: CellPonq;
    let s = params.grid_cells;
    for (var k = 0u; k < K; k++) {
        let b3 = (cell.x * K + k) * 3u * s + cell.y;
        p.v[k] = vec3<f32>(bw_points[b3], bw_points[b3 + s], bw_points[b3 + 2u * s]);
        p.n[k] = vec3<f32>(bw_normals[b3], bw_normals[b3 + s], bw_normals[b3 + 2u * s]);
        let b6 = (cell.x * K + k) * 6u * s + cell.y;
        p.diag[k] = vec3<f32>(bw_quadrics[b6], bw_quadrics[b6 + 3u * s], bw_quadrics[b6 + 5u * s]);
        p.off[k] = vec3<f32>(bw_quadrics[b6 + s], bw_quadrics[b6 + 2u * s], bw_quadrics[b6 + 4u * s]);
    }
    return p;
}

@compute @workgroup_size(WG)
fn qem_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let c = linear_wg(wid, nwg) * WG + lid;
    if (c >= params.cells) { return; }
    // d term / d value is 2 (...) / S for every per-sample term; the spread term's is 2 (...) / P.
    let g = 2.0 * vec4<f32>(bw_upstream[0], bw_upstream[1], bw_upstream[2], bw_upstream[3]);
    let gs = g * params.inv_samples;
    let g_spread = g.w * params.inv_points;
    let cell = bw_data[c];
    let p = bw_load(cell);
    let inf = bitcast<f32>(0x7f800000u);
    var nearest: array<f32, MAX_K>;
    var nearest_s: array<vec3<f32>, MAX_K>;
    var dv: array<vec3<f32>, MAX_K>;
    var dn: array<vec3<f32>, MAX_K>;
    var ddiag: array<vec3<f32>, MAX_K>;
    var doff: array<vec3<f32>, MAX_K>;
    for (var k = 0u; k < K; k++) {
        nearest[k] = inf;
        nearest_s[k] = vec3<f32>(0.0);
        dv[k] = vec3<f32>(0.0);
        dn[k] = vec3<f32>(0.0);
        ddiag[k] = vec3<f32>(0.0);
        doff[k] = vec3<f32>(0.0);
    }
    let first = params.cells + 2u * cell.z;
    let end = first + 2u * cell.w;
    for (var r = first; r < end; r += 2u) {
        let s = bitcast<vec4<f32>>(bw_data[r]).xyz;
        let ns = bitcast<vec4<f32>>(bw_data[r + 1u]).xyz;
        // The same assignment as the forward (same arithmetic, same strict <).
        var best = inf;
        var a = 0u;
        for (var k = 0u; k < K; k++) {
            let d = p.v[k] - s;
            let dd = dot(d, d);
            let first_nearest = dd < nearest[k];
            nearest[k] = select(nearest[k], dd, first_nearest);
            nearest_s[k] = select(nearest_s[k], s, first_nearest);
            let closer = dd < best;
            best = select(best, dd, closer);
            a = select(a, k, closer);
        }
        for (var k = 0u; k < K; k++) {
            if (k == a) {
                let d = p.v[k] - s;
                dv[k] += gs.x * dot(ns, d) * ns + gs.w * d;
                dn[k] += gs.y * (p.n[k] - ns);
                ddiag[k] += gs.z * (p.diag[k] - ns * ns);
                // Off-diagonal entries appear twice in the Frobenius norm.
                doff[k] += 2.0 * gs.z * (p.off[k] - off_diagonal(ns));
            }
        }
    }
    let s = params.grid_cells;
    for (var k = 0u; k < K; k++) {
        let gv = dv[k] + g_spread * (p.v[k] - nearest_s[k]);
        let b3 = (cell.x * K + k) * 3u * s + cell.y;
        bw_grad_points[b3] = gv.x;
        bw_grad_points[b3 + s] = gv.y;
        bw_grad_points[b3 + 2u * s] = gv.z;
        bw_grad_normals[b3] = dn[k].x;
        bw_grad_normals[b3 + s] = dn[k].y;
        bw_grad_normals[b3 + 2u * s] = dn[k].z;
        let b6 = (cell.x * K + k) * 6u * s + cell.y;
        bw_grad_quadrics[b6] = ddiag[k].x;
        bw_grad_quadrics[b6 + s] = doff[k].x;
        bw_grad_quadrics[b6 + 2u * s] = doff[k].y;
        bw_grad_quadrics[b6 + 3u * s] = ddiag[k].y;
        bw_grad_quadrics[b6 + 4u * s] = doff[k].z;
        bw_grad_quadrics[b6 + 5u * s] = ddiag[k].z;
    }
}
